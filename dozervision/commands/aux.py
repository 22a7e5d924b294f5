"""``dozervision aux --heightmap PRE.npz --poses poses.csv -o aux.csv`` / ``aux PASS_DIR...``:
the material-profile variables at every pose of a pose log.

The work is :func:`dozervision.profile.aux_run.run_aux`'s; this prints what it wrote.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "aux", help="profile variables (h_a, h_b, h_c, h_r, h_dr) at every pose of a pose log",
        description="Take the material-profile variables at every pose of a pose log from a "
                    "pre-pass height map (and the post-pass heights z_b, z_c under the blade "
                    "and the robot centre from a post-pass map): the pose log with the "
                    "variables, their smallest known share and their flags appended.",
    )
    p.add_argument("passes", nargs="*", type=Path, metavar="PASS_DIR",
                   help="pass directories (with pass.json): each pass's pose log on its pre- "
                        "and post-pass maps, into its aux.csv and aux.png (instead of "
                        "--heightmap, --poses, --post, -o and --plot)")
    p.add_argument("--heightmap", type=Path, default=None, metavar="PRE.npz",
                   help="pre-pass height map (heightmap.npz of `dozervision reprocess`)")
    p.add_argument("--poses", type=Path, default=None, metavar="POSES.csv",
                   help="pose log of `dozervision track --log`")
    p.add_argument("--post", type=Path, default=None, metavar="POST.npz",
                   help="post-pass height map: adds z_b_mm, z_c_mm")
    p.add_argument("--regions", choices=("rotated", "thesis"), default="rotated",
                   help="rotated: the rectangles the pose defines (default); thesis: X within "
                        "+-epsilon, Y between the edges' Y (A.39-A.41, exact only at heading 0)")
    p.add_argument("--method", choices=("auto", "exact", "fast"), default="auto",
                   help="region sums: fast (prefix tables along the regions' edges) or exact "
                        "(cell overlap areas); the same numbers within 1e-8 mm (auto: fast)")
    p.add_argument("--rig", type=Path, default=None, metavar="FILE",
                   help="rig configuration: [robot] widths and distances (default: packaged)")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="AUX.csv",
                   help="the pose log with the variables appended")
    p.add_argument("--plot", type=Path, default=None, metavar="AUX.png",
                   help="also draw the map with the path and the regions at a few poses, and "
                        "h_a, h_b, h_r (and z_b, z_c) along x_b")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dozervision.errors import UserError
    from dozervision.profile.aux_run import run_aux

    explicit = [f"--{n}" for n in ("heightmap", "poses", "post", "output", "plot")
                if getattr(args, n) is not None]
    if args.passes:
        if explicit:
            raise UserError(f"{explicit[0]}: not with PASS_DIR (a pass gives its own maps, "
                            "pose log and outputs)")
        from dozervision.passes import aux_pass, read_passes

        for p in read_passes(args.passes):
            _print(aux_pass(p, regions=args.regions, method=args.method, rig=args.rig)[0])
        return 0
    for n in ("heightmap", "poses", "output"):
        if getattr(args, n) is None:
            raise UserError(f"give --heightmap, --poses and -o, or PASS_DIR (--{n} missing)")
    _print(run_aux(args.heightmap, args.poses, args.output, post=args.post,
                   regions=args.regions, rig=args.rig, method=args.method, plot=args.plot))
    return 0


def _print(s) -> None:
    """What one run wrote (an :class:`~dozervision.profile.aux_run.AuxSummary`)."""
    known = ", ".join(f"{name[:-3]} {n}" for name, n in s.known.items())
    print(f"{s.rows} rows, {s.found} with a pose; known: {known}")
    print(f"wrote {s.output}")
    for line in s.warnings:
        print(f"warning: {line}", file=sys.stderr)
    if s.plot is not None:
        print(f"wrote {s.plot}")
