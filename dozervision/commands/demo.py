"""``dozervision demo``: the main job on the built-in synthetic rig, with the truth beside it."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run the pipeline on the built-in synthetic rig",
        description="Render a synthetic calibration set and floor board for a camera like the "
                    "reference rig's tracking camera, calibrate it, compare with the truth, "
                    "then track the synthetic robot with that calibration; then calibrate the "
                    "scan laser from a bare-floor scan, reprocess a scan of a stone pile and "
                    "one of the bare floor, and diff them.",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--seed", type=int, default=1, help="seed of the synthetic rig")
    p.add_argument("--views", type=int, default=20, help="calibration views to render")
    p.add_argument("--track-frames", type=int, default=320,
                   help="frames of the synthetic tracking pass (it includes an occlusion)")
    p.add_argument("--no-scan", action="store_true",
                   help="skip the laser-scan part (calibrate-laser, reprocess, diff)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dozervision.synth.demo import run_demo

    return run_demo(args.out, seed=args.seed, views=args.views, track_frames=args.track_frames,
                    scan=not args.no_scan)
