"""``dozervision diff PRE.npz POST.npz``: the material one bulldozing pass moved."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dozervision.commands.argtypes import number
from dozervision.errors import UserError
from dozervision.laser.heightmap import GridMismatchError, volume_change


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
                   help="directory for diff.png and diff_profile.png (default: POST's directory)")
    p.add_argument("--threshold", type=_non_negative_mm, default=0.0, metavar="MM",
                   help="ignore changes of at most this many mm per cell in removed/added "
                        "(default 0; noise of sd s adds about 0.4 s x area to each otherwise)")
    p.add_argument("--measured-only", action="store_true",
                   help="compare only cells measured in both maps, not filled ones. Two scans' "
                        "stripes rarely fall in the same cells, so this compares about a third "
                        "of the area and the volumes cover only that third")
    p.add_argument("--no-picture", action="store_true", help="print the volumes only")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.set_defaults(func=run)


_non_negative_mm = number("a height in mm", low=0)


def run(args: argparse.Namespace) -> int:
    from dozervision.laser.heightmap_files import load_npz

    pre, post = load_npz(args.pre), load_npz(args.post)
    try:
        use_filled = not args.measured_only
        vc = volume_change(pre, post, args.threshold, use_filled)
    except GridMismatchError as exc:
        raise UserError(f"{args.pre} and {args.post}: {exc}; grid both scans with the same "
                        "cell size and task space (the rig config's heightmap.cell_size)") from None
    if vc.cells_compared == 0:
        raise UserError(f"{args.pre} and {args.post}: no cell is known in both height maps")

    written: list[Path] = []
    if not args.no_picture:
        from dozervision.laser.heightmap_files import plot_mean_height_along_x, save_difference_png

        out = args.output if args.output is not None else args.post.parent
        title = (f"{args.pre.name} -> {args.post.name}: removed {vc.removed_cm3:.1f} cm^3, "
                 f"added {vc.added_cm3:.1f} cm^3, net {vc.net_cm3:+.1f} cm^3")
        written.append(save_difference_png(pre, post, out / "diff.png", title, use_filled))
        written.append(plot_mean_height_along_x(
            [pre, post], out / "diff_profile.png", labels=[f"pre ({args.pre.name})",
                                                           f"post ({args.post.name})"],
            title="mean height across Y, per X, before and after"))

    if args.json:
        print(json.dumps({
            "pre": str(args.pre), "post": str(args.post),
            "pre_measured_fraction": pre.coverage, "post_measured_fraction": post.coverage,
            "measured_only": bool(args.measured_only),
            "compared_filled_fraction": vc.fraction_compared_filled,
            **vc.as_dict(), "pictures": [str(p) for p in written],
        }, indent=2))
        return 0
    print(f"pre  {args.pre}: {pre.summary()}")
    print(f"post {args.post}: {post.summary()}")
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
    for p in written:
        print(f"wrote {p}")
    return 0
