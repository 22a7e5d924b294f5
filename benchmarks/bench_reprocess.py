"""Benchmark: ``dozervision reprocess`` of the 275-frame synthetic pile scan, a whole process.

(a) The wall time of ``dozervision reprocess SCAN --force --quiet --jobs J`` (true camera and
laser of the synthetic scan, outputs in a temporary directory) as a real subprocess, Python
start-up included, for J = 2 (the figure the rig's operator waits for: aim <= 3 s on 2 cores)
and J = 1. (b) The wall time of a subprocess that only decodes the same 275 PNGs with
``cv2.imread`` (one OpenCV thread per decode) in J threads: the floor of any reprocessing at
that parallelism. The ratios compare equal parallelism, (a) at J against (b) at J. Runs of the
four alternate; medians. Printed: all four, both ratios and the per-phase times of the median
``--jobs 2`` run's ``reprocess.json``. (c) Per image, in this process: decoding its PNG
against extracting its stripe in the search band and triangulating every stripe point (exact
model), alternately: the issue's ratio (aim <= 1.0), median of the per-image ratios. The scan
is rendered once and cached
(``scan_set("pile")``, about a minute the first time).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from dozervision.laser.scandir import read_scan
from dozervision.synth.scan import scan_set


def reprocess(scan: Path, out: Path, jobs: int) -> tuple[float, dict]:
    """Wall time of one reprocess subprocess, and its reprocess.json."""
    cmd = [sys.executable, "-m", "dozervision", "reprocess", str(scan), "-o", str(out),
           "--camera", str(scan / "truth" / "scan_camera.yaml"),
           "--laser", str(scan / "truth" / "laser.json"),
           "--force", "--quiet", "--jobs", str(jobs)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"reprocess failed:\n{proc.stderr}")
    return wall, json.loads((out / scan.name / "reprocess.json").read_text())


DECODE_SCRIPT = """
import sys, cv2
from concurrent.futures import ThreadPoolExecutor
cv2.setNumThreads(1)
paths, jobs = sys.argv[2:], int(sys.argv[1])
def read(p):
    if cv2.imread(p, cv2.IMREAD_UNCHANGED) is None:
        raise SystemExit(p + ": cannot decode")
with ThreadPoolExecutor(jobs) as ex:
    list(ex.map(read, paths))
"""


def decode_all(paths: list[Path], jobs: int) -> float:
    """Wall time of a subprocess decoding ``paths`` in ``jobs`` threads (start-up included)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", DECODE_SCRIPT, str(jobs), *map(str, paths)],
                   check=True)
    return time.perf_counter() - t0


def per_image(scan: Path, step: int = 5) -> tuple[float, float, float]:
    """(decode ms, extraction + triangulation ms, ratio): medians over every ``step``-th frame
    and 3 repeats, decode and processing of each image alternating."""
    import numpy as np

    from dozervision.camera.files import load_camera
    from dozervision.laser.laser_files import load_laser_geometry
    from dozervision.laser.stripe import extract_stripe
    from dozervision.laser.triangulation import stripe_band, triangulate_points

    camera = load_camera(scan / "truth" / "scan_camera.yaml")
    laser = load_laser_geometry(scan / "truth" / "laser.json")
    sc = read_scan(scan)
    off = sc.load_laser_off()
    frames = sc.frames[::step]
    bands = stripe_band(camera, laser, np.array([f.microstep for f in frames], float))
    dec, proc, ratios = [], [], []
    for _ in range(3):
        for k, fr in enumerate(frames):
            t0 = time.perf_counter()
            img = cv2.imread(str(fr.path), cv2.IMREAD_UNCHANGED)
            t1 = time.perf_counter()
            s = extract_stripe(img, off, orientation="rows", band=bands[k])
            triangulate_points(s.points_uv(), float(fr.microstep), camera, laser)
            t2 = time.perf_counter()
            dec.append(t1 - t0)
            proc.append(t2 - t1)
            ratios.append((t2 - t1) / (t1 - t0))
    return 1e3 * statistics.median(dec), 1e3 * statistics.median(proc), statistics.median(ratios)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="runs of each (default 5, at least 3)")
    args = ap.parse_args(argv)
    runs = max(3, args.runs)
    cv2.setNumThreads(1)
    scan = scan_set("pile")
    paths = [f.path for f in read_scan(scan).frames]
    load = os.getloadavg()[0]
    walls: dict[int, list[float]] = {2: [], 1: []}
    decodes: dict[int, list[float]] = {2: [], 1: []}
    reports = []
    with tempfile.TemporaryDirectory() as tmp:
        decode_all(paths, 2)  # warm the page cache and OpenCV
        for _ in range(runs):
            for jobs in (2, 1):
                wall, rep = reprocess(scan, Path(tmp), jobs)
                walls[jobs].append(wall)
                if jobs == 2:
                    reports.append(rep)
                decodes[jobs].append(decode_all(paths, jobs))
    med = statistics.median
    w2 = walls[2]
    median_rep = reports[w2.index(sorted(w2)[len(w2) // 2])]
    print(f"scan {scan.name}: {len(paths)} frames of {median_rep['points']} points, "
          f"{runs} alternating runs, medians; every figure a whole process")
    for jobs in (2, 1):
        ratio = med(a / b for a, b in zip(walls[jobs], decodes[jobs], strict=True))
        print(f"  --jobs {jobs}: (a) reprocess {med(walls[jobs]):.2f} s (runs "
              f"{', '.join(f'{w:.2f}' for w in walls[jobs])}{'; aim <= 3 s' if jobs == 2 else ''})"
              f"; (b) cv2.imread of the {len(paths)} PNGs in {jobs} thread(s) "
              f"{med(decodes[jobs]):.2f} s; ratio (a) / (b) {ratio:.2f} (median of the runs' "
              "ratios)")
    phases = ", ".join(f"{k} {v:.3f}" for k, v in median_rep["time_phases_s"].items())
    print(f"  phases of the median --jobs 2 run (s): {phases}; in-process total "
          f"{median_rep['time_s']:.2f} s, the rest is start-up")
    d_ms, p_ms, ratio = per_image(scan)
    print(f"  (c) per image: decode {d_ms:.1f} ms, extraction + triangulation {p_ms:.1f} ms: "
          f"ratio {ratio:.2f} (aim <= 1.0)")
    print(f"  load average before the runs: {load:.2f} on {os.cpu_count()} cores (other work "
          "on them lengthens (a) more than (b))")


if __name__ == "__main__":
    main()
