"""Benchmark: `dozervision calibrate` against a plain OpenCV script on the same 20 images.

The plain script is what one would write by hand: read, findChessboardCorners, cornerSubPix
with the usual fixed 11x11 window, calibrateCamera, in one thread. Ours does more (adaptive
window plus a check window, order normalisation, outlier rejection, parameter sd,
leave-one-view-out, coverage, file writing).

Headline (the fair comparison, aim <= 1.3): the whole ``dozervision calibrate --jobs 1``
command as a subprocess against the plain script as a subprocess, both one thread of
detection, start-up and imports included. Also: the same command with its default 2 detection
threads (not a like-for-like comparison: the plain script uses one), and both in this process
(no start-up). Runs alternate; medians of the repeats and the median of the per-run ratios.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dozervision.camera.calibration import calibrate_intrinsics
from dozervision.camera.calibration_run import detect_views
from dozervision.camera.files import save_camera
from dozervision.synth.datasets import calibration_set

#: the plain script, once: run as a whole process (``PLAIN_SCRIPT``) and, its function taken
#: out, in this process (:func:`plain_opencv`)
PLAIN_CODE = """
import cv2, numpy as np


def plain_opencv(files, out=None):
    obj = np.zeros((54, 3), np.float32)
    obj[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 30.0
    objs, imgs = [], []
    for f in files:
        grey = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        ok, corners = cv2.findChessboardCorners(
            grey, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if ok:
            cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.1))
            objs.append(obj)
            imgs.append(corners)
    rms, k, d, _r, _t = cv2.calibrateCamera(objs, imgs, grey.shape[::-1], None, None)
    if out is not None:
        fs = cv2.FileStorage(out, cv2.FILE_STORAGE_WRITE)
        fs.write("camera_matrix", k)
        fs.write("distortion_coefficients", d)
        fs.release()
    return float(k[0, 0])
"""
PLAIN_SCRIPT = PLAIN_CODE + "\nimport sys\nplain_opencv(sys.argv[2:], sys.argv[1])\n"
_plain: dict = {}
exec(PLAIN_CODE, _plain)
plain_opencv = _plain["plain_opencv"]


def ours(files: list[Path], out: Path, jobs: int = 2) -> float:
    dets, size = detect_views(files, (9, 6), "classic", jobs)
    res = calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0, size)
    save_camera(res.camera, out)
    return res.camera.fx


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, capture_output=True, check=True)
    return time.perf_counter() - t0


def processes(files: list[Path], out: Path, repeats: int) -> dict[str, list[float]]:
    """Wall times of whole processes: the plain script, calibrate --jobs 1 and --jobs 2."""
    plain = [sys.executable, "-c", PLAIN_SCRIPT, str(out.with_name("plain.yaml")),
             *map(str, files)]
    cli = [sys.executable, "-m", "dozervision", "calibrate", *map(str, files), "--pattern",
           "9x6", "--square", "30", "-o", str(out)]
    times: dict[str, list[float]] = {"plain": [], "jobs1": [], "jobs2": []}
    _wall(plain)
    _wall([*cli, "--jobs", "1"])  # warm-up: page cache
    for _ in range(repeats):
        times["plain"].append(_wall(plain))
        times["jobs1"].append(_wall([*cli, "--jobs", "1"]))
        times["jobs2"].append(_wall([*cli, "--jobs", "2"]))
    return times


def in_process(files: list[Path], out: Path, repeats: int) -> dict[str, list[float]]:
    """The same three in this process (no start-up, imports done)."""
    times: dict[str, list[float]] = {"plain": [], "jobs1": [], "jobs2": []}
    plain_opencv(files)
    ours(files, out)  # warm-up: imports, caches
    for _ in range(repeats):
        t0 = time.perf_counter()
        plain_opencv(files)
        t1 = time.perf_counter()
        ours(files, out, jobs=1)
        t2 = time.perf_counter()
        ours(files, out, jobs=2)
        t3 = time.perf_counter()
        times["plain"].append(t1 - t0)
        times["jobs1"].append(t2 - t1)
        times["jobs2"].append(t3 - t2)
    return times


def _ratio(times: dict[str, list[float]], key: str) -> float:
    return statistics.median(o / p for o, p in zip(times[key], times["plain"], strict=True))


def main(repeats: int = 7) -> dict:
    files = sorted(calibration_set(seed=1, n_views=20).glob("view_*.png"))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cam.yaml"
        proc = processes(files, out, repeats)
        inproc = in_process(files, out, repeats)
    med = statistics.median
    print(f"calibrate, 20 views 640x480 ({repeats} alternating repeats, medians; ratio = median "
          "of the per-run ratios):")
    print(f"  whole processes: plain OpenCV script {med(proc['plain']):.2f} s, "
          f"`dozervision calibrate --jobs 1` {med(proc['jobs1']):.2f} s: ratio "
          f"{_ratio(proc, 'jobs1'):.2f} (the headline, one detection thread each; aim <= 1.3)")
    print(f"  `dozervision calibrate` with its default 2 detection threads "
          f"{med(proc['jobs2']):.2f} s: ratio {_ratio(proc, 'jobs2'):.2f} (two threads against "
          "one)")
    print(f"  in this process (no start-up): plain {med(inproc['plain']) * 1e3:.0f} ms, ours "
          f"--jobs 1 {med(inproc['jobs1']) * 1e3:.0f} ms (ratio {_ratio(inproc, 'jobs1'):.2f}), "
          f"--jobs 2 {med(inproc['jobs2']) * 1e3:.0f} ms (ratio {_ratio(inproc, 'jobs2'):.2f})")
    return {"process_ratio_jobs1": _ratio(proc, "jobs1"),
            "process_ratio_jobs2": _ratio(proc, "jobs2"),
            "inprocess_ratio_jobs1": _ratio(inproc, "jobs1"),
            "inprocess_ratio_jobs2": _ratio(inproc, "jobs2")}


if __name__ == "__main__":
    main()
