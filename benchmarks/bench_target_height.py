"""Benchmark: the targets' heights measured from the image (tracking/target_height.py).

* Accuracy on the synthetic ``climb`` scene (the robot from the bare floor up onto a 30 mm pile,
  over it and down; targets 0-35 mm up, pitch -6..+5 deg) and on the flat ``path`` scene,
  through `make demo`'s calibration of the tracking camera (calib/tracking_camera.yaml):
  world position error (median, p95) with the heights measured and with ``--fixed-height``,
  height error per target and pitch error (measured frames), false poses; on the climb also
  with a pre-pass height map of the pile (where it is, and 150 mm off: a pile the blade moved).
* Per-frame noise of the raw measurement: the spread of each target's mean rim radius (the
  points the heights are measured from, ``TargetFit.rim``) over the still frames at the start
  of the climb and over the flat ``path`` in motion (relative, and the height it makes).
* What the climb's errors come from (``breakdown``): the world error with each pose's centres
  moved along their rays to the true heights (what is left when the heights are exact), and
  the signed height errors and world errors by pitch and by where the large target is in the
  image.
* Speed: the ROI path (``track_frame`` following the robot) at 640x480 with and without the
  height measurement, run alternately on each frame of the ``path`` scene, one OpenCV thread;
  medians and their ratio.
"""

from __future__ import annotations

import json
import math
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import load_camera
from dozervision.config import default_rig
from dozervision.synth.evaluate import FALSE_POSE_MM
from dozervision.synth.tracking import read_truth, tracking_set
from dozervision.tracking import target_height as th
from dozervision.tracking.tracker import TrackerModel, TrackerState, track_frame

REPO = Path(__file__).resolve().parents[1]
CAMERA = REPO / "calib" / "tracking_camera.yaml"


def frames_of(name: str) -> tuple[list[np.ndarray], list]:
    directory = tracking_set(name)
    files = json.loads((directory / "truth.json").read_text())["files"]
    imgs = [cv2.imread(str(directory / f), cv2.IMREAD_GRAYSCALE) for f in files]
    return imgs, read_truth(directory)


def accuracy(model: TrackerModel, imgs: list[np.ndarray], truth: list) -> dict:
    state, xy, z_c, z_b, pitch, false = TrackerState(), [], [], [], [], 0
    for img, t in zip(imgs, truth, strict=True):
        res, state = track_frame(model, state, img, t.t_s, t.frame)
        p = res.pose
        if p is None:
            continue
        e = (math.hypot(p.x_c_mm - t.x_c_mm, p.y_c_mm - t.y_c_mm),
             math.hypot(p.x_b_mm - t.x_b_mm, p.y_b_mm - t.y_b_mm))
        xy += e
        false += max(e) > FALSE_POSE_MM
        if p.height_status == th.MEASURED:
            tc, tb = (190.0, 190.0) if math.isnan(t.z_c_mm) else (t.z_c_mm, t.z_b_mm)
            z_c.append(abs(p.z_c_mm - tc))
            z_b.append(abs(p.z_b_mm - tb))
            pitch.append(abs(p.pitch_deg - t.pitch_deg))

    def mp(v):
        return (float(np.median(v)), float(np.percentile(v, 95))) if v else (math.nan,) * 2

    return {"xy": mp(xy), "z_c": mp(z_c), "z_b": mp(z_b), "pitch": mp(pitch), "false": false}


def climb_map(shift_mm: float = 0.0):
    """The climb's pile as a pre-pass map (2 mm cells), ``shift_mm`` along X off the truth."""
    from dozervision.laser.heightmap import HeightMap
    from dozervision.profile.variables import prepare
    from dozervision.synth.tracking import climb_ground_mm

    x, y = np.arange(-199.0, 1600.0, 2.0), np.arange(-599.0, 200.0, 2.0)
    h = np.tile(climb_ground_mm(x - shift_mm), (len(y), 1))
    return prepare(HeightMap(h, x, y, np.ones(h.shape, np.int64), np.zeros(h.shape, bool), 2.0))


def radius_noise(imgs: list[np.ndarray], truth: list, still: bool = True) -> dict:
    """Spread of each target's mean rim radius over the still floor frames of the climb
    (``still``), or over every level frame of a flat scene (in motion: every pixel phase)."""
    camera = load_camera(CAMERA)
    model = TrackerModel.from_rig(camera, default_rig())
    state, radii = TrackerState(), {"large": [], "small": []}
    for img, t in zip(imgs, truth, strict=True):
        if still and t.label != "floor":
            break
        res, state = track_frame(model, state, img, t.t_s, t.frame)
        for f in () if res.pose is None else (res.pose.large, res.pose.small):
            if f.rim is not None:
                radii[f.kind].append(f.rim[0])
    cz = float(camera.centre_world_mm[2])
    out = {}
    for kind, r in radii.items():
        rel = float(np.std(r) / np.mean(r))
        out[kind] = (rel, rel * (cz - 190.0))
    return out


def breakdown(imgs: list[np.ndarray], truth: list) -> list[str]:
    """Where the climb's image-alone errors come from: lines to print."""
    camera = load_camera(CAMERA)
    model = TrackerModel.from_rig(camera, default_rig())
    c = np.asarray(camera.centre_world_mm, dtype=np.float64)
    state, rows = TrackerState(), []
    for img, t in zip(imgs, truth, strict=True):
        res, state = track_frame(model, state, img, t.t_s, t.frame)
        p = res.pose
        if p is None or p.height_status != th.MEASURED:
            continue
        e, exact = [], []
        for (x, y, z), (tx, ty, tz) in (((p.x_c_mm, p.y_c_mm, p.z_c_mm), (t.x_c_mm, t.y_c_mm,
                                                                         t.z_c_mm)),
                                        ((p.x_b_mm, p.y_b_mm, p.z_b_mm), (t.x_b_mm, t.y_b_mm,
                                                                         t.z_b_mm))):
            e.append(math.hypot(x - tx, y - ty))
            s = (c[2] - tz) / (c[2] - z)  # along the ray to the true height
            exact.append(math.hypot(c[0] + (x - c[0]) * s - tx, c[1] + (y - c[1]) * s - ty))
        rows.append((t.pitch_deg, p.large.centre_px[0], p.z_c_mm - t.z_c_mm,
                     p.z_b_mm - t.z_b_mm, max(e), max(exact)))
    a = np.array(rows)

    def line(label, m):
        return (f"climb  {label:22s} {int(m.sum()):4d} frames: z_c error mean {a[m, 2].mean():+.2f}"
                f" mm, z_b {a[m, 3].mean():+.2f} mm; world error p95 "
                f"{np.percentile(a[m, 4], 95):.3f} mm, with the true heights "
                f"{np.percentile(a[m, 5], 95):.3f} mm")

    out = [line("all", np.ones(len(a), bool))]
    for lo, hi in ((-7, -3), (-3, -1), (-1, 1), (1, 3), (3, 7)):
        out.append(line(f"pitch {lo:+d}..{hi:+d} deg", (a[:, 0] >= lo) & (a[:, 0] < hi)))
    for lo in range(0, 640, 128):
        m = (a[:, 1] >= lo) & (a[:, 1] < lo + 128)
        if m.any():
            out.append(line(f"large target u {lo}-{lo + 128}", m))
    return out


def speed(imgs: list[np.ndarray]) -> dict:
    cv2.setNumThreads(1)
    camera = load_camera(CAMERA)
    fixed = TrackerModel.from_rig(camera, default_rig(), fixed_height=True)
    heights = TrackerModel.from_rig(camera, default_rig())
    sf, sh = TrackerState(), TrackerState()
    tf, tm = [], []
    for k, grey in enumerate(imgs):
        t0 = time.perf_counter()
        _, nf = track_frame(fixed, sf, grey, k / 16, k)
        t1 = time.perf_counter()
        _, nh = track_frame(heights, sh, grey, k / 16, k)
        t2 = time.perf_counter()
        if sf.roi is not None and sh.roi is not None and k > 20:
            tf.append(t1 - t0)
            tm.append(t2 - t1)
        sf, sh = nf, nh
    a, b = statistics.median(tf), statistics.median(tm)
    return {"fixed_ms": a * 1e3, "heights_ms": b * 1e3, "ratio": b / a, "frames": len(tf)}


def main() -> int:
    camera = load_camera(CAMERA)
    rig = default_rig()
    for name in ("climb", "path"):
        imgs, truth = frames_of(name)
        for label, fixed in (("measured heights", False), ("--fixed-height", True)):
            r = accuracy(TrackerModel.from_rig(camera, rig, fixed_height=fixed), imgs, truth)
            line = (f"{name:6s} {label:17s} world error median {r['xy'][0]:.3f} p95 "
                    f"{r['xy'][1]:.3f} mm, false poses {r['false']}")
            if not fixed:
                line += (f"; z_c median {r['z_c'][0]:.2f} p95 {r['z_c'][1]:.2f} mm, z_b median "
                         f"{r['z_b'][0]:.2f} p95 {r['z_b'][1]:.2f} mm, pitch median "
                         f"{r['pitch'][0]:.3f} p95 {r['pitch'][1]:.3f} deg")
            print(line)
        if name == "climb":
            for shift in (0.0, 150.0):
                model = TrackerModel.from_rig(camera, rig, height_map=climb_map(shift))
                r = accuracy(model, imgs, truth)
                print(f"climb  with the map {shift:3.0f} mm off: world error median "
                      f"{r['xy'][0]:.3f} p95 {r['xy'][1]:.3f} mm; z_c p95 {r['z_c'][1]:.2f}, "
                      f"z_b p95 {r['z_b'][1]:.2f} mm, pitch p95 {r['pitch'][1]:.3f} deg")
            for kind, (rel, mm) in radius_noise(imgs, truth).items():
                print(f"climb  still on the floor: {kind} target's radius noise {rel * 100:.4f} "
                      f"% (1 sigma) = {mm:.2f} mm of height")
            for text in breakdown(imgs, truth):
                print(text)
        else:
            for kind, (rel, mm) in radius_noise(imgs, truth, still=False).items():
                print(f"path   in motion: {kind} target's radius noise {rel * 100:.4f} "
                      f"% (1 sigma) = {mm:.2f} mm of height")
            s = speed(imgs)
            print(f"ROI path 640x480 ({s['frames']} frames, medians): fixed height "
                  f"{s['fixed_ms']:.3f} ms, measured heights {s['heights_ms']:.3f} ms, ratio "
                  f"{s['ratio']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
