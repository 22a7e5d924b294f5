"""The tracker against the synthetic rig's ground truth: shared by the tests and `make bench`."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera import CameraModel
from dozervision.config import RigConfig, default_rig
from dozervision.synth.datasets import camera_from_json
from dozervision.tracker import FrameResult, TrackerModel, TrackerState, track_frame

FALSE_POSE_MM = 3.0  # a target reported this far from the truth is a false pose


def track_sequence(
    directory: Path, camera: CameraModel | None = None, rig: RigConfig | None = None
) -> tuple[list[FrameResult], list]:
    """Track a cached synthetic sequence (``tracking_set``) frame by frame.

    With the true camera of the set unless ``camera`` (e.g. a calibration of it) is given.
    Returns the results and the true ``RobotState`` of every frame.
    """
    from dozervision.synth.tracking import read_truth

    meta = json.loads((directory / "truth.json").read_text())
    cam = camera_from_json(meta["camera"]) if camera is None else camera
    model = TrackerModel.from_rig(cam, rig or default_rig())
    truth = read_truth(directory)
    state = TrackerState()
    results = []
    for fname, st in zip(meta["files"], truth, strict=True):
        grey = cv2.imread(str(directory / fname), cv2.IMREAD_GRAYSCALE)
        res, state = track_frame(model, state, grey, st.t_s, st.frame)
        results.append(res)
    return results, truth


@dataclass(frozen=True)
class TrackingErrors:
    """Per-target errors of the poses reported (two entries per posed frame)."""

    centre_px: np.ndarray  # image of the circle centre vs the true one, px
    world_mm: np.ndarray  # world X, Y distance, mm
    heading_deg: np.ndarray  # one per posed frame, absolute, deg
    false_poses: int  # frames with a target more than FALSE_POSE_MM off

    def summary(self) -> dict[str, float]:
        return {
            "centre_px_median": float(np.median(self.centre_px)),
            "centre_px_p95": float(np.percentile(self.centre_px, 95)),
            "world_mm_median": float(np.median(self.world_mm)),
            "heading_deg_median": float(np.median(self.heading_deg)),
            "false_poses": self.false_poses,
        }


def pose_errors(pose, truth) -> tuple[list[float], list[float], float]:
    """One pose against the true ``RobotState``: centre errors (large, small) px, world errors
    (large, small) mm, and the absolute heading error in deg."""
    px = [math.dist(pose.large.centre_px, truth.large_px),
          math.dist(pose.small.centre_px, truth.small_px)]
    mm = [math.hypot(pose.x_c_mm - truth.x_c_mm, pose.y_c_mm - truth.y_c_mm),
          math.hypot(pose.x_b_mm - truth.x_b_mm, pose.y_b_mm - truth.y_b_mm)]
    heading = abs((pose.heading_deg - truth.heading_deg + 180.0) % 360.0 - 180.0)
    return px, mm, heading


def tracking_errors(results: list[FrameResult], truth: list) -> TrackingErrors:
    px, mm, hd, false = [], [], [], 0
    for r, t in zip(results, truth, strict=True):
        if r.pose is None:
            continue
        e_px, e_mm, e_hd = pose_errors(r.pose, t)
        px += e_px
        mm += e_mm
        false += max(e_mm) > FALSE_POSE_MM
        hd.append(e_hd)
    return TrackingErrors(np.array(px), np.array(mm), np.array(hd), false)


def displacement_errors_pct(results: list[FrameResult], truth: list) -> dict[str, float]:
    """Table A.3-style moves (``moves`` scene): per pair, (measured - true) / true in %.

    The robot stands still at pose ``NAMEa`` then ``NAMEb`` for several frames; the measured
    position of each is the mean over its frames.
    """
    by_label: dict[str, list] = {}
    for r, t in zip(results, truth, strict=True):
        if r.pose is not None and t.label:
            by_label.setdefault(t.label, []).append((r.pose, t))
    out = {}
    for name in sorted({lbl[:-1] for lbl in by_label}):
        if f"{name}a" not in by_label or f"{name}b" not in by_label:
            continue
        (p0, t0), (p1, t1) = zip(*by_label[f"{name}a"], strict=True), zip(
            *by_label[f"{name}b"], strict=True)
        meas = math.hypot(np.mean([p.x_c_mm for p in p1]) - np.mean([p.x_c_mm for p in p0]),
                          np.mean([p.y_c_mm for p in p1]) - np.mean([p.y_c_mm for p in p0]))
        true = math.hypot(t1[0].x_c_mm - t0[0].x_c_mm, t1[0].y_c_mm - t0[0].y_c_mm)
        out[name] = (meas - true) / true * 100.0
    return out
