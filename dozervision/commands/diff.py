"""``dozervision diff PRE.npz POST.npz``: the material one bulldozing pass moved.

The comparison and its pictures are :func:`dozervision.laser.height_diff.diff_height_maps`'s;
this prints the volumes (or their JSON summary).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dozervision.commands.argtypes import number


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diff", help="volume removed and added between two height maps, and a picture",
        description="Compare the height maps before and after a pass: volume removed and added "
                    "(cm^3) over the cells known in both (measured, or filled between two "
                    "stripes: see --measured-only), and a picture of the height change. Both "
                    "maps must be on the same grid (no resampling).",
    )
    p.add_argument("pre", type=Path, metavar="PRE.npz", help="height map before the pass")
    p.add_argument("post", type=Path, metavar="POST.npz", help="height map after the pass")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT_DIR",
                   help="directory for diff.png and diff_mean_height.png (default: POST's "
                        "directory)")
    p.add_argument("--threshold", type=_non_negative_mm, default=0.0, metavar="MM",
                   help="ignore changes of at most this many mm per cell in removed/added "
                        "(default 0; noise of sd s adds about 0.4 s x area to each otherwise)")
    p.add_argument("--measured-only", action="store_true",
                   help="compare only cells measured in both maps, not filled ones. Two scans' "
                        "stripes rarely fall in the same cells, so this compares about a third "
                        "of the area and the volumes cover only that third")
    p.add_argument("--align", action="store_true",
                   help="align POST onto PRE on their bare floor first (point-to-plane ICP of "
                        "the cells near the floor plane outside the material): for a scan "
                        "camera bumped between the two scans")
    p.add_argument("--no-picture", action="store_true", help="print the volumes only")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.set_defaults(func=run)


_non_negative_mm = number("a height in mm", low=0)


def run(args: argparse.Namespace) -> int:
    from dozervision.laser.height_diff import diff_height_maps

    d = diff_height_maps(args.pre, args.post, threshold_mm=args.threshold,
                         measured_only=args.measured_only, picture_dir=args.output,
                         pictures=not args.no_picture, align=args.align)
    if args.json:
        print(json.dumps(d.as_dict(), indent=2))
        return 0
    vc = d.change
    print(f"pre  {args.pre}: {d.pre.summary()}")
    print(f"post {args.post}: {d.post.summary()}")
    a = d.alignment
    if a is not None:
        print(f"aligned post on {a.floor_cells} bare-floor cells: lifted {a.lift_mm:+.2f} mm, "
              f"tilted {a.tilt_deg:.3f} deg; its post - pre {a.before_rms_mm:.2f} mm RMS before, "
              f"{a.after_rms_mm:.2f} mm after")
    both = "measured in both" if args.measured_only else "known in both"
    filled = ("" if args.measured_only else
              f", {100 * vc.fraction_compared_filled:.0f} % of them filled in either map")
    print(f"compared {vc.cells_compared} cells {both} ({100 * vc.fraction_compared:.1f} % "
          f"of the grid, {vc.area_compared_cm2:.1f} cm^2{filled})"
          + (f"; changes <= {vc.threshold_mm:g} mm ignored" if vc.threshold_mm > 0 else ""))
    print(f"removed {vc.removed_cm3:.2f} cm^3 ({vc.cells_lowered} cells lowered, "
          f"up to {vc.max_lowering_mm:.2f} mm)")
    print(f"added   {vc.added_cm3:.2f} cm^3 ({vc.cells_raised} cells raised, "
          f"up to {vc.max_raise_mm:.2f} mm)")
    print(f"net     {vc.net_cm3:+.2f} cm^3 (post - pre)")
    for p in d.pictures:
        print(f"wrote {p}")
    return 0
