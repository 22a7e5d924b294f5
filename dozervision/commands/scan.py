"""``dozervision scan``: a live laser scan synchronised with PC1's stepper (the session, its
rules and faults: :mod:`dozervision.laser.live_scan`; docs/live-scan.md).

It opens the camera (``--source``: a camera index, or ``synth-scan:SCENE@STATE.json`` for the
synthetic scan camera following ``sim-pc1 --motor-state``) and the serial link, takes the scan
into ``--out`` with a progress bar on a terminal, and prints the summary line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dozervision.commands.argtypes import add_camera_settings, number, positive, positive_int
from dozervision.errors import UserError

_count = number("a whole number >= 0", integer=True, low=0)
_seconds = number("a time in s", low=0, low_open=True)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "scan", help="take a live laser scan synchronised with PC1's stepper",
        description="Laser-off image, then one laser-on image per stepper position of the "
                    "rig's [laser] schedule, each frame in manifest.json once its image is on "
                    "disk; lost acknowledgements resent; --resume continues an interrupted "
                    "scan; at the end the height map (as reprocess).",
    )
    s.add_argument("--source", required=True,
                   help="scan camera: a camera index (0, 1, ...) or synth-scan:SCENE@FILE "
                        "(the synthetic camera; FILE from sim-pc1 --motor-state)")
    s.add_argument("--serial", required=True, metavar="PORT",
                   help="serial port of PC1 (device, pty or pyserial URL)")
    s.add_argument("--out", required=True, type=Path, metavar="DIR", help="scan directory")
    s.add_argument("--rig", type=Path, metavar="FILE", help="rig file (default: packaged)")
    s.add_argument("--camera", type=Path, metavar="FILE",
                   help="scan camera file (its size is checked; for the height map)")
    s.add_argument("--laser", type=Path, metavar="FILE",
                   help="laser file from calibrate-laser (for the height map)")
    s.add_argument("--resume", action="store_true",
                   help="continue the interrupted scan in --out")
    s.add_argument("--no-process", action="store_true", help="do not make the height map")
    s.add_argument("--cloud", action="store_true",
                   help="also write cloud.ply with the height map (slower)")
    s.add_argument("--hw-trigger", action="store_true",
                   help="PC1 steps and triggers the camera (SCAN_CTRL HW_TRIGGER); this side "
                        "records")
    s.add_argument("--max-retries", type=_count, default=None, metavar="N",
                   help="resends of an unanswered STEP_REQ before the scan stops (default: the "
                        "rig's [serial] step_retries, 5)")
    s.add_argument("--ack-timeout", type=_seconds, default=None, metavar="S",
                   help="wait per STEP_REQ attempt (default: the rig's [serial] ack_timeout)")
    s.add_argument("--approach", type=_count, default=None, metavar="USTEPS",
                   help="approach the first frame (and a resumed one) from this many usteps "
                        "below, against backlash (default: the rig's [laser] "
                        "approach_microsteps, 4)")
    s.add_argument("--pc1-timeout", type=_seconds, default=3.0, metavar="S",
                   help="wait for PC1's first heartbeat (default 3)")
    s.add_argument("--fps", type=positive, default=30.0,
                   help="camera frame rate, Hz (default 30)")
    add_camera_settings(s, "the driver's; synthetic: 4000")
    s.add_argument("--frame-period", type=positive_int, default=100, metavar="MS",
                   help="--hw-trigger: shortest time between triggers, ms (default 100)")
    s.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                   help="worker processes of the height map (default 1)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=run)


def _open_camera(args: argparse.Namespace):
    """The --source as a live-scan camera."""
    from dozervision.laser.live_scan import SourceCamera

    if args.source.startswith("synth-scan"):
        from dozervision.synth.live_camera import open_live_camera

        exposure = (args.exposure or 4000.0) / 1e6
        if exposure >= 1 / args.fps:
            raise UserError(f"--exposure {args.exposure:g} us is longer than a frame at "
                            f"--fps {args.fps:g}")
        return open_live_camera(args.source, fps=args.fps, triggered=args.hw_trigger,
                                exposure_s=exposure)
    from dozervision.tracking.sources import CameraSettings, open_source

    settings = CameraSettings(args.exposure, args.gain, args.white_balance)
    source = open_source(args.source, fps=args.fps, settings=settings)
    if not source.live:
        source.close()
        raise UserError(f"{args.source}: a live scan needs a camera (an index such as 0) or "
                        "synth-scan:SCENE@FILE, not a recording")
    return SourceCamera(source, fps=args.fps)


def run(args: argparse.Namespace) -> int:
    from dozervision.config import load_rig
    from dozervision.laser import live_scan as ls
    from dozervision.link.serial_link import Link

    rig = load_rig(args.rig)
    opts = ls.LiveScanOptions(
        out=args.out, rig=rig, rig_path=args.rig, camera_file=args.camera,
        laser_file=args.laser, resume=args.resume, process=not args.no_process,
        hw_trigger=args.hw_trigger,
        max_retries=rig.serial.step_retries if args.max_retries is None else args.max_retries,
        ack_timeout_s=args.ack_timeout or rig.serial.ack_timeout_s,
        approach_usteps=rig.laser.approach_microsteps if args.approach is None else args.approach,
        pc1_timeout_s=args.pc1_timeout,
        frame_period_ms=args.frame_period,
        exposure_us=int(args.exposure or 4000), jobs=args.jobs, port=args.serial,
        cloud=args.cloud)
    camera = _open_camera(args)
    clock = ls.AckClock()
    bar = _progress_bar(len(rig.laser.frame_microsteps()), args.quiet)
    # a pty that is being reopened (sim-pc1 --close-for) is waited for: PC1 absent is then
    # the one-line error after --pc1-timeout
    link = Link.from_config(rig.serial, args.serial, on_message=clock.on_message,
                            wait_for_port=True)

    def progress(done: int, total: int, duplicates: int) -> None:
        if bar is not None:
            bar.n = done
            bar.set_postfix_str(f"retries {link.stats().step_retries}", refresh=True)

    try:
        with link:
            summary = ls.run_live_scan(camera, link, clock, opts, progress)
    finally:
        if bar is not None:
            bar.close()
        camera.close()
    print(summary.line())
    return 0


def _progress_bar(total: int, quiet: bool):
    """A progress bar of frames (with retries and elapsed time) on a terminal, or None."""
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc="scan", unit="frame", file=sys.stderr, leave=False)


__all__ = ["add_parsers", "run"]
