"""``dozervision diff PRE.npz POST.npz`` / ``PASS_DIR...``: the material one bulldozing pass
moved.

The comparison and its pictures are :func:`dozervision.laser.height_diff.diff_height_maps`'s
(a pass directory's: :func:`dozervision.passes.diff_pass`, into its diff/); this prints the
volumes (or their JSON summary).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dozervision.commands.argtypes import number


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "diff", help="volume removed and added between two height maps, and a picture",
        usage="%(prog)s [-h] [-o OUT_DIR] [--threshold MM] [--measured-only] [--align]\n"
              "                        [--no-picture] [--json] PRE.npz POST.npz\n"
              "       %(prog)s [-h] [--threshold MM] [--measured-only] [--align] [--json]\n"
              "                        PASS_DIR [PASS_DIR ...]",
        description="Compare the height maps before and after a pass: volume removed and added "
                    "(cm^3) over the cells known in both (measured, or filled between two "
                    "stripes: see --measured-only), and a picture of the height change. Both "
                    "maps must be on the same grid (no resampling). Given pass directories "
                    "(with pass.json): each pass's pre- and post-pass maps, pictures into its "
                    "diff/, recorded in its pass.json.",
    )
    p.add_argument("maps", nargs="+", type=Path, metavar="MAP_OR_PASS",
                   help="PRE.npz POST.npz: the height maps before and after the pass; or pass "
                        "directories (PASS_DIR, with pass.json)")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT_DIR",
                   help="directory for diff.png and diff_mean_height.png (default: POST's "
                        "directory; a pass's diff/)")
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


def _pass_diffs(args: argparse.Namespace) -> list:
    """``diff PASS_DIR...``: every pass read first, then each diffed into its diff/."""
    from dozervision.errors import UserError
    from dozervision.passes import diff_pass, read_passes

    if args.output is not None:
        raise UserError(f"{args.output}: a pass's pictures go into its diff/; -o is for "
                        "`diff PRE.npz POST.npz`")
    if args.no_picture:
        raise UserError("--no-picture: a pass's diff/ always gets its pictures")
    return [diff_pass(p, threshold_mm=args.threshold, measured_only=args.measured_only,
                      align=args.align)[0] for p in read_passes(args.maps, need=())]


def run(args: argparse.Namespace) -> int:
    from dozervision.errors import UserError
    from dozervision.laser.height_diff import diff_height_maps
    from dozervision.passes import is_pass_dir

    if any(is_pass_dir(m) for m in args.maps):
        diffs = _pass_diffs(args)
    elif len(args.maps) != 2:
        raise UserError(f"{len(args.maps)} height map(s) given: give PRE.npz POST.npz, or pass "
                        "directories")
    else:
        diffs = [diff_height_maps(args.maps[0], args.maps[1], threshold_mm=args.threshold,
                                  measured_only=args.measured_only, picture_dir=args.output,
                                  pictures=not args.no_picture, align=args.align)]
    if args.json:
        docs = [d.as_dict() for d in diffs]
        print(json.dumps(docs[0] if len(docs) == 1 else docs, indent=2))
        return 0
    for d in diffs:
        _print(d, args.measured_only)
    return 0


def _print(d, measured_only: bool) -> None:
    """The lines of one difference: the maps, the alignment, the cells, the volumes."""
    vc = d.change
    print(f"pre  {d.pre_path}: {d.pre.summary()}")
    print(f"post {d.post_path}: {d.post.summary()}")
    a = d.alignment
    if a is not None:
        print(f"aligned post on {a.floor_cells} bare-floor cells: lifted {a.lift_mm:+.2f} mm, "
              f"tilted {a.tilt_deg:.3f} deg; its post - pre {a.before_rms_mm:.2f} mm RMS before, "
              f"{a.after_rms_mm:.2f} mm after")
    both = "measured in both" if measured_only else "known in both"
    filled = ("" if measured_only else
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
