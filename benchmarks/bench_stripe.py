"""Benchmark: stripe extraction per 1024x768 scan image against decoding that image's PNG.

Reprocessing a scan reads every frame from disk; extraction (and later triangulation) must
cost less than the decode it follows, so the ratio extraction / decode is the figure (aim
<= 1.0). A few realistic frames are synthesised (textured stone floor under ambient light,
sensor noise, a Gaussian beam with speckle that saturates in places, a pile that raises part
of the stripe, an occluded stretch, a reflection outside the search band), for a stripe
running down the image (one position per row, as on the synthetic rig) and across it (one
per column), and written as PNG to a temporary directory; each repeat decodes each frame
with ``cv2.imread`` and extracts its stripe, alternately, in one process. Medians over
frames and repeats; the ratio is the median of the per-image ratios. A last run does the
same for colour frames of a red laser (BGR: the laser in red, a little in green and blue),
searched with the channel rule ``auto`` (grey and the red excess, measured in red).

``--against TREE`` instead times this checkout's ``extract_stripe`` against the one of another
checkout ``TREE`` (e.g. a ``git worktree`` of an older commit), both imported into this process,
alternately on the same frames (in the band, on whole lines, without a laser-off image): the
figure is the median over the frames of the per-frame ratio of the best of ``--repeats`` CPU
times, which other work on the machine disturbs least.
"""

from __future__ import annotations

import argparse
import importlib
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.special import ndtr

from dozervision.laser.stripe import DEFAULT_ESTIMATOR, ESTIMATORS, band_from_line, extract_stripe

W, H = 1024, 768
SHIFT_PX = -70.0  # stripe displacement for the tallest expected material (raised -> up)
MARGIN_PX = 6.0


def _ambient(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Laser-off light: a stone floor texture under vignetted ambient light, grey levels."""
    fine = cv2.GaussianBlur(rng.random((h, w)), (0, 0), 2.0)
    fine = (fine - fine.mean()) / fine.std()
    coarse = cv2.resize(rng.random((h // 32, w // 32)), (w, h), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    return (55.0 + 12.0 * fine + 20.0 * (coarse - 0.5)) * (1.0 - 0.25 * r2)


def synth_frame(rng: np.random.Generator, floor_pos: float, orientation: str = "columns"
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(laser-on, laser-off, floor line position per line) of one stepper position, W x H.

    ``"columns"``: the stripe runs across the image (a v per column); ``"rows"``: down it.
    """
    n, m = (W, H) if orientation == "columns" else (H, W)  # lines, search
    u = np.arange(n, dtype=np.float64)
    floor = floor_pos + 0.03 * (u - n / 2) + 4e-5 * (u - n / 2) ** 2
    pile = np.clip(1.0 - np.abs(u - 0.6 * n) / (0.25 * n), 0.0, 1.0) ** 0.7
    stones = cv2.GaussianBlur(rng.random((1, n)), (0, 0), 4.0).ravel()
    centre = floor + SHIFT_PX * 0.8 * pile * (0.8 + 0.4 * (stones - stones.mean()) / stones.std())
    amp = 180.0 + 160.0 * np.exp(-0.5 * ((u - 0.45 * n) / 120.0) ** 2)  # saturates there
    amp[int(0.86 * n): int(0.91 * n)] = 0.0  # occluded by a stone's shadow
    sigma = 1.3
    lo = int(max(np.floor(centre.min()) - 12, 0))
    hi = int(min(np.ceil(centre.max()) + 13, m))
    v = np.arange(lo, hi, dtype=np.float64)[:, None]
    frac = ndtr((v + 0.5 - centre) / sigma) - ndtr((v - 0.5 - centre) / sigma)
    beam = np.zeros((m, n))
    beam[lo:hi] = amp * math.sqrt(2 * math.pi) * sigma * frac
    if orientation == "rows":
        beam = np.ascontiguousarray(beam.T)
    beam = cv2.GaussianBlur(beam, (0, 0), 0.6)
    speckle = cv2.GaussianBlur(rng.standard_normal((H, W)), (0, 0), 1.5)
    beam *= np.maximum(1.0 + 0.2 * speckle / speckle.std(), 0.0)
    amb = _ambient(rng, W, H)
    light = amb + beam
    light[40:60, 40:200] += 255.0  # a specular reflection far outside the band
    on = np.clip(np.round(light + rng.normal(0, 2.0, light.shape)), 0, 255).astype(np.uint8)
    off = np.clip(np.round(amb + rng.normal(0, 2.0, amb.shape)), 0, 255).astype(np.uint8)
    return on, off, floor


def _run(orientation: str, repeats: int, n_frames: int, tmp: Path) -> dict:
    rng = np.random.default_rng(7)
    n_lines, n_search = (W, H) if orientation == "columns" else (H, W)
    frames = []
    for k in range(n_frames):
        on, off, floor = synth_frame(rng, 0.3 * n_search + 0.1 * n_search * k, orientation)
        path = tmp / f"{orientation}_{k:04d}.png"
        cv2.imwrite(str(path), on)
        band = band_from_line(floor, n_lines, shift_px=SHIFT_PX, margin_px=MARGIN_PX)
        frames.append((path, off, band))
    size_kb = statistics.mean(f[0].stat().st_size for f in frames) / 1024
    kw = {"orientation": orientation}
    for path, off, band in frames:  # warm-up: caches, imports
        extract_stripe(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), off, band=band, **kw)
    t_dec: list[float] = []
    t_ext: list[float] = []
    t_free: list[float] = []
    t_est: dict[str, list[float]] = {name: [] for name in ESTIMATORS}
    coverage = []
    for _ in range(repeats):
        for path, off, band in frames:
            t0 = time.perf_counter()
            on = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            t1 = time.perf_counter()
            s = extract_stripe(on, off, band=band, **kw)
            t2 = time.perf_counter()
            extract_stripe(on, off, **kw)
            t3 = time.perf_counter()
            t_dec.append(t1 - t0)
            t_ext.append(t2 - t1)
            t_free.append(t3 - t2)
            coverage.append(s.coverage)
            for name in ESTIMATORS:
                t4 = time.perf_counter()
                extract_stripe(on, off, band=band, estimator=name, **kw)
                t_est[name].append(time.perf_counter() - t4)
    ratios = [e / d for e, d in zip(t_ext, t_dec, strict=True)]
    ratios_free = [e / d for e, d in zip(t_free, t_dec, strict=True)]
    m_dec, m_ext = statistics.median(t_dec), statistics.median(t_ext)
    print(f"stripe extraction, a position per {orientation[:-1]}, {n_frames} frames {W}x{H}"
          f" ({repeats} repeats,"
          f" medians; PNG {size_kb:.0f} kB, stripe on {statistics.mean(coverage):.0%} of lines):")
    print(f"  cv2.imread PNG decode              {m_dec * 1e3:7.2f} ms")
    print(f"  extract_stripe, band ({DEFAULT_ESTIMATOR})  {m_ext * 1e3:7.2f} ms")
    print(f"  extract_stripe, whole lines        {statistics.median(t_free) * 1e3:7.2f} ms")
    for name, ts in t_est.items():
        print(f"    estimator {name:9s} (band)        {statistics.median(ts) * 1e3:7.2f} ms")
    print(f"  ratio extraction/decode, band      {statistics.median(ratios):7.2f}"
          "  (median of per-image ratios; with triangulation: bench_reprocess.py)")
    print(f"  ratio, whole lines                 {statistics.median(ratios_free):7.2f}")
    return {"decode_ms": m_dec * 1e3, "extract_ms": m_ext * 1e3,
            "extract_whole_ms": statistics.median(t_free) * 1e3,
            "ratio": statistics.median(ratios), "ratio_whole": statistics.median(ratios_free),
            **{f"{n}_ms": statistics.median(ts) * 1e3 for n, ts in t_est.items()}}


def _colour(on: np.ndarray, off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A grey pair as BGR frames of a red laser over grey ambient light."""
    beam = cv2.subtract(on, off).astype(np.float32)
    amb = off.astype(np.float32)
    bgr = [amb + 0.06 * beam, amb + 0.12 * beam, amb + beam]
    return (np.dstack([np.clip(c, 0, 255) for c in bgr]).astype(np.uint8),
            np.dstack([off] * 3))


def _run_colour(repeats: int, n_frames: int, tmp: Path) -> dict:
    rng = np.random.default_rng(11)
    frames = []
    for k in range(n_frames):
        on, off, floor = synth_frame(rng, 0.3 * H + 0.1 * H * k, "rows")
        on, off = _colour(on, off)
        path = tmp / f"colour_{k:04d}.png"
        cv2.imwrite(str(path), on)
        band = band_from_line(floor, H, shift_px=SHIFT_PX, margin_px=MARGIN_PX)
        frames.append((path, off, band))
    for path, off, band in frames:
        extract_stripe(cv2.imread(str(path)), off, orientation="rows", band=band)
    t_dec, t_ext, t_grey = [], [], []
    for _ in range(repeats):
        for path, off, band in frames:
            t0 = time.perf_counter()
            on = cv2.imread(str(path))
            t1 = time.perf_counter()
            extract_stripe(on, off, orientation="rows", band=band)
            t2 = time.perf_counter()
            extract_stripe(on, off, orientation="rows", band=band, channel="grey")
            t3 = time.perf_counter()
            t_dec.append(t1 - t0)
            t_ext.append(t2 - t1)
            t_grey.append(t3 - t2)
    ratio = statistics.median(e / d for e, d in zip(t_ext, t_dec, strict=True))
    print(f"colour frames of a red laser, a position per row, {n_frames} frames {W}x{H}:")
    print(f"  cv2.imread PNG decode (BGR)        {statistics.median(t_dec) * 1e3:7.2f} ms")
    print(f"  extract_stripe, band, channel auto {statistics.median(t_ext) * 1e3:7.2f} ms")
    print(f"  extract_stripe, band, channel grey {statistics.median(t_grey) * 1e3:7.2f} ms")
    print(f"  ratio extraction/decode, auto      {ratio:7.2f}")
    return {"decode_ms": statistics.median(t_dec) * 1e3,
            "extract_ms": statistics.median(t_ext) * 1e3,
            "extract_grey_ms": statistics.median(t_grey) * 1e3, "ratio": ratio}


def _extractor_of(tree: Path):
    """``extract_stripe`` of the checkout ``tree``, imported beside this one's: the
    ``dozervision`` modules are imported afresh from ``tree`` and this checkout's put back."""
    here = {m: sys.modules.pop(m) for m in list(sys.modules)
            if m == "dozervision" or m.startswith("dozervision.")}
    sys.path.insert(0, str(tree))
    try:
        fn = importlib.import_module("dozervision.laser.stripe").extract_stripe
    finally:
        sys.path.remove(str(tree))
        for m in [m for m in sys.modules if m == "dozervision" or m.startswith("dozervision.")]:
            del sys.modules[m]
        sys.modules.update(here)
    if Path(fn.__code__.co_filename).resolve().is_relative_to(Path(__file__).resolve().parents[1]):
        raise SystemExit(f"{tree}: its dozervision was not imported (is it a checkout?)")
    return fn


def against(tree: Path, repeats: int = 9, n_frames: int = 4) -> dict:
    """This checkout's extraction time per frame over the one of ``tree``: per orientation and
    way (band, whole lines, no laser-off), the median over frames of best-of-``repeats`` CPU
    time ratios, the two run alternately."""
    other = _extractor_of(tree)
    clock = time.process_time
    out = {}
    print(f"extract_stripe of this checkout vs {tree}, {n_frames} frames {W}x{H} each way, "
          f"best of {repeats} CPU times per frame, alternately:")
    for orientation in ("rows", "columns"):
        rng = np.random.default_rng(7)
        n_lines, n_search = (W, H) if orientation == "columns" else (H, W)
        frames = []
        for k in range(n_frames):
            on, off, floor = synth_frame(rng, 0.3 * n_search + 0.1 * n_search * k, orientation)
            frames.append((on, off, band_from_line(floor, n_lines, shift_px=SHIFT_PX,
                                                   margin_px=MARGIN_PX)))
        for way in ("band", "whole lines", "no laser-off"):
            mine, theirs = [], []
            for on, off, band in frames:
                args = (on, None if way == "no laser-off" else off)
                kw = {"orientation": orientation, "band": band if way == "band" else None}
                a, b = [], []
                for _ in range(repeats):
                    t0 = clock()
                    extract_stripe(*args, **kw)
                    t1 = clock()
                    other(*args, **kw)
                    t2 = clock()
                    a.append(t1 - t0)
                    b.append(t2 - t1)
                mine.append(min(a))
                theirs.append(min(b))
            ratio = statistics.median(x / y for x, y in zip(mine, theirs, strict=True))
            out[f"{orientation}, {way}"] = ratio
            print(f"  a position per {orientation[:-1]:6s} {way:13s} "
                  f"{statistics.median(mine) * 1e3:6.2f} vs {statistics.median(theirs) * 1e3:6.2f}"
                  f" ms: ratio {ratio:.2f}")
    return out


def main(repeats: int = 7, n_frames: int = 4) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = {}
        for orientation in ("rows", "columns"):
            out[orientation] = _run(orientation, repeats, n_frames, Path(tmp))
        out["colour"] = _run_colour(repeats, n_frames, Path(tmp))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", type=Path, metavar="TREE",
                    help="time against the extractor of another checkout instead")
    ap.add_argument("--repeats", type=int, default=None)
    a = ap.parse_args()
    if a.against is not None:
        against(a.against, repeats=a.repeats or 9)
    else:
        main(repeats=a.repeats or 7)
