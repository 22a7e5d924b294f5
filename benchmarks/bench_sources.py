"""Benchmark: iterating an image sequence through `open_source` against bare `cv2.imread`.

Decoding the PNGs is the floor the tracker's speed is measured against, so the source must add
next to nothing to it. 300 frames of 640x480 (blurred noise floor, a bright disc moving across,
written from a seed into a temporary directory) are read:

* bare: ``cv2.imread(f, IMREAD_GRAYSCALE)`` in a loop;
* the source without read-ahead (``read_ahead=0``), and with one or two files decoded ahead in
  a worker thread while the caller handles the current frame (2 is the default);
* the same three with a stand-in for the tracker's work on each frame (a few cv2 filters,
  about as long as one decode), where read-ahead overlaps decoding with that work.

All variants run alternately in one process (files in the page cache after a warm-up);
medians over the repeats of the per-frame time, and medians of the per-repeat ratios to bare
(the machine is shared, so a ratio within one repeat is steadier than one of medians).
Read-ahead can only help when the second core is free: the load average is printed.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from dozervision.tracking.sources import open_source

N_FRAMES = 300
SIZE = (640, 480)  # (width, height) px


def write_sequence(folder: Path, seed: int = 0) -> list[Path]:
    """300 compressible 640x480 PNGs: blurred noise plus a bright disc moving across."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    floor = cv2.GaussianBlur(rng.normal(90, 40, (h, w)).astype(np.float32), (0, 0), 3)
    files = []
    for i in range(N_FRAMES):
        img = floor + rng.normal(0, 2, (h, w)).astype(np.float32)
        x = 60 + (w - 120) * i / (N_FRAMES - 1)
        y = h / 2 + 120 * np.sin(i / 40)
        cv2.circle(img, (round(x * 16), round(y * 16)), 13 * 16, 240.0, -1, cv2.LINE_AA, 4)
        path = folder / f"frame_{i}.png"
        cv2.imwrite(str(path), np.clip(img, 0, 255).astype(np.uint8))
        files.append(path)
    return files


def work(image: np.ndarray) -> None:
    """Stand-in for the tracker's per-frame work (C code that releases the GIL)."""
    blurred = cv2.GaussianBlur(image, (0, 0), 2.0)
    cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    cv2.findContours((blurred > 128).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)


def bare(files: list[Path], per_frame: Callable[[np.ndarray], None] | None) -> float:
    t0 = time.perf_counter()
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if per_frame is not None:
            per_frame(img)
    return (time.perf_counter() - t0) / len(files)


def through_source(pattern: str, read_ahead: int,
                   per_frame: Callable[[np.ndarray], None] | None) -> float:
    t0 = time.perf_counter()
    n = 0
    with open_source(pattern, fps=16.0, read_ahead=read_ahead, realtime=False) as src:
        for frame in src:
            n += 1
            if per_frame is not None:
                per_frame(frame.image)
    assert n == N_FRAMES
    return (time.perf_counter() - t0) / n


def main(repeats: int = 5) -> dict:
    results: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        files = write_sequence(Path(tmp))
        pattern = str(Path(tmp) / "frame_*.png")
        cases: dict[str, Callable[[], float]] = {}
        for label, per_frame in (("", None), ("+work", work)):
            cases[f"bare{label}"] = lambda p=per_frame: bare(files, p)
            for depth in (0, 1, 2):
                cases[f"ahead{depth}{label}"] = (
                    lambda p=per_frame, d=depth: through_source(pattern, d, p))
        t_work = []
        img = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
        for _ in range(50):
            t0 = time.perf_counter()
            work(img)
            t_work.append(time.perf_counter() - t0)
        times: dict[str, list[float]] = {k: [] for k in cases}
        for run in cases.values():  # warm-up: page cache, imports, thread start
            run()
        for _ in range(repeats):
            for k, run in cases.items():
                times[k].append(run())
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    ratio = {k: statistics.median(t / b for t, b in zip(v, times[
        "bare+work" if k.endswith("+work") else "bare"], strict=True)) for k, v in times.items()}
    print(f"image sequence, {N_FRAMES} PNGs {SIZE[0]}x{SIZE[1]} ({repeats} repeats, medians,"
          f" ms per frame; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores):")
    print(f"  stand-in work alone            {statistics.median(t_work) * 1e3:6.3f}")
    for label, name in (("", "decode only"), ("+work", "decode + work")):
        b = med[f"bare{label}"]
        print(f"  {name}:")
        print(f"    bare cv2.imread loop         {b:6.3f}")
        for depth, what in ((0, "no read-ahead"), (1, "read-ahead 1"),
                            (2, "read-ahead 2 (default)")):
            m = med[f"ahead{depth}{label}"]
            r = ratio[f"ahead{depth}{label}"]
            print(f"    source, {what:22s}{m:6.3f}  ({r:4.2f}x bare)")
    results.update({f"{k}_ms": v for k, v in med.items()})
    results.update({f"{k}_ratio": v for k, v in ratio.items()})
    results["work_ms"] = statistics.median(t_work) * 1e3
    return results


if __name__ == "__main__":
    main()
