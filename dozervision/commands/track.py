"""``dozervision track``: the live tracker (:func:`dozervision.tracking.session.run_session`).

Only argument handling and printing here: the session, and the tracker with it, is imported
when the command runs, so ``dozervision track --help`` starts without them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from dozervision.commands.argtypes import add_camera_settings, number, positive_int
from dozervision.errors import UserError

if TYPE_CHECKING:
    from dozervision.tracking.session import SessionResult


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
    p.add_argument("--max-frames", type=positive_int, default=None, metavar="N",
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
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="record the frames as they come (grey PNGs and timestamps.csv) into "
                        "a new or empty DIR; --source DIR replays them exactly")
    p.add_argument("--heightmap", type=Path, default=None, metavar="PRE.npz",
                   help="pre-pass height map: publish every frame's profile variables at its "
                        "pose as PROFILE (with --serial) and add them to the pose log")
    p.add_argument("--candidates", type=Path, default=None, metavar="FILE.csv",
                   help="log every candidate blob of every frame's search: position, size, "
                        "axis ratio, fill, circle fit and why it was not a target")
    p.add_argument("--fixed-height", action="store_true",
                   help="map every target on the rig's target height (the thesis's assumption) "
                        "instead of measuring each target's height from its image")
    p.add_argument("--height-calibration-frames", type=_natural_int, default=15, metavar="N",
                   help="the first N posed frames, the robot on the bare floor, calibrate each "
                        "target's effective diameter (default 15; 0: the rig's diameters)")
    add_camera_settings(p)  # a live camera only; what the driver reports goes into the log
    p.add_argument("--quiet", action="store_true", help="no summary on stdout")
    p.set_defaults(func=run)


_natural_int = number("a whole number", integer=True, low=0)


def run(args: argparse.Namespace) -> int:
    """Exit 0; 1 when the run gave no result (the camera gave up, every frame lost); 2 when it
    was stopped by a bad frame or an output that failed (the summary is printed first)."""
    from dozervision.tracking.session import SessionStopped, run_session
    from dozervision.tracking.sources import CameraSettings

    try:
        result = run_session(
            args.source, camera_path=args.camera, rig_path=args.rig, log_path=args.log,
            preview_path=args.preview, max_frames=args.max_frames, fps=args.fps,
            timestamps_path=args.timestamps, realtime=args.realtime, serial_port=args.serial,
            serial_log_path=args.serial_log, record_path=args.record,
            ctrl_c_ends_run=getattr(args, "ctrl_c_ends_run", True),
            heightmap_path=args.heightmap, candidates_path=args.candidates,
            fixed_height=args.fixed_height,
            height_calibration_frames=args.height_calibration_frames,
            camera_settings=CameraSettings(args.exposure, args.gain, args.white_balance))
    except SessionStopped as stopped:
        if stopped.result.summary.frames:
            _report(stopped.result, args.quiet)
        raise UserError(str(stopped)) from None
    _report(result, args.quiet)
    if result.failure is not None:
        print(f"dozervision: error: {result.failure}", file=sys.stderr)
        return 1
    if result.summary.frames == 0 and not result.interrupted:
        raise UserError(f"{args.source}: the source delivered no frames")
    if result.all_lost:
        print(f"dozervision: error: {args.source}: the targets were found in none of the "
              f"{result.summary.frames} frames; check the camera file, the rig's target sizes,"
              " height and threshold, and the source", file=sys.stderr)
        return 1
    return 0


def _report(result: SessionResult, quiet: bool) -> None:
    """The summary on stdout (unless ``quiet``), then the warnings on stderr."""
    if not quiet:
        for line in result.lines():
            print(line)
    sys.stdout.flush()
    for w in result.warnings():
        print(f"warning: {w}", file=sys.stderr)
