"""``dozervision demo``: the main job on the built-in synthetic rig, with the truth beside it."""

from __future__ import annotations

import argparse
from pathlib import Path

from dozervision.commands.argtypes import positive


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run the pipeline on the built-in synthetic rig",
        description="One run of the whole rig on the synthetic rig, over a pseudo-terminal to "
                    "the PC1 emulator (sim-pc1): calibrate both cameras and the laser, a live "
                    "pre-pass scan of a stone pile, a tracked pass publishing POSE and PROFILE, "
                    "a live post-pass scan of the pile as the pass left it, diff and aux, and "
                    "a report of every step against the synthetic truth (OUT/pass1/report.md)."
                    " --offline: the older demo of rendered scans reprocessed.",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--seed", type=int, default=1, help="seed of the synthetic rig")
    p.add_argument("--views", type=int, default=20, help="calibration views to render")
    p.add_argument("--track-frames", type=int, default=320,
                   help="with --offline: frames of the synthetic tracking pass (it includes an "
                        "occlusion)")
    p.add_argument("--no-scan", action="store_true",
                   help="with --offline: skip the laser-scan part (calibrate-laser, reprocess, "
                        "diff)")
    p.add_argument("--offline", action="store_true",
                   help="the older offline demo (tracking on synth:distractors, rendered scans "
                        "reprocessed) instead of the whole rig's live pass")
    p.add_argument("--scan-fps", type=positive, default=60.0, metavar="HZ",
                   help="frame rate of the synthetic scan camera in the live scans (default "
                        "60; the reference rig's camera: 30)")
    p.add_argument("--stepper-move-ms", type=positive, default=5.0, metavar="MS",
                   help="time the emulated stepper takes per move (sim-pc1 --move-time; "
                        "default 5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.offline:
        from dozervision.synth.rig_run import run_rig

        return run_rig(args.out, seed=args.seed, views=args.views, fps=args.scan_fps,
                       move_s=args.stepper_move_ms / 1000.0)
    from dozervision.synth.demo import run_demo

    return run_demo(args.out, seed=args.seed, views=args.views, track_frames=args.track_frames,
                    scan=not args.no_scan)
