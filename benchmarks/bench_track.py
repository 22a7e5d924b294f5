"""Benchmark: the tracker per frame, and the whole `dozervision track` process.

Per frame, on decoded synthetic frames (the moving robot of the ``path`` scene), one OpenCV
thread (the aim is one core):

* ROI path: ``track_frame`` following the robot (targets near their last place, grey-level
  edges, plane circle fits);
* full-frame search: ``track_frame`` from a fresh state (coarse-to-fine over the frame);
* against the plain pipeline of the thesis on the same pixels: a fixed threshold, findContours
  and fitEllipse on contours of 20+ points (on the ROI crop for the ROI path, on the frame
  for the full search). All variants run alternately on each frame; medians are reported.

At 640x480 (the reference rig) and 1280x1024 (a 2x finer camera with the same floor pose).

Process: `dozervision track` on the recorded PNG sequence (566 frames), timed as a whole
subprocess (start-up included), against whole processes that merely decode the same PNGs with
cv2.imread: serially, and with two threads (track decodes ahead in a second thread).
"""

from __future__ import annotations

import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import camera_from_json, save_camera
from dozervision.camera.model import CameraModel
from dozervision.config import default_rig
from dozervision.link.protocol import Pose, frame_size
from dozervision.link.serial_link import tx_time_s
from dozervision.synth.tracking import TrackingRenderer, make_scene, scenario, tracking_set
from dozervision.tracking.tracker import TrackerModel, TrackerState, track_frame

PLAIN_LEVEL = 150  # between the stones (< ~170 here) and the targets' plateau (~200)


def plain(grey: np.ndarray) -> list:
    _, binary = cv2.threshold(grey, PLAIN_LEVEL, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [cv2.fitEllipse(c) for c in contours if len(c) >= 20]


def per_frame(model: TrackerModel, frames: list[np.ndarray]) -> dict:
    state = TrackerState()
    track_frame(model, state, frames[0], 0.0, 0)  # warm-up
    t_roi, t_full, t_plain_roi, t_plain_full = [], [], [], []
    for k, grey in enumerate(frames):
        following = state.roi is not None
        roi = state.roi
        t0 = time.perf_counter()
        res, state = track_frame(model, state, grey, k / 16, k)
        t1 = time.perf_counter()
        track_frame(model, TrackerState(), grey, k / 16, k)
        t2 = time.perf_counter()
        plain(grey)
        t3 = time.perf_counter()
        if following:
            u0, v0, u1, v1 = roi
            crop = grey[v0:v1, u0:u1]
            t4 = time.perf_counter()
            plain(crop)
            t5 = time.perf_counter()
            t_roi.append(t1 - t0)
            t_plain_roi.append(t5 - t4)
        t_full.append(t2 - t1)
        t_plain_full.append(t3 - t2)
    med = statistics.median
    return {"roi_ms": med(t_roi) * 1e3, "full_ms": med(t_full) * 1e3,
            "plain_roi_ms": med(t_plain_roi) * 1e3, "plain_full_ms": med(t_plain_full) * 1e3,
            "roi_ratio": med(a / b for a, b in zip(t_roi, t_plain_roi, strict=True)),
            "full_ratio": med(a / b for a, b in zip(t_full, t_plain_full, strict=True)),
            "followed": len(t_roi), "frames": len(frames)}


def camera_1280(cam: CameraModel) -> CameraModel:
    k = np.array(cam.camera_matrix, dtype=float)
    k[0, 0] *= 2.0
    k[1, 1] *= 2.0
    k[0, 2] = 2 * k[0, 2] + 0.5
    k[1, 2] = 2 * k[1, 2] + 0.5 + 32  # 1024 rows instead of 960
    return CameraModel((1280, 1024), k, cam.dist_coeffs, cam.rotation, cam.translation_mm)


def frames_640(n: int) -> tuple[CameraModel, list[Path]]:
    d = tracking_set("path")
    meta = json.loads((d / "truth.json").read_text())
    return camera_from_json(meta["camera"]), [d / f for f in meta["files"]][:n]


def frames_1280(cam640: CameraModel, n: int) -> tuple[CameraModel, list[np.ndarray]]:
    cam = camera_1280(cam640)
    scene = make_scene("path", camera=cam, supersample=2)
    _, states = scenario("path")
    renderer = TrackingRenderer(scene)
    from dozervision.synth.tracking import make_state

    out = []
    for st in states[100:100 + n]:
        s2 = make_state(scene, st.frame, st.x_c_mm, st.y_c_mm, st.heading_deg, t_s=st.t_s)
        out.append(renderer.render(s2))
    return cam, out


DECODE_SCRIPT = """
import sys, glob, cv2
from concurrent.futures import ThreadPoolExecutor
files = sorted(glob.glob(sys.argv[1]))
jobs = int(sys.argv[2])
read = lambda f: cv2.imread(f, cv2.IMREAD_GRAYSCALE).shape
if jobs == 1:
    n = sum(1 for f in files if read(f))
else:
    with ThreadPoolExecutor(jobs) as ex:
        n = sum(1 for _ in ex.map(read, files))
print(n)
"""


def _wall(cmd: list[str]) -> tuple[float, str]:
    """Wall-clock seconds of a whole subprocess (interpreter start, imports and exit
    included) and its stdout."""
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, out.stdout


def process_rate(cam: CameraModel, files: list[Path], runs: int = 5) -> dict:
    """`dozervision track` on the PNG sequence vs decoding the same PNGs, each timed as a whole
    process (start-up, imports, the tracker model, opening the source all included).

    `track` decodes ahead in a second thread while it tracks; the baselines are a process that
    only decodes the PNGs with cv2.imread, serially (one thread) and with two threads (the
    same parallelism as track's read-ahead). Runs alternate; medians of ``runs``.
    """
    pattern = str(files[0].parent / "frame_*.png")
    with tempfile.TemporaryDirectory() as tmp:
        cam_file = Path(tmp) / "camera.yaml"
        save_camera(cam, cam_file)
        track_s, serial_s, two_s, inproc = [], [], [], []
        for _ in range(runs):
            dt, out = _wall([sys.executable, "-m", "dozervision", "track", "--source", pattern,
                             "--camera", str(cam_file), "--log", str(Path(tmp) / "poses.csv")])
            track_s.append(dt)
            inproc.append(float(re.search(r"([\d.]+) frames/s overall", out).group(1)))
            m2 = re.search(r"frames (\d+): tracked (\d+)", out)
            dt, out1 = _wall([sys.executable, "-c", DECODE_SCRIPT, pattern, "1"])
            serial_s.append(dt)
            dt, out2 = _wall([sys.executable, "-c", DECODE_SCRIPT, pattern, "2"])
            two_s.append(dt)
    n = int(m2.group(1))
    assert int(out1) == int(out2) == len(files) == n, (out1, out2, len(files), n)
    med = statistics.median
    return {"frames": n, "tracked": int(m2.group(2)),
            "track_fps": n / med(track_s), "decode1_fps": n / med(serial_s),
            "decode2_fps": n / med(two_s),
            "ratio_1": med(b / a for a, b in zip(track_s, serial_s, strict=True)),
            "ratio_2": med(b / a for a, b in zip(track_s, two_s, strict=True)),
            "track_s": med(track_s), "decode1_s": med(serial_s), "decode2_s": med(two_s),
            "inprocess_fps": med(inproc)}


def serial_latency(cam: CameraModel, files: list[Path], frames: int = 160) -> dict:
    """`track --realtime --serial` to sim-pc1 on a pty: frame arrival -> POSE written."""
    import select

    with tempfile.TemporaryDirectory() as tmp:
        cam_file = Path(tmp) / "camera.yaml"
        save_camera(cam, cam_file)
        link = Path(tmp) / "pc1"
        sim = subprocess.Popen(
            [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link), "--quiet",
             "--summary", str(Path(tmp) / "pc1.json")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            select.select([sim.stdout], [], [], 20)
            sim.stdout.readline()
            out = subprocess.run(
                [sys.executable, "-m", "dozervision", "track", "--source",
                 str(files[0].parent / "frame_*.png"), "--camera", str(cam_file), "--realtime",
                 "--max-frames", str(frames), "--serial", str(link)],
                capture_output=True, text=True, check=True)
        finally:
            sim.terminate()
            sim.wait(10)
        pc1 = json.loads((Path(tmp) / "pc1.json").read_text())
    m = re.search(r"pose latency median ([\d.]+) ms, p99 ([\d.]+) ms", out.stdout)
    return {"median_ms": float(m.group(1)), "p99_ms": float(m.group(2)),
            "received": pc1["pose"]["received"], "skipped": pc1["pose"]["frames_skipped"]}


def main() -> dict:
    rig = default_rig()
    cv2.setNumThreads(1)
    cam640, files = frames_640(240)
    frames = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    r640 = per_frame(TrackerModel.from_rig(cam640, rig), frames)
    cam1280, frames2 = frames_1280(cam640, 60)
    r1280 = per_frame(TrackerModel.from_rig(cam1280, rig), frames2)
    cv2.setNumThreads(-1)
    print("tracker per frame, one OpenCV thread (medians over the frames; ratio = median of "
          "per-frame ratios against the plain pipeline):")
    for name, r in (("640x480", r640), ("1280x1024", r1280)):
        print(f"  {name}: ROI path {r['roi_ms']:.3f} ms (plain on the ROI {r['plain_roi_ms']:.3f} "
              f"ms, ratio {r['roi_ratio']:.1f}); full-frame search {r['full_ms']:.3f} ms (plain "
              f"{r['plain_full_ms']:.3f} ms, ratio {r['full_ratio']:.1f}); "
              f"{r['followed']}/{r['frames']} frames followed")
    _, all_files = frames_640(10_000)
    proc = process_rate(cam640, all_files)
    print(f"  whole processes on {proc['frames']} PNG frames (medians of 5 alternating runs): "
          f"`dozervision track` (decoding ahead in a second thread) {proc['track_s']:.2f} s = "
          f"{proc['track_fps']:.0f} frames/s; a process only decoding them with cv2.imread "
          f"serially {proc['decode1_s']:.2f} s = {proc['decode1_fps']:.0f} frames/s (ratio "
          f"{proc['ratio_1']:.2f}), with two threads {proc['decode2_s']:.2f} s = "
          f"{proc['decode2_fps']:.0f} frames/s (ratio {proc['ratio_2']:.2f}, equal "
          f"parallelism); aim >= 0.75; tracked {proc['tracked']}; track's own in-process "
          f"figure (after start-up) {proc['inprocess_fps']:.0f} frames/s")
    lat = serial_latency(cam640, all_files)
    print(f"  `dozervision track --realtime --serial` (16 Hz) to sim-pc1 on a pty: frame arrival "
          f"-> POSE written median {lat['median_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms "
          f"(tracking included; beyond the {tx_time_s(frame_size(Pose)) * 1e3:.1f} ms a POSE "
          f"takes on a real 115200 line); PC1 received {lat['received']}, skipped "
          f"{lat['skipped']}")
    return {"640": r640, "1280": r1280, "process": proc, "serial": lat}


if __name__ == "__main__":
    main()
