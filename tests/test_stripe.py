"""Stripe extraction against an exact stripe model with a known sub-pixel centre.

The model (:func:`render`): a beam of Gaussian section integrated over each pixel's area (exact
along the search axis with the normal CDF, 4 sub-samples across it) along a sloped, gently
curved line; then optical blur, speckle (multiplicative noise correlated over about 1.5 px),
ambient light with texture, independent additive sensor noise in the laser-on and laser-off
images, and 8-bit quantisation with saturation. The truth is the line's centre averaged over
each column's width. Optional: a bright reflection, a second stripe piece, occluded columns.

``python tests/test_stripe.py`` prints every estimator's bias and RMS error per condition.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest
from scipy.special import ndtr

from dozervision.laser.estimators import BeamSections, _gauss3_raw
from dozervision.laser.stripe import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    ReferenceLine,
    Stripe,
    band_from_line,
    beam_sigma_from_width,
    estimate_background,
    extract_stripe,
    fit_reference_line,
    offsets,
    orientation_from_direction,
    subtract_background,
)


@dataclass(frozen=True)
class Scene:
    """One synthetic stripe image pair. Lengths in px, levels in grey levels (0-255)."""

    width: int = 320
    height: int = 200
    centre_v: float = 100.0  # stripe centre at the middle column
    slope: float = 0.037  # dv/du
    curvature: float = 2e-5  # d2v/du2
    sigma: float = 1.3  # beam sd along v before blur
    amplitude: float = 150.0  # beam peak on a pixel centred on it, before speckle
    blur: float = 0.5  # optical blur sd
    speckle: float = 0.0  # speckle contrast (sd of the multiplicative factor)
    speckle_corr: float = 1.5  # speckle grain sd
    noise_sd: float = 2.0  # additive sensor noise in each image
    ambient: float = 50.0  # mean ambient level, textured +-20
    texture_px: int = 8  # size of the ambient texture's cells
    occluded: tuple[tuple[int, int], ...] = ()  # column ranges with no stripe [a, b)
    reflection: tuple[int, int, float, float] | None = None  # cols [a, b), row, level
    second: tuple[int, int, float, float] | None = None  # cols [a, b), dv, relative level


def truth_of(scene: Scene, sub: int = 4) -> np.ndarray:
    """True stripe centre v (px) of every column, averaged over the column's width."""
    du = (np.arange(sub) + 0.5) / sub - 0.5
    u = np.arange(scene.width)[:, None] + du[None, :]
    x = u - scene.width / 2
    return (scene.centre_v + scene.slope * x + scene.curvature * x * x).mean(axis=1)


def _beam(scene: Scene, centre: np.ndarray, level: float, sub: int = 4) -> np.ndarray:
    """Beam light per pixel (H, W): the Gaussian beam section integrated over each pixel area."""
    v = np.arange(scene.height, dtype=np.float64)[:, None, None]
    c = centre[None, :, :]
    s = scene.sigma
    frac = ndtr((v + 0.5 - c) / s) - ndtr((v - 0.5 - c) / s)
    return level * math.sqrt(2 * math.pi) * s * frac.mean(axis=2)


def render(scene: Scene, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(laser-on uint8, laser-off uint8, true centre v per column, NaN where occluded)."""
    rng = np.random.default_rng(seed)
    sub = 4
    du = (np.arange(sub) + 0.5) / sub - 0.5
    u = np.arange(scene.width)[:, None] + du[None, :]
    x = u - scene.width / 2
    centre = scene.centre_v + scene.slope * x + scene.curvature * x * x
    beam = _beam(scene, centre, scene.amplitude, sub)
    cols = np.ones(scene.width, bool)
    for a, b in scene.occluded:
        cols[a:b] = False
    beam[:, ~cols] = 0.0
    if scene.second is not None:
        a, b, dv, rel = scene.second
        extra = _beam(scene, centre + dv, scene.amplitude * rel, sub)
        beam[:, a:b] += extra[:, a:b]
    if scene.blur > 0:
        beam = cv2.GaussianBlur(beam, (0, 0), scene.blur)
    if scene.speckle > 0:
        n = cv2.GaussianBlur(rng.standard_normal(beam.shape), (0, 0), scene.speckle_corr)
        n /= n.std()
        beam *= np.maximum(1.0 + scene.speckle * n, 0.0)
    cells = (scene.height // scene.texture_px, scene.width // scene.texture_px)
    tex = cv2.resize(rng.random(cells), (scene.width, scene.height),
                     interpolation=cv2.INTER_CUBIC)
    amb = scene.ambient + 40.0 * (tex - 0.5)
    light = amb + beam
    if scene.reflection is not None:
        a, b, row, level = scene.reflection
        vv = np.arange(scene.height)[:, None]
        light[:, a:b] += level * np.exp(-0.5 * ((vv - row) / 3.0) ** 2)
    def q(img: np.ndarray) -> np.ndarray:
        noisy = img + rng.normal(0.0, scene.noise_sd, img.shape) if scene.noise_sd else img
        return np.clip(np.round(noisy), 0, 255).astype(np.uint8)
    truth = truth_of(scene, sub)
    truth[~cols] = np.nan
    return q(light), q(amb), truth


def errors(stripe: Stripe, truth: np.ndarray) -> np.ndarray:
    ok = np.isfinite(truth)
    return stripe.position_px[ok] - truth[ok]


# The conditions of the measurement table. "realistic": the sensor model of the synthetic rig
# (noise sd 2, blur 0.6) and a beam peak of 150 grey levels over an ambient of 50.
CONDITIONS: dict[str, Scene] = {
    "clean (no noise)": Scene(noise_sd=0.0),
    "realistic noise": Scene(),
    "noise, sharp beam sd 0.8": Scene(sigma=0.8, blur=0.3),
    "noise, weak beam peak 40": Scene(amplitude=40.0),
    "noise + speckle 0.1": Scene(speckle=0.1),
    "noise + speckle 0.3": Scene(speckle=0.3),
    "saturated (peak 400)": Scene(amplitude=400.0),
    "saturated + speckle 0.3": Scene(amplitude=400.0, speckle=0.3),
    "heavily saturated (1000)": Scene(amplitude=1000.0),
    "wide beam sd 2.5": Scene(sigma=2.5),
}


def measure(scene: Scene, estimator: str, frames: int = 6, raw_gauss3: bool = False,
            **kw) -> tuple[float, float, float, float]:
    """(bias, sd, RMS px, fraction missed) of one estimator over ``frames`` renders.

    Bias, sd and RMS are over the points found; a column with a true stripe and no estimate
    is missed.
    """
    errs = []
    for seed in range(frames):
        on, off, truth = render(scene, seed)
        if raw_gauss3:
            pos = _raw_gauss3_positions(on, off)
            ok = np.isfinite(truth)
            errs.append(pos[ok] - truth[ok])
        else:
            errs.append(errors(extract_stripe(on, off, estimator=estimator, **kw), truth))
    e = np.concatenate(errs)
    found = np.isfinite(e)
    e = e[found]
    return float(e.mean()), float(e.std()), float(np.sqrt(np.mean(e * e))), 1 - found.mean()


def _raw_gauss3_positions(on: np.ndarray, off: np.ndarray) -> np.ndarray:
    """3-point fit without the saturation fallback, for the table only."""
    import dozervision.laser.stripe as st

    saved = st.ESTIMATORS["gauss3"]
    st.ESTIMATORS["gauss3"] = _gauss3_raw
    try:
        return extract_stripe(on, off, estimator="gauss3").position_px
    finally:
        st.ESTIMATORS["gauss3"] = saved


def table(frames: int = 6) -> str:
    """The measurement table: bias / RMS px per estimator and condition (missed points %)."""
    names = [*ESTIMATORS, "gauss3, no sat. fallback"]
    head = f"{'condition':28s}" + "".join(f"{n[:20]:>21s}" for n in names)
    lines = [head, f"{'':28s}" + "".join(f"{'bias / RMS px':>21s}" for _ in names)]
    for cname, scene in CONDITIONS.items():
        row = f"{cname:28s}"
        for n in names:
            raw = n.startswith("gauss3,")
            b, _sd, r, miss = measure(scene, "gauss3" if raw else n, frames, raw_gauss3=raw)
            row += f"{b:+7.3f} /{r:6.3f}" + (f" {miss:4.0%}" if miss else "     ")
        lines.append(row)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# background


def test_subtract_background_never_wraps():
    on = np.array([[10, 200, 255]], np.uint8)
    off = np.array([[20, 100, 0]], np.uint8)
    assert subtract_background(on, off).tolist() == [[0, 100, 255]]
    signed = subtract_background(on, off, signed=True)
    assert signed.dtype == np.int16 and signed.tolist() == [[-10, 100, 255]]
    s16 = subtract_background(on.astype(np.uint16), off.astype(np.uint16))
    assert s16.dtype == np.uint16 and s16.tolist() == [[0, 100, 255]]
    f = subtract_background(on.astype(np.float32), off.astype(np.float32))
    assert f.tolist() == [[0, 100, 255]]
    with pytest.raises(ValueError, match="laser-off"):
        subtract_background(on, off[:, :2])


def test_estimate_background_recovers_the_stripe():
    # the estimate assumes ambient light that varies slowly over its segment (21 px)
    scene = Scene(ambient=60.0, texture_px=40)
    on, off, truth = render(scene, 3)
    bg = estimate_background(on)
    assert bg.shape == on.shape and bg.dtype == on.dtype
    # away from the stripe the estimate follows the lower envelope of the noise
    far = np.abs(np.arange(scene.height)[:, None] - truth[None, :]) > 10
    lift = (off.astype(float) - bg.astype(float))[far]
    assert -1.0 < np.median(lift) < 2 * scene.noise_sd + 1
    s = extract_stripe(on, None)
    e = errors(s, truth)
    assert np.all(s.valid) and np.sqrt(np.mean(e * e)) < 0.1


# --------------------------------------------------------------------------------------------
# accuracy of the estimators


@pytest.mark.parametrize("name", ["centroid", "gauss3", "steger"])
def test_clean_stripe_is_unbiased(name):
    b, _sd, r, miss = measure(CONDITIONS["clean (no noise)"], name, frames=2)
    assert abs(b) < 0.01 and r < 0.03 and miss == 0, (b, r)


def test_reference_mean_is_worse_but_unbiased_on_clean_stripes():
    b, _sd, r, _miss = measure(CONDITIONS["clean (no noise)"], "mean", frames=2)
    assert abs(b) < 0.02 and 0.05 < r < 0.35, (b, r)


def test_default_estimator_within_a_tenth_of_a_pixel_at_realistic_noise():
    for cname in ("realistic noise", "noise, sharp beam sd 0.8", "saturated (peak 400)",
                  "noise + speckle 0.1"):
        b, _sd, r, miss = measure(CONDITIONS[cname], DEFAULT_ESTIMATOR, frames=3)
        assert abs(b) < 0.02 and r <= 0.1 and miss == 0, (cname, b, r)


def test_gauss3_needs_its_saturation_fallback():
    scene = CONDITIONS["saturated (peak 400)"]
    _b, _sd, raw, raw_miss = measure(scene, "gauss3", frames=2, raw_gauss3=True)
    _b, _sd, handled, miss = measure(scene, "gauss3", frames=2)
    assert (raw > 0.2 or raw_miss > 0.2) and handled < 0.1 and miss == 0, (raw, handled)


def test_speckle_sets_a_floor_for_every_estimator():
    for name in ESTIMATORS:
        _b, _sd, r, _miss = measure(CONDITIONS["noise + speckle 0.3"], name, frames=2)
        assert 0.1 < r < 0.5, (name, r)


def test_quality_fields():
    on, off, truth = render(Scene(amplitude=400.0, occluded=((0, 20),)), 1)
    s = extract_stripe(on, off)
    assert s.saturated[20:].mean() > 0.95 and not s.saturated[:20].any()
    # (blur spills some light into the last occluded columns)
    assert np.all(s.peak[20:] > 150) and np.all(s.peak[:18] == 0)
    assert np.all(s.width_px[20:] >= 5) and np.all(s.width_px[:18] == 0)
    on, off, truth = render(Scene(), 1)
    s = extract_stripe(on, off)
    assert not s.saturated.any() and not s.ambiguous.any()
    assert np.all((s.width_px >= 3) & (s.width_px <= 7))
    assert 110 < np.median(s.peak) < 160


def test_beam_sigma_given_or_measured_gives_the_same_answer():
    on, off, truth = render(Scene(), 2)
    a = extract_stripe(on, off)
    b = extract_stripe(on, off, beam_sigma_px=math.hypot(1.3, 0.5))
    assert np.nanmax(np.abs(a.position_px - b.position_px)) < 0.05
    assert beam_sigma_from_width(3.9, 0.15) == pytest.approx(1.0, abs=0.01)


# --------------------------------------------------------------------------------------------
# band, reflections, ambiguity, gaps


def test_band_rejects_a_brighter_reflection():
    # without a band a short reflection is a second piece and the running mean rejects it
    scene = Scene(reflection=(100, 180, 30.0, 250.0))
    on, off, truth = render(scene, 4)
    free = extract_stripe(on, off)
    assert free.ambiguous[105:175].all() and not free.ambiguous[:95].any()
    assert np.all(np.abs(free.position_px - truth) < 0.5)
    # ... but one along the whole stripe is as continuous as the stripe: the brightest piece
    # takes it, the path has no reason to prefer either; the band excludes it
    scene = Scene(reflection=(0, 320, 30.0, 250.0))
    on, off, truth = render(scene, 4)
    free = extract_stripe(on, off, choose="brightest")
    assert np.all(np.abs(free.position_px - 30.0) < 2)
    band = band_from_line(truth, scene.width, shift_px=-25.0, margin_px=6.0)
    s = extract_stripe(on, off, band=band)
    e = errors(s, truth)
    assert np.all(s.valid) and np.sqrt(np.mean(e * e)) < 0.1 and not s.ambiguous.any()
    # a constant band given as a pair of numbers works the same
    s2 = extract_stripe(on, off, band=(60.0, 140.0))
    assert np.allclose(s2.position_px, s.position_px)


def test_second_piece_keeps_the_one_nearer_the_running_mean():
    scene = Scene(second=(150, 175, 14.0, 1.4))  # brighter, 14 px below, 25 columns
    on, off, truth = render(scene, 5)
    s = extract_stripe(on, off)
    assert s.ambiguous[152:173].all()
    assert not s.ambiguous[:140].any() and not s.ambiguous[185:].any()
    e = s.position_px - truth
    assert np.all(np.abs(e) < 0.3), np.abs(e).max()
    # a piece closer than the largest beam width is part of the beam, not a second piece
    on, off, truth = render(Scene(second=(150, 175, 3.0, 0.5)), 5)
    assert not extract_stripe(on, off).ambiguous.any()


def test_columns_without_stripe_are_gaps():
    scene = Scene(occluded=((0, 10), (100, 140), (310, 320)))
    on, off, truth = render(scene, 6)
    s = extract_stripe(on, off)
    assert np.array_equal(s.valid, np.isfinite(truth))
    assert s.coverage == pytest.approx(np.isfinite(truth).mean())
    band = np.tile([60.0, 140.0], (scene.width, 1))
    band[200:210] = np.nan  # lines not to search
    s = extract_stripe(on, off, band=band)
    assert not s.valid[200:210].any() and s.valid[210:300].all()
    blank = extract_stripe(off, off)
    assert not blank.valid.any() and blank.coverage == 0.0


def test_rows_orientation_is_the_transpose():
    on, off, truth = render(Scene(), 7)
    a = extract_stripe(on, off)
    b = extract_stripe(np.ascontiguousarray(on.T), np.ascontiguousarray(off.T),
                       orientation="rows", band=(60, 140))
    assert np.allclose(a.position_px, b.position_px, atol=1e-4)
    ua, va = a.uv()
    ub, vb = b.uv()
    assert np.allclose(ua, vb) and np.allclose(va, ub, atol=1e-4)
    pts = b.points_uv()
    assert pts.shape == (len(b), 2) and np.allclose(pts[:, 1], np.arange(len(b)))
    assert orientation_from_direction(100.0, 5.0) == "columns"
    assert orientation_from_direction(-3.0, 90.0) == "rows"


def test_uint16_images():
    on, off, truth = render(Scene(), 8)
    s8 = extract_stripe(on, off)
    s16 = extract_stripe(on.astype(np.uint16) * 16, off.astype(np.uint16) * 16,
                         saturation_level=4095, min_peak=320)
    assert np.allclose(s8.position_px, s16.position_px, atol=1e-4)


def test_bad_arguments():
    on, off, _ = render(Scene(), 0)
    with pytest.raises(ValueError, match="unknown stripe estimator"):
        extract_stripe(on, off, estimator="fancy")
    with pytest.raises(ValueError, match="orientation"):
        extract_stripe(on, off, orientation="diagonal")
    with pytest.raises(ValueError, match="band"):
        extract_stripe(on, off, band=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="grey or colour"):
        extract_stripe(np.dstack([on] * 2), np.dstack([off] * 2))
    with pytest.raises(ValueError, match="colour image"):
        extract_stripe(on, off, channel="red")
    with pytest.raises(ValueError, match="choose"):
        extract_stripe(on, off, choose="nearest")
    # a colour frame of a grey scene gives the grey answer
    grey = extract_stripe(on, off, channel="grey")
    colour = extract_stripe(np.dstack([on] * 3), np.dstack([off] * 3), channel="grey")
    assert np.allclose(grey.position_px, colour.position_px, equal_nan=True)


def test_estimators_share_one_interface():
    on, off, truth = render(Scene(), 9)
    for name, fn in ESTIMATORS.items():
        s = extract_stripe(on, off, estimator=name)
        assert s.estimator == name and np.all(s.valid)
        assert callable(fn)
    assert {"mean", "centroid", "gauss3", "steger"} <= set(ESTIMATORS)
    assert BeamSections.__doc__


# --------------------------------------------------------------------------------------------
# reference line and c'


def test_reference_line_ignores_stones_on_the_floor():
    scene = Scene(curvature=0.0, occluded=((250, 255),))
    on, off, truth = render(scene, 10)
    # stones on part of the floor: raise the stripe there by rendering it shifted
    raised = dataclasses.replace(scene, centre_v=scene.centre_v - 12.0)
    on2, _, truth2 = render(raised, 10)
    on[:, 60:110] = on2[:, 60:110]
    truth[60:110] = truth2[60:110]
    s = extract_stripe(on, off)
    line = fit_reference_line(s, (0, 200))
    assert isinstance(line, ReferenceLine) and line.orientation == "columns"
    assert line.slope == pytest.approx(scene.slope, abs=1e-3)
    floor_truth = truth_of(scene)
    assert np.max(np.abs(line.position_at(np.arange(320)) - floor_truth)) < 0.05
    assert line.n_inliers >= 140 and line.rms_px < 0.1
    c = offsets(s, line)
    assert np.allclose(c[60:110], -12.0, atol=0.15)
    assert np.all(np.abs(c[150:250]) < 0.3) and np.all(np.isnan(c[250:255]))
    # plain points and a bool mask work the same
    pts = s.points_uv()
    mask = pts[:, 0] <= 200
    line2 = fit_reference_line(pts, mask)
    assert np.allclose(line2.position_at([0, 319]), line.position_at([0, 319]), atol=1e-6)
    assert np.allclose(offsets(pts, line2), c[s.valid], atol=1e-6, equal_nan=True)


def test_curved_reference_line_and_rows():
    rng = np.random.default_rng(3)
    u = np.arange(0, 1024, dtype=float)
    v = 400 + 0.02 * u + 3e-5 * (u - 512) ** 2 + rng.normal(0, 0.05, u.size)
    v[300:420] -= 20  # material on the floor
    line = fit_reference_line(np.stack([v, u], 1), orientation="rows", degree=2)
    assert line.orientation == "rows"
    c = offsets(np.stack([v, u], 1), line)
    assert np.allclose(c[300:420], -20, atol=0.2) and np.abs(c[:300]).max() < 0.25
    with pytest.raises(ValueError, match="too few"):
        fit_reference_line(np.zeros((2, 2)))


def test_band_from_reference_line():
    line = fit_reference_line(np.array([[0.0, 100.0], [10.0, 101.0], [20.0, 102.0]]))
    band = band_from_line(line, 30, shift_px=-40.0, margin_px=5.0)
    assert band.shape == (30, 2)
    assert band[0].tolist() == pytest.approx([55.0, 105.0])
    assert band[20].tolist() == pytest.approx([57.0, 107.0])


# --------------------------------------------------------------------------------------------
# the synthetic scan renderer's truth, when it exists


def _scan_renderer():
    if importlib.util.find_spec("dozervision.synth.scan") is None:
        pytest.skip("dozervision.synth.scan not present")
    try:
        from dozervision.synth.scan import scan_renderer
    except ImportError as exc:  # pragma: no cover - the renderer changed its interface
        pytest.skip(f"synthetic scan renderer not usable: {exc}")
    return scan_renderer


def _smooth_truth(pos: np.ndarray, n_lit: np.ndarray) -> np.ndarray:
    """Lines with one lit crossing whose truth changes by < 1 px to both neighbour lines.

    At a depth edge along the stripe (a beam's side), a line's pixels mix the stripe of the
    lines beside it through the blur: no per-line estimator can be right there.
    """
    ok = np.isfinite(pos) & (n_lit == 1)
    d = np.abs(np.diff(pos))
    step_ok = np.concatenate([[False], d < 1.0]) & np.concatenate([d < 1.0, [False]])
    return ok & step_ok


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["floor", "beams"])
def test_against_synthetic_scan_truth(scene):
    """The default estimator on the synthetic rig's rendered scans (speckle 0.2, noise 1.5)."""
    renderer = _scan_renderer()(scene)
    ms = list(renderer.scene.microsteps[::60])
    truth = renderer.truth(ms)
    off = renderer.laser_off()
    errs, found, n_smooth = [], 0, 0
    for k, m in enumerate(ms):
        s = extract_stripe(renderer.frame(m, k), off, orientation=truth.orientation)
        assert s.orientation == truth.orientation
        keep = _smooth_truth(truth.pos_px[k], truth.n_lit[k])
        e = s.position_px[keep] - truth.pos_px[k][keep]
        n_smooth += keep.sum()
        found += np.isfinite(e).sum()
        errs.append(e[np.isfinite(e)])
        # no stripe where the truth has none, except a line at a depth edge lit by the blur
        # of its neighbours' stripe
        assert (s.valid & (truth.n_lit[k] == 0) & (truth.n_shadowed[k] == 0)).sum() <= 2
    e = np.concatenate(errs)
    big = np.abs(e) > 1.0
    assert found >= 0.995 * n_smooth
    assert big.mean() < 0.002, big.sum()
    assert abs(e.mean()) < 0.02 and np.sqrt(np.mean(e[~big] ** 2)) <= 0.1


def scan_errors(scene: str, estimator: str = DEFAULT_ESTIMATOR, step: int = 25,
                noise: bool = True, speckle: bool = True) -> np.ndarray:
    """Stripe position errors (px) on the truth's clean lines of a rendered scan's frames."""
    renderer = _scan_renderer()(scene, noise=noise, speckle=speckle)
    ms = list(renderer.scene.microsteps[::step])
    truth = renderer.truth(ms)
    off = renderer.laser_off()
    errs = []
    for k, m in enumerate(ms):
        s = extract_stripe(renderer.frame(m, k), off, orientation=truth.orientation,
                           estimator=estimator)
        e = s.position_px[truth.clean[k]] - truth.pos_px[k][truth.clean[k]]
        errs.append(e[np.isfinite(e)])
    return np.concatenate(errs)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[np.abs(e) <= 1.0] ** 2)))


@pytest.mark.slow
def test_stone_pile_stripe_error():
    """On the stone pile the per-line estimators are limited by the stones themselves.

    Measured (clean lines, default centroid): 0.110 px RMS; without speckle and sensor noise
    0.075 px, against 0.025 px on the bare floor: a stone's curvature across the thin beam
    makes its beam section lopsided. The issue's 0.1 px is met on the floor and beams scans
    (test_against_synthetic_scan_truth), not here; this guards the figure we have.
    """
    e = scan_errors("pile")
    assert e.size > 5000 and (np.abs(e) > 1.0).mean() < 0.002
    assert abs(e.mean()) < 0.02 and _rms(e) < 0.12, _rms(e)


def scan_table() -> str:
    """RMS px on clean lines of the rendered scans, with and without speckle and noise."""
    lines = [f"{'scene':8s}{'estimator':10s}{'speckle+noise':>15s}{'neither':>10s}"]
    for scene in ("floor", "beams", "pile"):
        for est in ("centroid", "steger"):
            a = _rms(scan_errors(scene, est))
            b = _rms(scan_errors(scene, est, noise=False, speckle=False))
            lines.append(f"{scene:8s}{est:10s}{a:15.3f}{b:10.3f}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
    print(scan_table())
