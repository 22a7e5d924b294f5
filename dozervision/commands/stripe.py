"""``dozervision stripe IMAGE... -o stripes.csv``: the laser stripe of plain images.

The work is :func:`dozervision.laser.stripe_run.run_stripe`'s; this prints what it wrote.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dozervision.commands.argtypes import number

ORIENTATION_CHOICES = ("auto", "rows", "columns")
CHANNEL_CHOICES = ("auto", "grey", "red", "green", "blue")


def add_parsers(sub: argparse._SubParsersAction) -> None:
    from dozervision.laser import ESTIMATOR_NAMES

    p = sub.add_parser(
        "stripe", help="find the laser stripe in images: a CSV of points and overlays",
        description="Find the laser stripe in laser-on images (colour or grey), without a scan "
                    "directory or a laser geometry: one CSV row per point, optionally an "
                    "overlay of every image with its points drawn.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE", help="laser-on images or globs")
    p.add_argument("--laser-off", type=Path, default=None, metavar="FILE",
                   help="laser-off image of the same scene, subtracted (default: the "
                        "background is estimated from each image)")
    p.add_argument("--orientation", choices=ORIENTATION_CHOICES, default="auto",
                   help="rows: a point per image row (the stripe runs down the image); "
                        "columns: per column; auto (default): guessed from each image")
    p.add_argument("--channel", choices=CHANNEL_CHOICES, default="auto",
                   help="image searched in a colour frame: grey, one channel, or auto (grey "
                        "and the laser colour's excess over the others; default)")
    p.add_argument("--wavelength", type=number("a wavelength in nm", low=200, high=2000),
                   default=None, metavar="NM",
                   help="laser wavelength, nm: gives the laser colour for --channel auto "
                        "(default: the rig's with --rig, else the colour is found in each "
                        "image)")
    p.add_argument("--rig", type=Path, default=None, metavar="FILE",
                   help="rig configuration: its [laser] wavelength, threshold_fraction and "
                        "max_beam_width (default: none, the extractor's defaults)")
    p.add_argument("--estimator", choices=ESTIMATOR_NAMES, default=None,
                   help="sub-pixel estimator (default: centroid)")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="STRIPES.csv",
                   help="the points, one row per point")
    p.add_argument("--overlay", type=Path, default=None, metavar="DIR",
                   help="write NAME_stripe.png, every image with its points, into DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dozervision.laser.stripe_run import run_stripe

    r = run_stripe(args.images, args.output, laser_off=args.laser_off,
                   orientation=args.orientation, channel=args.channel,
                   estimator=args.estimator, wavelength_nm=args.wavelength,
                   overlay_dir=args.overlay, rig=args.rig)
    for name, n, lines, orientation in r.images:
        print(f"{name}: {n} points on {lines} {orientation}")
    print(f"wrote {r.output} ({r.points} points)")
    if r.overlays:
        print(f"wrote {len(r.overlays)} overlays to {r.overlays[0].parent}")
    return 0
