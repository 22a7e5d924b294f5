"""The reference triangulation model (A.24-A.30): formula, file, fit, and its error on the rig.

Three levels:

* the formula, the JSON file and the fit on data generated from a known model (exact);
* "virtual planes": exact, noise-free c' of horizontal planes at chosen heights, from the
  synthetic rig's true camera and laser (no rendering), which isolates the model's own error:
  its dependence on height (``1 / (1 - h / Z_camera)``) and on the position along the stripe;
* the rendered four-beam validation scene (A.6.4): calibrate on one scan, validate on another
  (other noise and speckle), against the truth and against the exact ray-plane model with the
  true geometry on the same extracted stripe points.

``python tests/test_reference_model.py`` prints the measured figures.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dozervision.laser.reference_model import (
    JSON_KEYS,
    Poly1D,
    ReferenceModel,
    assign_known_heights,
    fit_from_known_heights,
    fit_reference_model,
    floor_distance_mm,
    height_mm,
    load_reference_model,
    save_reference_model,
)


def _model(**kw) -> ReferenceModel:
    base = dict(h_l_mm=1080.0, m_mm_per_px=1.3, d_bref=Poly1D((400.0, 1700.0), 500.0, 400.0),
                f=Poly1D((0.05, 0.12), 500.0, 400.0), c_sign=-1, orientation="rows")
    base.update(kw)
    return ReferenceModel(**base)


# --------------------------------------------------------------------------------------------
# Formula, file, fit


def test_a26_by_hand():
    m = ReferenceModel(h_l_mm=1080.0, m_mm_per_px=1.3, d_bref=Poly1D((1000.0,)),
                       f=Poly1D((0.0,)), c_sign=-1)
    # a = M c' (cos a / sin b) h_L / d_B,ref with the ratio 1 (A.26, A.27)
    assert height_mm(-10.0, 300.0, m) == pytest.approx(1.3 * 10 * 1080 / 1000)
    m2 = ReferenceModel(h_l_mm=1080.0, m_mm_per_px=1.3, d_bref=Poly1D((1000.0,)),
                        f=Poly1D((0.1,)), c_sign=-1)
    assert m2.ratio(300.0) == pytest.approx(1 / 0.9)  # A.30
    assert height_mm(-10.0, 300.0, m2) == pytest.approx(14.04 / 0.9)
    h = height_mm(np.array([[-10.0, np.nan], [0.0, -20.0]]), np.array([100.0, 900.0]), m)
    assert h.shape == (2, 2) and np.isnan(h[0, 1]) and h[1, 0] == 0.0


def test_json_roundtrip(tmp_path):
    m = _model(f_line=Poly1D((0.01, 0.0), 380.0, 300.0), fit={"rms_mm": 0.1})
    path = save_reference_model(m, tmp_path / "laser_ref.json")
    doc = json.loads(path.read_text())
    assert set(doc) == set(JSON_KEYS)
    back = load_reference_model(path)
    assert back == m and back.fit == {"rms_mm": 0.1}
    c, p, line = np.array([-5.0, -20.0]), np.array([200.0, 800.0]), np.array([100.0, 600.0])
    np.testing.assert_array_equal(height_mm(c, p, back, line), height_mm(c, p, m, line))
    with pytest.raises(ValueError, match="line_px"):
        height_mm(c, p, back)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(format="other"), "not a reference-model"),
    (lambda d: d.update(version=99), "version 99"),
    (lambda d: d.pop("f"), "missing key 'f'"),
    (lambda d: d.update(m_mm_per_px=-1.0), "m_mm_per_px"),
    (lambda d: d["d_bref"].update(coef=[]), "d_bref"),
])
def test_bad_files_name_the_file(tmp_path, edit, match):
    doc = _model().to_json()
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as exc:
        load_reference_model(path)
    assert str(path) in str(exc.value)


def _generated(model: ReferenceModel, rng: np.random.Generator, n: int = 400):
    p = rng.uniform(150, 850, n)
    h = rng.choice([6.35, 12.7, 19.05, 25.4], n)
    c = h / model.gain_mm_per_px(p)
    return c, p, h


def test_fit_recovers_a_generated_model():
    truth = _model()
    rng = np.random.default_rng(3)
    obs = [_generated(truth, rng) for _ in range(3)]
    dp = np.linspace(100, 900, 20)
    m = fit_reference_model(obs, d_bref=(dp, truth.d_bref(dp)), h_l_mm=truth.h_l_mm,
                            m_mm_per_px=truth.m_mm_per_px)
    assert m.c_sign == -1
    np.testing.assert_allclose(m.f(dp), truth.f(dp), atol=1e-10)
    c, p, h = _generated(truth, rng)
    np.testing.assert_allclose(height_mm(c, p, m), h, atol=1e-9)
    assert m.fit["n_used"] == m.fit["n_points"] == 1200 and m.fit["rms_mm"] < 1e-9
    # M defaults to the d_B,ref slope (1 mm/px here, not the 1.3 of the truth); a constant
    # scale error keeps 1 - f linear in p, so f absorbs it exactly
    m2 = fit_reference_model(obs, d_bref=(dp, truth.d_bref(dp)), h_l_mm=truth.h_l_mm)
    assert m2.m_mm_per_px == pytest.approx(1.0)
    np.testing.assert_allclose(height_mm(c, p, m2), h, atol=1e-8)
    m3 = fit_reference_model(obs, d_bref=(dp, truth.d_bref(dp)), h_l_mm=truth.h_l_mm,
                             m_mm_per_px=truth.m_mm_per_px, weighting="relative")  # A.28
    np.testing.assert_allclose(m3.f(dp), truth.f(dp), atol=1e-10)


def test_fit_trims_outliers_and_refuses_no_heights():
    truth = _model()
    rng = np.random.default_rng(4)
    c, p, h = _generated(truth, rng, 1000)
    c = c * (1 + rng.normal(0, 0.002, c.size))
    bad = rng.random(c.size) < 0.05
    c[bad] *= 1.5  # stripe points taken on the wrong surface
    dp = np.linspace(100, 900, 20)
    kw = dict(d_bref=(dp, truth.d_bref(dp)), h_l_mm=truth.h_l_mm, m_mm_per_px=1.3)
    m = fit_reference_model([(c, p, h)], **kw)
    assert m.fit["n_used"] <= (~bad).sum() and m.fit["n_used"] > 0.9 * c.size
    assert np.max(np.abs(m.f(dp) - truth.f(dp))) < 2e-3
    loose = fit_reference_model([(c, p, h)], trim=None, **kw)
    assert np.max(np.abs(loose.f(dp) - truth.f(dp))) > 5 * np.max(np.abs(m.f(dp) - truth.f(dp)))
    with pytest.raises(ValueError, match="known height"):
        fit_reference_model([(c, p, 0.0)], **kw)


def test_assign_known_heights():
    m = _model()
    known = [6.35, 12.7, 25.4]
    h_true = np.array([0.0, 0.3, 6.35, 6.9, 9.5, 12.7, 17.0, 25.4, 27.0, 60.0])
    p = np.full(h_true.size, 400.0)
    c = h_true / m.gain_mm_per_px(p)
    got = assign_known_heights(c, p, known, m, rel_tol=0.1)
    np.testing.assert_array_equal(
        got, [np.nan, np.nan, 6.35, 6.35, np.nan, 12.7, np.nan, 25.4, 25.4, np.nan])
    loose = assign_known_heights(c, p, known, m)  # halfway (in ratio) to the neighbours
    np.testing.assert_array_equal(
        loose, [np.nan, np.nan, 6.35, 6.35, 12.7, 12.7, 12.7, 25.4, 25.4, np.nan])


# --------------------------------------------------------------------------------------------
# Virtual planes: the model's own error with the synthetic rig's exact geometry


def _rig():
    from dozervision.config import default_rig
    from dozervision.laser.plane import LaserGeometry
    from dozervision.synth.rigs import scan_camera
    from dozervision.synth.scan import true_laser_geometry

    ms = np.asarray(default_rig().laser.frame_microsteps())[::7]
    return scan_camera(), true_laser_geometry(), LaserGeometry.from_rig(), ms


_YS = np.arange(-500.0, 0.1, 5.0)  # along the stripe over the task space's width, mm


def plane_observations(h_mm: float):
    """Exact (c', p, h, line) of the stripe on a plane at ``h_mm``, one tuple per microstep.

    The laser plane of each microstep (the true geometry) meets Z = h and Z = 0 in two world
    lines; both are projected with the true camera (distortion included), and c' is the
    image-u offset between them at equal image row v (the stripe runs along the rows).
    """
    cam, las, _, ms = _rig()
    out = []
    z = np.zeros_like(_YS)
    for m in ms:
        uv0 = cam.world_to_pixel(np.stack([las.floor_x(m, _YS, 0.0), _YS, z], 1))
        uvh = cam.world_to_pixel(np.stack([las.floor_x(m, _YS, h_mm), _YS, z + h_mm], 1))
        o = np.argsort(uv0[:, 1])
        p = np.interp(uvh[:, 1], uv0[o, 1], uv0[o, 0])
        out.append((uvh[:, 0] - p, p, np.full(_YS.size, h_mm), uvh[:, 1]))
    return out


def d_bref_samples():
    """(p px, d_B,ref mm) from the camera's floor pose and the rig's *nominal* laser axis."""
    cam, las, nom, ms = _rig()
    ps, ds = [], []
    for m in ms:
        uv0 = cam.world_to_pixel(np.stack([las.floor_x(m, _YS, 0.0), _YS, 0 * _YS], 1))
        ps.append(uv0[:, 0])
        ds.append(floor_distance_mm(cam, uv0, nom.axis_point_mm, nom.axis_dir))
    return np.concatenate(ps), np.concatenate(ds)


def _plane_errors(model: ReferenceModel, h_mm: float) -> np.ndarray:
    c, p, h, line = (np.concatenate(a) for a in zip(*plane_observations(h_mm), strict=True))
    return height_mm(c, p, model, line if model.f_line is not None else None) - h


BEAMS = (6.35, 12.7, 19.05, 25.4)


def test_height_enters_as_one_over_one_minus_h_over_z_camera():
    """Calibrated at one height, the relative error at h is (h - h0) / (Z_camera - h)."""
    cam = _rig()[0]
    z_cam = float(cam.centre_world_mm[2])
    h0 = 12.7
    m = fit_reference_model(plane_observations(h0), d_bref=d_bref_samples(), f_degree=2,
                            line_degree=2, trim=None)
    for h in (2.0, 6.35, 25.4, 40.0, 60.0):
        rel = float(np.mean(_plane_errors(m, h))) / h
        assert rel == pytest.approx((h - h0) / (z_cam - h), abs=1e-3), h
    # with a camera 1 m up the same effect is (60 - h0) / (1000 - 60): 5 % at 60 mm


def test_thesis_model_on_exact_planes():
    """The thesis's model (f linear in p) against one with a term along the stripe."""
    ds = d_bref_samples()
    cal = [o for h in BEAMS for o in plane_observations(h)]
    thesis = fit_reference_model(cal, d_bref=ds, trim=None)
    wide = fit_reference_model(cal, d_bref=ds, f_degree=2, line_degree=2, trim=None)
    mae_t = np.mean(np.abs(np.concatenate([_plane_errors(thesis, h) for h in BEAMS])))
    mae_w = np.mean(np.abs(np.concatenate([_plane_errors(wide, h) for h in BEAMS])))
    # measured: 0.156 mm and 0.052 mm over the whole task space, heights 6.35-25.4 mm; the
    # thesis's model is worst on the tallest plane (0.23 mm mean abs, 0.83 mm max at 25.4 mm):
    # its error along the stripe scales with the height
    assert mae_t < 0.18 and mae_w < 0.065 and mae_w < 0.5 * mae_t
    e25 = np.abs(_plane_errors(thesis, 25.4)).mean()
    assert e25 > 2.5 * np.abs(_plane_errors(thesis, 6.35)).mean()
    # beyond the calibrated heights the curvature grows: > 1 mm at 60 mm
    assert np.mean(_plane_errors(thesis, 60.0)) > 1.0


# --------------------------------------------------------------------------------------------
# The rendered four-beam scene (A.6.4)


def beam_observations(directory):
    """Per frame of a synthetic beams scan: (c', p, h, line) on the beam tops, exact heights.

    Stripe extraction with the default estimator; the reference line by a robust degree-2 fit
    over the whole stripe (the bare floor is most of it); beam-top points chosen with the truth
    (clean lines whose true surface point is on a top). Also returns the exact ray-plane
    heights of the same extracted points with the true camera and laser, and d_B,ref samples
    (floor pose of the camera, nominal laser axis).
    """
    from dozervision.laser.plane import LaserGeometry
    from dozervision.laser.scandir import read_scan
    from dozervision.laser.stripe import extract_stripe, fit_reference_line, offsets
    from dozervision.synth.scan import read_scan_truth

    scan = read_scan(directory)
    truth = read_scan_truth(directory)
    st = truth.stripes
    nominal = LaserGeometry.from_rig()
    off = scan.load_laser_off()
    obs, exact, dps, dds = [], [], [], []
    for k, fr in enumerate(scan.frames):
        s = extract_stripe(scan.load_frame(fr), off, orientation=st.orientation)
        line = fit_reference_line(s, degree=2)
        c = offsets(s, line)
        z = st.xyz_mm[k, :, 2]
        top = np.any([np.abs(z - h) < 1e-3 for h in BEAMS], axis=0)
        sel = np.flatnonzero(st.clean[k] & top & np.isfinite(c))
        p = line.position_at(sel)
        obs.append((c[sel], p, z[sel], sel.astype(np.float64)))
        uv = np.stack([s.position_px[sel], sel.astype(np.float64)], 1)
        o, d = truth.camera.pixel_to_ray(uv)
        exact.append(truth.laser.ray_plane(o, d, fr.microstep)[:, 2])
        ls = np.arange(0.0, len(s), 32.0)
        uvr = np.stack([line.position_at(ls), ls], 1)
        dps.append(uvr[:, 0])
        dds.append(floor_distance_mm(truth.camera, uvr, nominal.axis_point_mm, nominal.axis_dir))
    return obs, np.concatenate(exact), (np.concatenate(dps), np.concatenate(dds))


def beams_report(frames: int = 40) -> dict:
    """Calibrate on the seed-0 beams scan, validate on seed 1: errors in mm."""
    from dozervision.synth.scan import scan_set

    cal, _, ds = beam_observations(scan_set("beams", frames=frames, seed=0))
    val, exact, _ = beam_observations(scan_set("beams", frames=frames, seed=1))
    c, p, h, line = (np.concatenate(a) for a in zip(*val, strict=True))
    out = {"n_val": int(h.size), "exact_mae": float(np.mean(np.abs(exact - h))),
           "exact_sd": float(np.std(np.abs(exact - h)))}
    variants = {"thesis": {}, "thesis_relative": {"weighting": "relative"}, "f2": {"f_degree": 2},
                "f2_line2": {"f_degree": 2, "line_degree": 2}}
    for name, kw in variants.items():
        m = fit_reference_model(cal, d_bref=ds, orientation="rows", **kw)
        e = height_mm(c, p, m, line) - h
        out[name] = {
            "mae": float(np.mean(np.abs(e))), "sd": float(np.std(np.abs(e))),
            "by_height": {hh: (float(np.mean(e[np.abs(h - hh) < 1e-3])),
                               float(np.mean(np.abs(e[np.abs(h - hh) < 1e-3])))) for hh in BEAMS},
            "fit_rms": m.fit["rms_mm"],
        }
        edges = np.quantile(p, np.linspace(0, 1, 6))
        idx = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, 4)
        out[name]["by_p"] = [(float(np.mean(p[idx == i])), float(np.mean(e[idx == i])),
                              float(np.mean(np.abs(e[idx == i])))) for i in range(5)]
        # the same calibration over the whole width (exact planes): the four bars sample four
        # strips of it only
        out[name]["planes"] = {hh: float(np.mean(np.abs(_plane_errors(m, hh))))
                               for hh in (12.7, 25.4)}
    return out


@pytest.mark.slow
def test_beams_scene_reference_vs_exact():
    r = beams_report()
    assert r["n_val"] > 2000
    # measured: thesis model 0.110 mm mean abs (sd 0.097), exact model 0.058 mm (sd 0.046)
    assert r["thesis"]["mae"] < 0.15  # the thesis's rig: 0.26 mm
    assert r["f2_line2"]["mae"] < 0.09
    assert r["exact_mae"] < 0.08
    assert r["thesis"]["mae"] > 1.4 * r["exact_mae"]
    # worst at the ends of the sweep: the linear f cannot follow the gain there
    by_p = r["thesis"]["by_p"]
    assert max(by_p[0][2], by_p[-1][2]) > min(b[2] for b in by_p[1:-1])
    # the four bars cover four strips of the width: over the whole width (exact planes) the
    # thesis's calibration does worse (measured 0.22 mm at 25.4 mm), f quadratic in p better
    # (0.08 mm); the line term, fitted where height and position along the stripe go
    # together, extrapolates no better (0.13 mm)
    assert r["thesis"]["planes"][25.4] > 1.5 * r["thesis"]["mae"]
    assert r["f2"]["planes"][25.4] < 0.11


def whole_stripes(directory):
    """Per frame of a scan: (c', p, line) of every image line, no truth used."""
    from dozervision.laser.scandir import read_scan
    from dozervision.laser.stripe import extract_stripe, fit_reference_line, offsets

    scan = read_scan(directory)
    off = scan.load_laser_off()
    out = []
    for fr in scan.frames:
        s = extract_stripe(scan.load_frame(fr), off, orientation="rows")
        line = fit_reference_line(s, degree=2)
        lines = np.arange(len(s), dtype=np.float64)
        out.append((offsets(s, line), line.position_at(lines), lines))
    return out


@pytest.mark.slow
def test_calibration_without_segmentation_matches_the_truth_selected_one():
    """Only the bar heights given: points assigned by the model itself, same error."""
    from dozervision.synth.scan import scan_set

    cal_dir = scan_set("beams", frames=40, seed=0)
    cal, _, ds = beam_observations(cal_dir)
    val, _, _ = beam_observations(scan_set("beams", frames=40, seed=1))
    c, p, h, _ = (np.concatenate(a) for a in zip(*val, strict=True))
    auto = fit_from_known_heights(whole_stripes(cal_dir), BEAMS, d_bref=ds, c_sign=-1,
                                  f_degree=2)
    sel = fit_reference_model(cal, d_bref=ds, f_degree=2)
    e_auto = np.mean(np.abs(height_mm(c, p, auto) - h))
    e_sel = np.mean(np.abs(height_mm(c, p, sel) - h))
    # measured: 0.075 mm both
    assert e_auto < 0.09 and abs(e_auto - e_sel) < 0.01
    assert auto.fit["n_used"] > 0.9 * sel.fit["n_points"]


@pytest.mark.slow
def test_reference_model_world_points_of_a_scan():
    """stripe_points: heights from the model, X and Y from the camera at that height."""
    from dozervision.laser.reference_model import stripe_points
    from dozervision.laser.scandir import read_scan
    from dozervision.laser.stripe import extract_stripe
    from dozervision.synth.scan import read_scan_truth, scan_set

    cal_dir = scan_set("beams", frames=40, seed=0)
    model = fit_from_known_heights(whole_stripes(cal_dir), BEAMS,
                                   d_bref=beam_observations(cal_dir)[2], c_sign=-1, f_degree=2)
    val_dir = scan_set("beams", frames=40, seed=1)
    scan, truth = read_scan(val_dir), read_scan_truth(val_dir)
    off = scan.load_laser_off()
    dz, dxy = [], []
    for k, fr in enumerate(scan.frames[::4]):
        s = extract_stripe(scan.load_frame(fr), off, orientation="rows")
        pts = stripe_points(s, model, truth.camera)
        assert pts.shape == (int(s.valid.sum()), 3)
        lines = np.flatnonzero(s.valid)
        clean = truth.stripes.clean[4 * k][lines]
        t = truth.stripes.xyz_mm[4 * k][lines]
        dz.append((pts[:, 2] - t[:, 2])[clean])
        dxy.append(np.hypot(*(pts[:, :2] - t[:, :2]).T)[clean])
    dz, dxy = np.concatenate(dz), np.concatenate(dxy)
    assert dz.size > 5000
    # floor and beam tops alike: heights within ~0.1 mm, positions within a fraction of a mm
    assert np.median(np.abs(dz)) < 0.1 and np.mean(np.abs(dz)) < 0.15, np.mean(np.abs(dz))
    assert np.median(dxy) < 0.3, np.median(dxy)
    # a stripe without a floor line to fit gives no points, not wrong ones
    empty = extract_stripe(np.zeros((768, 1024), np.uint8), np.zeros((768, 1024), np.uint8),
                           orientation="rows")
    assert stripe_points(empty, model, truth.camera).shape == (0, 3)


def _print_report() -> None:
    ds = d_bref_samples()
    cal = [o for h in BEAMS for o in plane_observations(h)]
    print("virtual planes (exact c', true geometry), calibrated on planes at 6.35-25.4 mm:")
    for name, kw in (("thesis (f linear in p)", {}),
                     ("f quadratic + line term", {"f_degree": 2, "line_degree": 2})):
        m = fit_reference_model(cal, d_bref=ds, trim=None, **kw)
        print(f"  {name}")
        for h in (2.0, 6.35, 12.7, 19.05, 25.4, 40.0, 60.0):
            e = _plane_errors(m, h)
            print(f"    h {h:5.2f} mm: mean {e.mean():+.3f}  mean abs {np.abs(e).mean():.3f}  "
                  f"max abs {np.abs(e).max():.3f} mm")
    r = beams_report()
    print(f"rendered beams scene, calibrate seed 0 / validate seed 1 (40 frames), "
          f"{r['n_val']} beam-top points:")
    print(f"  exact ray-plane model, true geometry: mean abs {r['exact_mae']:.3f} "
          f"(sd {r['exact_sd']:.3f}) mm")
    for name in ("thesis", "thesis_relative", "f2", "f2_line2"):
        v = r[name]
        print(f"  reference model {name}: mean abs {v['mae']:.3f} (sd {v['sd']:.3f}) mm, "
              f"calibration rms {v['fit_rms']:.3f} mm")
        print("    by height (mean, mean abs): " + ", ".join(
            f"{hh}: {a:+.3f}/{b:.3f}" for hh, (a, b) in v["by_height"].items()))
        print("    by reference position p px (mean, mean abs): " + ", ".join(
            f"{pp:.0f}: {a:+.3f}/{b:.3f}" for pp, a, b in v["by_p"]))
        print("    on exact planes over the whole width (mean abs): " + ", ".join(
            f"{hh} mm: {a:.3f}" for hh, a in v["planes"].items()))


if __name__ == "__main__":
    _print_report()
