"""The stripe extractor's faster inner functions give exactly what their first versions gave.

The dynamic programme over the lines (``stripe_path.best_path``: jump prices computed with
numpy at once, an unrolled loop for up to 3 candidates), the candidate search, the noise
estimate (on the sampled differences only), the saturation test against a whole level, the
plateau width, the runs and the choice windows were rewritten for speed. Their first
versions are kept unchanged in ``tests/stripe_reference.py``; here the whole extractor runs
once with the fast functions and once with the first ones patched in, on the benchmark's
frames (``benchmarks/bench_stripe.py``: rows and columns, in a band, on whole lines, without
a laser-off image, colour, 16-bit and float, lines outside the band, other options) and on the
real images of ``../shared/data/laser_real/``, and every field of every
:class:`~dozervision.laser.stripe.Stripe` must be bit-identical. The path alone is also
compared on random candidates with 1-5 per line, and over several stretches at once.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import stripe_reference
from conftest import SHARED_DATA

from dozervision.laser import stripe
from dozervision.laser.stripe import band_from_line, extract_stripe
from dozervision.laser.stripe_path import PathCosts, best_path, best_path_windows, choice_windows

REAL = SHARED_DATA / "laser_real"
FIELDS = ("position_px", "peak", "width_px", "saturated", "ambiguous", "orientation",
          "estimator", "snr", "signal", "signals", "candidates_px", "candidate_snr")


def _bench():
    """benchmarks/bench_stripe.py as a module (its frame generator)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_stripe.py"
    spec = importlib.util.spec_from_file_location("bench_stripe", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("bench_stripe", mod)
    spec.loader.exec_module(mod)
    return mod


def _bench_calls() -> list[tuple[str, tuple, dict]]:
    """(name, args, keywords) of extract_stripe on the benchmark's frames."""
    bs = _bench()
    calls = []
    for orientation in ("rows", "columns"):
        rng = np.random.default_rng(7)
        n_lines, n_search = (bs.W, bs.H) if orientation == "columns" else (bs.H, bs.W)
        for k in range(2):
            on, off, floor = bs.synth_frame(rng, 0.3 * n_search + 0.1 * n_search * k,
                                            orientation)
            band = band_from_line(floor, n_lines, shift_px=bs.SHIFT_PX, margin_px=bs.MARGIN_PX)
            kw = {"orientation": orientation}
            calls += [(f"{orientation}{k}-band", (on, off), {**kw, "band": band}),
                      (f"{orientation}{k}-whole", (on, off), kw),
                      (f"{orientation}{k}-no-off", (on, None), kw)]
            if orientation == "rows" and k == 0:  # other depths, lines out of the band, options
                odd = band.copy()
                odd[100:200], odd[300:310, 0], odd[400:420, 1] = np.nan, -50.0, 5000.0
                for depth, (a, b) in {"16-bit": (on.astype(np.uint16) * 257,
                                                 off.astype(np.uint16) * 257),
                                      "float": (on.astype(np.float32),
                                                off.astype(np.float32))}.items():
                    calls += [(f"{depth}-band", (a, b), {**kw, "band": odd}),
                              (f"{depth}-no-off", (a, None), kw)]
                calls += [("2-candidates", (on, None), {**kw, "candidates": 2}),
                          ("5-candidates", (on, None), {**kw, "candidates": 5}),
                          ("saturation-given", (on, off), {**kw, "saturation_level": 200.5}),
                          ("min-peak", (on, off), {**kw, "min_peak": 30.0}),
                          ("tiny", (on[:7, :9], off[:7, :9]), kw)]
            if orientation == "rows":
                con, coff = bs._colour(on, off)
                calls += [(f"colour{k}", (con, coff), {**kw, "band": band}),
                          (f"colour{k}-running-mean", (con, coff),
                           {**kw, "band": band, "choose": "running_mean"})]
    return calls


def _real_calls() -> list[tuple[str, tuple, dict]]:
    """(name, args, keywords) of extract_stripe on the real images, several ways."""
    calls = []
    for path in sorted(REAL.glob("*.png")):
        if path.stem == "charuco_board":
            continue
        on = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        off = cv2.imread(str(REAL / "charuco_board.png"), cv2.IMREAD_UNCHANGED) \
            if path.stem.startswith("charuco") else None
        calls += [(f"{path.stem}-auto", (on, off), {"orientation": "auto"}),
                  (f"{path.stem}-rows-no-off", (on, None), {"orientation": "rows"}),
                  (f"{path.stem}-grey", (on, off), {"orientation": "rows", "channel": "grey"}),
                  (f"{path.stem}-columns", (on, None),
                   {"orientation": "columns", "path_costs": PathCosts(skip_cost=0.3)})]
    return calls


def _same(a, b) -> bool:
    if isinstance(a, (str, tuple)):
        return a == b
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def _compare(calls, monkeypatch) -> None:
    fast = [extract_stripe(*args, **kw) for _, args, kw in calls]
    for name, fn in stripe_reference.reference_functions().items():
        monkeypatch.setattr(stripe, name, fn)
    first = [extract_stripe(*args, **kw) for _, args, kw in calls]
    differ = [(name, f) for (name, _, _), s, r in zip(calls, fast, first, strict=True)
              for f in FIELDS if not _same(getattr(s, f), getattr(r, f))]
    assert not differ, differ
    assert sum(int(np.isfinite(s.position_px).sum()) for s in fast) > 1000  # not vacuous


def test_the_same_stripes_on_the_benchmark_frames(monkeypatch):
    _compare(_bench_calls(), monkeypatch)


@pytest.mark.realdata
def test_the_same_stripes_on_the_real_images(monkeypatch):
    if not REAL.is_dir():
        pytest.skip(f"{REAL} not present")
    _compare(_real_calls(), monkeypatch)


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])
def test_the_same_path_on_random_candidates(k):
    """Candidates around a wandering line, with parallel pieces, steps, gaps and ties."""
    rng = np.random.default_rng(k)
    for trial in range(60):
        n = int(rng.integers(1, 150))
        line = np.cumsum(rng.normal(0.0, 2.0, n)) + 300.0
        pos = line[:, None] + rng.choice([0, 0, 2, 5, -30, 80], size=(n, k))
        pos += np.round(rng.normal(0.0, 1.0, (n, k)), 1)  # rounded: equal prices happen
        pos[rng.random((n, k)) < rng.random()] = np.nan
        score = np.round(rng.random((n, k)), 2)
        costs = PathCosts(skip_cost=float(rng.choice([0.0, 0.3])),
                          step_px=float(rng.choice([6.0, 12.0])),
                          restart_cost=float(rng.choice([2.0, 4.0])))
        got, want = best_path(pos, score, costs), stripe_reference.best_path(pos, score, costs)
        assert got.dtype == want.dtype and np.array_equal(got, want), (k, trial)


def test_the_same_choice_windows():
    rng = np.random.default_rng(3)
    for trial in range(500):
        n, margin = int(rng.integers(0, 120)), int(rng.integers(0, 12))
        multi = rng.random(n) < 0.2 * rng.random()
        assert choice_windows(multi, margin) == \
            stripe_reference.choice_windows(multi, margin), trial


def test_the_same_paths_over_several_stretches_at_once():
    """best_path_windows (one numpy pass for all stretches) = best_path on each in turn."""
    rng = np.random.default_rng(11)
    for trial in range(40):
        n = int(rng.integers(30, 300))
        pos = 300.0 + np.cumsum(rng.normal(0.0, 2.0, n))[:, None] + \
            rng.choice([0, 4, -25, 60], size=(n, 3))
        pos[rng.random((n, 3)) < 0.4] = np.nan
        score = np.round(rng.random((n, 3)), 2)
        multi = rng.random(n) < 0.05
        windows = choice_windows(multi, int(rng.integers(0, 12)))
        got = best_path_windows(pos, score, windows, PathCosts())
        want = stripe_reference.best_path_windows(pos, score, windows, PathCosts())
        assert len(got) == len(want) and all(
            np.array_equal(a, b) for a, b in zip(got, want, strict=True)), trial


def test_a_float64_image_without_a_laser_off_image_is_taken_as_float32():
    """The background estimate of a float64 image is float32; the two met in the subtraction
    and raised a dtype error. The stripe is found as in the float32 image."""
    rng = np.random.default_rng(3)
    img = rng.normal(20.0, 2.0, (120, 160))
    rows = np.arange(120)[:, None]
    centre = 60.0 + 0.05 * np.arange(160)[None, :]
    img += 180.0 * np.exp(-0.5 * ((rows - centre) / 1.3) ** 2)
    s64 = extract_stripe(img, None, orientation="columns")
    s32 = extract_stripe(img.astype(np.float32), None, orientation="columns")
    assert np.isfinite(s64.position_px).mean() > 0.95
    assert np.nanmax(np.abs(s64.position_px - centre.ravel())) < 0.2
    np.testing.assert_array_equal(s64.position_px, s32.position_px)
