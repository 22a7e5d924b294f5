"""``dozervision track``: the live tracker, a thin loop around :func:`tracker.track_frame`."""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dozervision.camera.files import load_camera
from dozervision.camera.model import CameraModel
from dozervision.commands.argtypes import number
from dozervision.config import load_rig
from dozervision.errors import UserError
from dozervision.tracking.tracker import (
    LOST,
    REACQUIRED,
    TRACKED,
    FrameResult,
    TrackerModel,
    TrackerState,
    track_frame,
)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track", help="track the robot's targets and log its pose every frame",
        description="Track the robot's two targets with an adaptive ROI; one pose-log row per "
                    "frame (tracked / reacquired / lost).",
    )
    p.add_argument("--source", required=True,
                   help="camera index (0), video file, image glob or directory, or synth[:SCENE]")
    p.add_argument("--camera", type=Path, default=None,
                   help="tracking camera file with a floor pose (default: the rig config's "
                        "tracking_camera.calibration)")
    p.add_argument("--rig", type=Path, default=None, help="rig configuration (default: packaged)")
    p.add_argument("--log", type=Path, default=None, help="pose log to write (CSV)")
    p.add_argument("--preview", type=Path, default=None, metavar="DIR|FILE.mp4",
                   help="draw ROI, ellipses and heading: PNGs into DIR, or a video file")
    p.add_argument("--max-frames", type=_positive_int, default=None, metavar="N",
                   help="stop after N frames")
    p.add_argument("--fps", type=float, default=None,
                   help="frame rate for an image sequence (t_s = index / fps) or the synthetic rig")
    p.add_argument("--timestamps", type=Path, default=None,
                   help="CSV sidecar (file,t_s) with the capture times of an image sequence")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=None,
                   help="deliver frames at their timestamps (default: on for the synthetic rig, "
                        "off for files: a recorded pass is reprocessed as fast as possible; "
                        "--realtime replays it at its own pace, e.g. to try PC1)")
    p.add_argument("--serial", default=None, metavar="PORT",
                   help="publish every frame's POSE to PC1 on this port (device path or pyserial "
                        "URL, e.g. /dev/ttyUSB0, socket://host:port); baud from the rig config")
    p.add_argument("--serial-log", type=Path, default=None, metavar="FILE.jsonl",
                   help="JSON-lines log of every frame sent to and received from PC1")
    p.add_argument("--quiet", action="store_true", help="no summary on stdout")
    p.set_defaults(func=run)


_positive_int = number("a whole number", integer=True, low=1)


@dataclass
class Summary:
    """Counts and per-frame processing times (s) of a run; truth errors for the synthetic rig."""

    frames: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {TRACKED: 0, REACQUIRED: 0, LOST: 0})
    times_s: list[float] = field(default_factory=list)
    read_errors: int = 0
    wall_s: float = 0.0
    centre_err_px: list[float] = field(default_factory=list)
    world_err_mm: list[float] = field(default_factory=list)
    false_poses: int = 0

    def add(self, result: FrameResult, seconds: float) -> None:
        self.frames += 1
        self.counts[result.status] += 1
        self.times_s.append(seconds)

    def add_truth(self, result: FrameResult, truth: object) -> None:
        """Compare with the synthetic rig's true state (a ``RobotState``)."""
        if result.pose is None:
            return
        from dozervision.synth.evaluate import FALSE_POSE_MM, pose_errors

        e_px, e_mm, _ = pose_errors(result.pose, truth)
        self.world_err_mm += e_mm
        self.centre_err_px += e_px
        if max(e_mm) > FALSE_POSE_MM:
            self.false_poses += 1

    def lines(self) -> list[str]:
        t = np.array(self.times_s or [math.nan]) * 1e3
        fps = self.frames / self.wall_s if self.wall_s > 0 else math.nan
        out = [
            f"frames {self.frames}: tracked {self.counts[TRACKED]}, reacquired "
            f"{self.counts[REACQUIRED]}, lost {self.counts[LOST]}"
            + (f" ({self.read_errors} unreadable)" if self.read_errors else ""),
            f"processing per frame: median {np.median(t):.2f} ms, 99th percentile "
            f"{np.percentile(t, 99):.2f} ms; {fps:.1f} frames/s overall",
        ]
        if self.centre_err_px:
            px, mm = np.array(self.centre_err_px), np.array(self.world_err_mm)
            out.append(
                f"against the synthetic truth: centre error median {np.median(px):.3f} px, "
                f"95th percentile {np.percentile(px, 95):.3f} px; world error median "
                f"{np.median(mm):.3f} mm; false poses {self.false_poses}")
        return out


def load_tracking_camera(path: Path) -> CameraModel:
    """The tracking camera; without a floor pose it cannot map pixels to the world."""
    camera = load_camera(path)
    if not camera.has_floor_pose:
        raise UserError(
            f"{path}: the camera file has no floor pose; run `dozervision calibrate-floor` "
            f"with an image of the board lying on the floor first")
    return camera


def run(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    cam_path = args.camera or Path(rig.tracking_camera.calibration_path)
    camera = load_tracking_camera(cam_path)
    model = TrackerModel.from_rig(camera, rig)

    from dozervision.tracking.sources import open_source

    source = open_source(
        args.source, fps=args.fps, default_fps=rig.tracking_camera.frame_rate_hz,
        timestamps=args.timestamps, realtime=args.realtime,
    )
    log = preview = link = None
    summary = Summary()
    interrupted = False
    try:
        if args.log is not None:
            from dozervision.tracking.poselog import PoseLogWriter

            log = PoseLogWriter(args.log)
        if args.serial is not None:
            from dozervision.link.serial_link import Link

            # the link's reader and writer threads wait for the GIL while this loop runs
            # Python code; a 1 ms switch interval (default 5 ms) keeps the pose's way to the
            # port short (benchmarks/bench_link.py: p99 26 ms -> 1.5 ms with a busy caller)
            sys.setswitchinterval(0.001)
            # a port that is not there yet (PC1 off, adapter unplugged) is waited for in the
            # background: the tracker logs poses meanwhile
            link = Link.from_config(rig.serial, port=args.serial, log=args.serial_log,
                                    wait_for_port=True).start()
        from_camera = source.live  # a camera's t_s is time.monotonic()
        state = TrackerState()
        start = time.perf_counter()
        checked = False
        for frame in source:
            arrival = time.perf_counter()
            arrival_mono = time.monotonic()
            grey = frame.image
            if not checked:
                h, w = grey.shape[:2]
                camera.check_image_size(w, h, f"frame {frame.name}")
                if args.preview is not None:
                    from dozervision.tracking.preview import PreviewWriter, draw

                    fps = args.fps or rig.tracking_camera.frame_rate_hz
                    preview = PreviewWriter(args.preview, fps, (w, h))
                checked = True
            if frame.error is not None:
                summary.read_errors += 1
                result = FrameResult(frame.t_s, frame.index, LOST, None, model.full_frame)
                state = TrackerState()
            else:
                result, state = track_frame(model, state, grey, frame.t_s, frame.index)
            if link is not None:
                capture_s = frame.t_s if from_camera else arrival_mono
                link.publish_pose(pose_message(result, capture_s), arrival_s=arrival_mono)
            if log is not None:
                log.write(result)
            summary.add(result, time.perf_counter() - arrival)
            if frame.truth is not None:
                summary.add_truth(result, frame.truth)
            if preview is not None:
                preview.write(draw(grey, result), frame.index)
            if args.max_frames is not None and summary.frames >= args.max_frames:
                break
        summary.wall_s = time.perf_counter() - start
    except KeyboardInterrupt:
        interrupted = True
        summary.wall_s = time.perf_counter() - start
    finally:
        source.close()
        if log is not None:
            log.close()
        if preview is not None:
            preview.close()
        if link is not None:
            link.close()
    if not args.quiet:
        if interrupted:
            print("interrupted")
        for line in summary.lines():
            print(line)
        if args.log is not None:
            print(f"pose log: {args.log}")
        if link is not None:
            print(f"serial link {args.serial}: {link.stats().summary()}")
    failed = getattr(source, "failed", False)
    if failed:
        print(f"dozervision: error: {source.end_reason}", file=sys.stderr)
        return 1
    if summary.frames == 0:
        raise UserError(f"{args.source}: the source delivered no frames")
    return 0


def pose_message(result: FrameResult, capture_s: float):
    """The POSE message of one frame; ``capture_s`` on the time.monotonic() clock."""
    from dozervision.link import protocol as p

    capture_us = int(round(capture_s * 1e6))
    pose = result.pose
    if pose is None:
        return p.Pose.lost(capture_us, 0, result.frame)
    status = p.PoseStatus.TRACKED if result.status == TRACKED else p.PoseStatus.REACQUIRED
    return p.Pose(capture_us, 0, result.frame, pose.x_c_mm, pose.y_c_mm, pose.x_b_mm,
                  pose.y_b_mm, pose.heading_deg, pose.v_b_mm_s, pose.x_a_mm, status)
