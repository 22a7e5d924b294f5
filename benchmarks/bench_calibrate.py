"""Benchmark: `dozervision calibrate` against a plain OpenCV script on the same 20 images.

The plain script is what one would write by hand: read, findChessboardCorners, cornerSubPix
with the usual fixed 11x11 window, calibrateCamera. Ours does more (adaptive window plus a
check window, order normalisation, outlier rejection, parameter sd, leave-one-view-out,
coverage, file writing). Both run alternately in one process; medians of the repeats and
their ratio are reported.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.calibration import calibrate_intrinsics
from dozervision.camera.calibration_run import detect_views
from dozervision.camera.files import save_camera
from dozervision.synth.datasets import calibration_set


def plain_opencv(files: list[Path]) -> float:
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
    return float(k[0, 0])


def ours(files: list[Path], out: Path, jobs: int = 2) -> float:
    dets, size = detect_views(files, (9, 6), "classic", jobs)
    res = calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0, size)
    save_camera(res.camera, out)
    return res.camera.fx


def main(repeats: int = 7) -> dict:
    files = sorted(calibration_set(seed=1, n_views=20).glob("view_*.png"))
    t_plain, t_ours, t_one = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cam.yaml"
        plain_opencv(files)
        ours(files, out)  # warm-up: imports, caches
        for _ in range(repeats):
            t0 = time.perf_counter()
            plain_opencv(files)
            t1 = time.perf_counter()
            ours(files, out)
            t2 = time.perf_counter()
            ours(files, out, jobs=1)
            t3 = time.perf_counter()
            t_plain.append(t1 - t0)
            t_ours.append(t2 - t1)
            t_one.append(t3 - t2)
    m_plain, m_ours = statistics.median(t_plain), statistics.median(t_ours)
    ratios = [o / p for o, p in zip(t_ours, t_plain, strict=True)]
    ratios_one = [o / p for o, p in zip(t_one, t_plain, strict=True)]
    print(f"calibrate, 20 views 640x480 ({repeats} repeats, medians):")
    print(f"  plain OpenCV script   {m_plain * 1e3:8.1f} ms")
    print(f"  dozervision calibrate {m_ours * 1e3:8.1f} ms  (2 detection threads, the default)")
    print(f"  same, --jobs 1        {statistics.median(t_one) * 1e3:8.1f} ms")
    print(f"  ratio ours/plain      {statistics.median(ratios):8.2f}  (median of per-run ratios;"
          " aim <= 1.3)")
    print(f"  ratio, --jobs 1       {statistics.median(ratios_one):8.2f}")
    return {"plain_ms": m_plain * 1e3, "ours_ms": m_ours * 1e3,
            "ratio": statistics.median(ratios), "ratio_one_thread": statistics.median(ratios_one)}


if __name__ == "__main__":
    main()
