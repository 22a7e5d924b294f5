"""Exact-model triangulation and laser calibration against the synthetic rig's ground truth.

Reduced synthetic scans (:func:`dozervision.synth.scan.scan_set`): the bare floor at 60 and the
four-beam validation scene at 40 of the 275 stepper positions, rendered with the true camera and
the true laser geometry (which is off the rig's nominal one by ~14 mm and ~0.3 deg). Heights are
compared with the true height field on the flat parts of the beam tops (true height constant
within 1.5 mm in X and Y), away from edges where a stripe pixel mixes two surfaces.

``python tests/test_triangulation.py`` prints the measured figures: per beam, mean, mean
absolute error and sd of the triangulated heights, with the true geometry and with the geometry
calibrated from the floor scan (starting from the nominal one).
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from dozervision.camera.files import load_camera
from dozervision.errors import UserError
from dozervision.laser.calibration import (
    assign_levels,
    axis_angles_deg,
    calibrate_laser,
    geometry_from_params,
    params_from_geometry,
)
from dozervision.laser.laser_files import load_laser_geometry, save_laser_calibration
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.stripe import Stripe
from dozervision.laser.triangulation import (
    extract_scan,
    stripe_band,
    triangulate_frame,
    triangulate_points,
    triangulate_scan,
)
from dozervision.synth.scan import BEAM_HEIGHTS_MM, read_scan_truth, scan_set

FLOOR_FRAMES = 60
BEAM_FRAMES = 40


@pytest.fixture(scope="module")
def floor_dir():
    return scan_set("floor", frames=FLOOR_FRAMES)


@pytest.fixture(scope="module")
def beams_dir():
    return scan_set("beams", frames=BEAM_FRAMES)


@pytest.fixture(scope="module")
def true_camera(floor_dir):
    """The camera the scans are drawn with: for checks of the geometry's consistency only."""
    return load_camera(floor_dir / "truth" / "scan_camera.yaml")


@pytest.fixture(scope="module")
def camera(calibrated_scan_camera):
    """The scan camera as a user has it: calibrated from chessboard images, not the truth."""
    return load_camera(calibrated_scan_camera)


@pytest.fixture(scope="module")
def truth_laser(floor_dir):
    return read_scan_truth(floor_dir).laser


@pytest.fixture(scope="module")
def floor_calibration(floor_dir, true_camera):
    """The laser calibrated from the floor scan with the true camera: the planes it finds are
    comparable with the true ones (with a calibrated camera they absorb the camera's error)."""
    return calibrate_laser([floor_dir], true_camera, LaserGeometry.from_rig())


@pytest.fixture(scope="module")
def user_floor_calibration(floor_dir, camera):
    """The laser calibrated as a user does: from the floor scan, with the calibrated camera."""
    return calibrate_laser([floor_dir], camera, LaserGeometry.from_rig())


def beam_errors(beams_dir, camera, laser) -> dict[float, np.ndarray]:
    """Height errors (mm) of the beams scene's points on flat true surfaces, per true height."""
    truth = read_scan_truth(beams_dir)
    pts, counts = triangulate_scan(beams_dir, camera, laser)
    assert counts.sum() == len(pts)
    x, y, z = pts.T
    h = truth.height_at(x, y)
    flat = np.isfinite(h)
    for dx in (-1.5, 0.0, 1.5):
        for dy in (-1.5, 0.0, 1.5):
            flat &= truth.height_at(x + dx, y + dy) == h
    return {float(hb): (z - h)[flat & (h == hb)] for hb in np.unique(h[flat])}


def summary(errors: dict[float, np.ndarray]) -> list[str]:
    lines = []
    for hb, e in errors.items():
        lines.append(f"  {hb:6.2f} mm: n {len(e):6d}  mean {e.mean():+.4f}  abs "
                     f"{np.abs(e).mean():.4f}  sd {e.std():.4f} mm")
    tops = np.concatenate([e for hb, e in errors.items() if hb > 0])
    lines.append(f"  beam tops: n {len(tops):6d}  mean {tops.mean():+.4f}  abs "
                 f"{np.abs(tops).mean():.4f}  sd {tops.std():.4f} mm")
    return lines


# --------------------------------------------------------------------------------------------
# Triangulation


def test_truth_stripe_positions_triangulate_to_truth_points(beams_dir, true_camera,
                                                            truth_laser):
    """The exact model is the renderer's geometry: truth pixels give the truth points."""
    camera = true_camera
    truth = read_scan_truth(beams_dir)
    s = truth.stripes
    for k in (0, len(s.microsteps) // 2, len(s.microsteps) - 1):
        pos = s.pos_px[k].astype(np.float64)
        n = len(pos)
        stripe = Stripe(pos, np.ones(n, np.float32), np.ones(n, np.float32), np.zeros(n, bool),
                        np.zeros(n, bool), "rows", "truth")
        pts = triangulate_frame(stripe, camera, truth_laser, int(s.microsteps[k]))
        want = s.xyz_mm[k][np.isfinite(pos)]
        assert pts.shape == want.shape
        assert np.nanmax(np.abs(pts - want)) < 1e-3


@pytest.mark.parametrize("yaw_tilt", [(0.0, 0.0), (0.03, -0.02)])
def test_pixels_triangulate_to_the_points_cv2_projected_them_from(yaw_tilt):
    """Truth from outside the code under test: world points on the laser planes (built with
    cv2.Rodrigues), projected with cv2.projectPoints and the scan camera's pose; the pixels
    must triangulate back to the points (ray from the distortion model, ray-plane)."""
    from dozervision.synth.rigs import scan_camera

    cam = scan_camera()
    yaw, tilt = yaw_tilt
    mount = (cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
             @ cv2.Rodrigues(np.array([tilt, 0.0, 0.0]))[0])
    apex = np.array([-1133.0, -250.0, 1080.0])
    laser = LaserGeometry(tuple(apex), tuple(mount @ [0.0, 1.0, 0.0]), 46.4, 360.0 / 6400.0)
    rng = np.random.default_rng(11)
    ms = rng.integers(0, 335, 500)
    pts = []
    for m, y_off, z in zip(ms, rng.uniform(-250, 250, ms.size), rng.uniform(0, 60, ms.size),
                           strict=True):
        turn = cv2.Rodrigues(np.array([0.0, -np.radians(46.4 + m * 360.0 / 6400.0), 0.0]))[0]
        fan, axis = mount @ turn @ [0.0, 0.0, -1.0], mount @ [0.0, 1.0, 0.0]
        base = apex + y_off * axis
        pts.append(base + (z - base[2]) / fan[2] * fan)  # on the plane, at height z
    pts = np.array(pts)
    rvec = cv2.Rodrigues(np.asarray(cam.rotation))[0]
    uv = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, np.asarray(cam.translation_mm),
                           np.asarray(cam.camera_matrix), np.asarray(cam.dist_coeffs))[0]
    uv = uv.reshape(-1, 2)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 1023) & (uv[:, 1] > 0) & (uv[:, 1] < 767)
    assert inside.sum() > 400
    got = triangulate_points(uv[inside], ms[inside], cam, laser)
    np.testing.assert_allclose(got, pts[inside], atol=1e-4)
    np.testing.assert_allclose(cam.pixel_to_world(uv[inside], pts[inside, 2]), pts[inside],
                               atol=1e-4)


def test_triangulate_frame_edge_cases(true_camera, truth_laser):
    camera = true_camera
    empty = Stripe(np.full(5, np.nan), np.zeros(5, np.float32), np.zeros(5, np.float32),
                   np.zeros(5, bool), np.zeros(5, bool), "rows", "centroid")
    assert triangulate_frame(empty, camera, truth_laser, 0).shape == (0, 3)
    no_pose = camera.with_floor_pose(None, None)
    with pytest.raises(UserError, match="floor pose"):
        triangulate_points(np.array([[500.0, 400.0]]), 0, no_pose, truth_laser)


def test_band_holds_the_true_stripe(beams_dir, true_camera, truth_laser):
    camera = true_camera
    truth = read_scan_truth(beams_dir)
    s = truth.stripes
    band = stripe_band(camera, truth_laser, s.microsteps, orientation="rows", margin_px=0.0,
                       z_range_mm=(0.0, 30.0))
    assert band.shape == (len(s.microsteps), camera.image_size[1], 2)
    ok = np.isfinite(s.pos_px) & s.clean
    lo, hi = band[..., 0], band[..., 1]
    inside = (s.pos_px >= lo - 0.5) & (s.pos_px <= hi + 0.5)
    assert inside[ok].mean() > 0.999
    width = (hi - lo)[np.isfinite(lo)]
    assert 5.0 < np.median(width) < 60.0  # 30 mm of material: tens of px, not the whole row
    one = stripe_band(camera, truth_laser, float(s.microsteps[3]), orientation="rows")
    assert one.shape == (camera.image_size[1], 2)


def test_floor_with_true_geometry(floor_dir, camera, truth_laser):
    """The calibrated camera with the true laser: the camera's floor pose is off by a few
    hundredths of a mm on the board (its floor_world_error_mm), so the floor's mean height too."""
    pts, counts = triangulate_scan(floor_dir, camera, truth_laser)
    assert len(counts) == FLOOR_FRAMES and counts.sum() == len(pts)
    assert counts.min() > 0.95 * camera.image_size[1]
    z = pts[:, 2]
    assert np.isfinite(z).all()
    assert abs(z.mean()) < 0.03
    assert np.median(np.abs(z)) < 0.06
    assert np.abs(z).mean() < 0.07


def test_beams_with_true_geometry(beams_dir, camera, truth_laser):
    errors = beam_errors(beams_dir, camera, truth_laser)
    assert sorted(h for h in errors if h > 0) == pytest.approx(sorted(BEAM_HEIGHTS_MM), abs=1e-4)
    for hb, e in errors.items():
        assert len(e) > 300, hb
        assert np.abs(e).mean() < 0.1, hb
        assert abs(e.mean()) < 0.03, hb


# --------------------------------------------------------------------------------------------
# Calibration


def test_params_round_trip(truth_laser):
    p = params_from_geometry(truth_laser)
    g = geometry_from_params(p, truth_laser.axis_point_mm[1])
    assert np.allclose(g.axis_dir, truth_laser.axis_dir, atol=1e-12)
    assert np.allclose(g.axis_point_mm, truth_laser.axis_point_mm, atol=1e-9)
    assert axis_angles_deg(truth_laser.axis_dir) == pytest.approx((0.4, 0.25), abs=1e-9)


def test_assign_levels():
    z = np.array([0.02, 0.01, 0.0, -0.01, 0.03, 6.3, 6.4, 6.35, 6.36, 6.33, 6.34, 6.35, 3.0])
    frame = np.zeros(len(z), np.int64)
    line = np.arange(len(z))
    lev = assign_levels(z, frame, line, (0.0, 6.35), flat_lines=1, flat_tol_mm=0.2)
    # the ends lack a neighbour; 0.03 and 6.3, 6.35 and 3.0 are neighbours across a step
    assert lev.tolist() == [-1, 0, 0, 0, -1, -1, 1, 1, 1, 1, 1, -1, -1]
    line[7:] += 1  # a gap in the lines breaks flatness there
    lev = assign_levels(z, frame, line, (0.0, 6.35), flat_lines=1, flat_tol_mm=0.2)
    assert lev[6] == -1 and lev[7] == -1


def _plane_misfit(a: LaserGeometry, b: LaserGeometry, microsteps: np.ndarray
                  ) -> tuple[float, float]:
    """Largest floor-line X difference over the task space (mm) and normal angle (deg)."""
    y = np.linspace(-500.0, 0.0, 11)
    dx = np.abs(a.floor_x(microsteps[:, None], y) - b.floor_x(microsteps[:, None], y))
    dx60 = np.abs(a.floor_x(microsteps[:, None], y, 60.0) - b.floor_x(microsteps[:, None], y, 60.0))
    na, _ = a.plane(microsteps)
    nb, _ = b.plane(microsteps)
    ang = np.degrees(np.arccos(np.clip(np.sum(na * nb, axis=-1), -1, 1)))
    return float(max(dx.max(), dx60.max())), float(ang.max())


def test_floor_calibration_recovers_the_planes(floor_calibration, truth_laser, floor_dir):
    cal = floor_calibration
    nominal = LaserGeometry.from_rig()
    ms = read_scan_truth(floor_dir).stripes.microsteps.astype(np.float64)
    dx0, ang0 = _plane_misfit(nominal, truth_laser, ms)
    assert dx0 > 10.0 and ang0 > 0.2  # the start is far off
    dx, ang = _plane_misfit(cal.geometry, truth_laser, ms)
    assert dx < 0.05 and ang < 0.003, (dx, ang)
    assert cal.geometry.angle0_deg == pytest.approx(truth_laser.angle0_deg, abs=0.003)
    yaw, tilt = axis_angles_deg(cal.geometry.axis_dir)
    assert yaw == pytest.approx(0.4, abs=0.01) and tilt == pytest.approx(0.25, abs=0.01)
    assert cal.success
    st = cal.floor_stats
    assert st.n > 0.95 * FLOOR_FRAMES * 768
    assert abs(st.mean_mm) < 0.01 and st.mae_mm < 0.07
    assert cal.fitted == ("axis_x_mm", "axis_z_mm", "yaw_deg", "tilt_deg", "angle0_deg")
    text = "\n".join(cal.report())
    assert "floor scan residuals" in text


def test_calibration_file(floor_calibration, floor_dir, tmp_path):
    p = save_laser_calibration(floor_calibration, tmp_path / "laser.yaml")
    assert load_laser_geometry(p) == floor_calibration.geometry
    doc = json.loads(p.read_text())
    assert doc["model"] == "exact" and doc["fit"]["floor"]["n"] == floor_calibration.floor_stats.n
    assert load_laser_geometry(floor_dir / "truth" / "laser.json") == \
        read_scan_truth(floor_dir).laser
    bad = tmp_path / "bad.yaml"
    for text, needle in (("{", "bad JSON"), ('{"format": "other"}', "not an exact-model"),
                         ('{"axis_dir": [0, 1, 0]}', "lacks")):
        bad.write_text(text)
        with pytest.raises(UserError, match=needle):
            load_laser_geometry(bad)
    with pytest.raises(UserError, match="not found"):
        load_laser_geometry(tmp_path / "none.yaml")


def test_floor_calibration_measures_the_beams(user_floor_calibration, beams_dir, camera):
    """The issue's figure: four-beam scene, mean absolute height error <= 0.1 mm (calibrated
    camera, laser calibrated from the floor scan with it)."""
    errors = beam_errors(beams_dir, camera, user_floor_calibration.geometry)
    tops = np.concatenate([e for hb, e in errors.items() if hb > 0])
    assert np.abs(tops).mean() < 0.1
    assert abs(tops.mean()) < 0.03
    for hb, e in errors.items():
        assert np.abs(e).mean() < 0.1, hb


def test_calibration_with_known_heights(floor_dir, beams_dir, camera, true_camera, truth_laser):
    """Heights with the calibrated camera; the fitted planes against the true ones with the
    true camera (with a calibrated one the planes absorb the camera's error)."""
    check = calibrate_laser([floor_dir], camera, known_scans=[beams_dir],
                            known_heights_mm=BEAM_HEIGHTS_MM, fit_known=False)
    stats = check.known_stats()
    assert [s.height_mm for s in stats] == [0.0, *BEAM_HEIGHTS_MM]
    for s in stats:
        assert s.n > 200 and s.mae_mm < 0.1 and abs(s.mean_mm) < 0.05, s
    user_fit = calibrate_laser([floor_dir], camera, known_scans=[beams_dir],
                               known_heights_mm=BEAM_HEIGHTS_MM)
    assert user_fit.known_overall().mae_mm < 0.1
    camera = true_camera
    fit = calibrate_laser([floor_dir], camera, known_scans=[beams_dir],
                          known_heights_mm=BEAM_HEIGHTS_MM)
    assert fit.fit_known
    ms = read_scan_truth(floor_dir).stripes.microsteps.astype(np.float64)
    dx, ang = _plane_misfit(fit.geometry, truth_laser, ms)
    assert dx < 0.05 and ang < 0.003, (dx, ang)
    assert fit.known_overall().mae_mm < 0.1
    assert any(line.startswith("fitted") for line in fit.report())
    only = calibrate_laser([], camera, known_scans=[beams_dir], known_heights_mm=BEAM_HEIGHTS_MM)
    dx, ang = _plane_misfit(only.geometry, truth_laser, ms)
    assert dx < 0.05 and ang < 0.003, (dx, ang)
    assert only.floor_residual_mm.size == 0 and only.known_overall().mae_mm < 0.1
    with pytest.raises(UserError, match="known-height"):
        calibrate_laser([floor_dir], camera, known_scans=[beams_dir])
    with pytest.raises(UserError, match="bare floor"):
        calibrate_laser([], camera)


def test_angle_per_microstep_from_known_heights(floor_dir, beams_dir, camera, truth_laser):
    fit = calibrate_laser([floor_dir], camera, known_scans=[beams_dir],
                          known_heights_mm=BEAM_HEIGHTS_MM, fit_deg_per_microstep=True)
    assert "deg_per_microstep" in fit.fitted
    assert fit.geometry.deg_per_microstep == pytest.approx(truth_laser.deg_per_microstep,
                                                           rel=2e-3)
    for s in fit.known_stats():  # calibrated camera: its error adds a few hundredths of a mm
        assert s.mae_mm < 0.1 and abs(s.mean_mm) < 0.05, s


def test_extract_scan_full_band_matches(floor_dir, true_camera, truth_laser):
    camera = true_camera
    a = extract_scan(floor_dir, camera, truth_laser)
    b = extract_scan(floor_dir, camera, truth_laser, band="full")
    assert np.array_equal(a.counts, b.counts)
    assert np.allclose(a.uv, b.uv, atol=1e-9)
    with pytest.raises(ValueError, match="band"):
        extract_scan(floor_dir, camera, truth_laser, band="wide")
    other = dataclasses.replace(camera, image_size=(640, 480))
    with pytest.raises(UserError, match="manifest.json: image is 1024x768"):
        extract_scan(floor_dir, other, truth_laser)


def table() -> str:
    """The measured figures (run ``python tests/test_triangulation.py``)."""
    floor, beams = scan_set("floor", frames=FLOOR_FRAMES), scan_set("beams", frames=BEAM_FRAMES)
    cam = load_camera(floor / "truth" / "scan_camera.yaml")
    true = read_scan_truth(floor).laser
    pts, _ = triangulate_scan(floor, cam, true)
    z = pts[:, 2]
    out = [f"floor scan ({FLOOR_FRAMES} frames), true geometry: {len(z)} points, mean "
           f"{z.mean():+.4f}, abs {np.abs(z).mean():.4f}, sd {z.std():.4f} mm",
           f"beams scan ({BEAM_FRAMES} frames), height error on flat true surfaces:",
           " true laser geometry:"]
    out += summary(beam_errors(beams, cam, true))
    cal = calibrate_laser([floor], cam, LaserGeometry.from_rig())
    ms = read_scan_truth(floor).stripes.microsteps.astype(np.float64)
    dx, ang = _plane_misfit(cal.geometry, true, ms)
    out.append(f" calibrated from the floor scan (from nominal): plane misfit {dx:.4f} mm on the "
               f"floor/at 60 mm, {ang:.5f} deg")
    out += ["   " + line for line in cal.report()]
    out += summary(beam_errors(beams, cam, cal.geometry))
    dx0, ang0 = _plane_misfit(LaserGeometry.from_rig(), true, ms)
    out.append(f" nominal geometry (plane misfit {dx0:.1f} mm, {ang0:.3f} deg):")
    out += summary(beam_errors(beams, cam, LaserGeometry.from_rig()))
    return "\n".join(out)


if __name__ == "__main__":
    print(table())
