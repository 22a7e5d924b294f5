"""``dozervision view FILE.ply|heightmap.npz``: a scan's points in open3d's desktop viewer.

Loading and checking are :func:`dozervision.laser.cloud.load_view_cloud`'s, the window
:func:`dozervision.laser.cloud.show`'s; this prints what is shown.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "view", help="show a point cloud (cloud.ply) or a height map (.npz) in 3-D",
        description="Open open3d's desktop viewer on a scan's cloud.ply (every triangulated "
                    "point) or a heightmap.npz (one point per known cell), coloured by height. "
                    "Drag to turn, scroll to zoom, H for the viewer's keys. Needs a display.",
    )
    p.add_argument("file", type=Path, metavar="FILE", help="a .ply point cloud or a .npz "
                   "height map")
    p.add_argument("--info", action="store_true",
                   help="print the points' count and extent only (no window)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dozervision.laser.cloud import load_view_cloud, show

    cloud = load_view_cloud(args.file)
    print(cloud.summary())
    if not args.info:
        show(cloud, f"dozervision view {args.file.name}")
    return 0
