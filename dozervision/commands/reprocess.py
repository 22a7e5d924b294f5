"""``dozervision reprocess SCAN_DIR...`` / ``PASS_DIR...``: height maps of recorded scans, or
whole passes (both scans, then the difference and the variables), offline.

The engine, its outputs and its rules are :mod:`dozervision.laser.scan_pipeline`'s, a pass's
:func:`dozervision.passes.redo_passes`'; this shows their events: one summary line per scan
and per pass, warnings on stderr, a progress bar on a terminal.
"""

from __future__ import annotations

import argparse
import os
import sys
from contextlib import closing
from pathlib import Path

from dozervision.commands.argtypes import positive_int
from dozervision.laser import ESTIMATOR_NAMES
from dozervision.laser.laser_files import DEFAULT_LASER_FILE

PROGRESS_MIN_FRAMES = 10  # fewer frames: no progress bar


def _default_jobs() -> int:
    return max(1, os.cpu_count() or 2)




def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reprocess", help="height maps of recorded scan directories, or whole pass "
                          "directories (offline)",
        description="Extract, triangulate and grid every frame of each scan directory: "
                    "heightmap.npz, heightmap.png, mean_height.png, cloud.ply and "
                    "reprocess.json in OUT/<scan name>/ (default: the scan directory), written "
                    "together or not at all. Scans already processed with the same inputs (the "
                    "frame images present, the manifest, camera, laser and rig files, the "
                    "options) are skipped unless --force; a scan another reprocess is working "
                    "on is refused. Given pass directories (with pass.json), both scans of "
                    "each pass, then its difference (diff/) and variables (aux.csv, aux.png) "
                    "again where its maps changed; scan and pass directories are not mixed.",
    )
    p.add_argument("scans", nargs="+", type=Path, metavar="DIR",
                   help="scan directories, or pass directories")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="write into OUT/<scan name>/, or OUT/<pass name>/ for a pass (default: "
                        "into each scan or pass directory)")
    p.add_argument("--camera", type=Path, default=None, metavar="FILE",
                   help="scan camera file with a floor pose (default: the manifest's camera, "
                        "relative to the scan directory)")
    p.add_argument("--laser", type=Path, default=None, metavar="FILE",
                   help=f"laser geometry from `dozervision calibrate-laser` (default: "
                        f"{DEFAULT_LASER_FILE} if it exists)")
    p.add_argument("--rig", type=Path, default=None, metavar="FILE",
                   help="rig configuration: grid, stripe threshold (default: packaged)")
    p.add_argument("--jobs", type=positive_int, default=_default_jobs(), metavar="N",
                   help=f"worker processes over frames and scans (default: the CPU count, "
                        f"{_default_jobs()} here)")
    p.add_argument("--force", action="store_true", help="reprocess scans already done")
    p.add_argument("--no-laser-off", action="store_true",
                   help="estimate the background of each frame instead of subtracting the "
                        "laser-off image (for scans without one)")
    p.add_argument("--estimator", choices=ESTIMATOR_NAMES, default=None,
                   help="stripe centre estimator (default: the rig's "
                        f"laser.stripe_estimator, {ESTIMATOR_NAMES[0]} in the packaged rig)")
    p.add_argument("--measured-only", action="store_true",
                   help="keep only measured cells: do not interpolate (flagged filled) across "
                        "the gaps between neighbouring stripes (rig heightmap.bridge_gaps)")
    p.add_argument("--no-ply", action="store_true", help="do not write cloud.ply")
    p.add_argument("--remove-outliers", action="store_true",
                   help="drop the points statistical outlier removal (open3d, 20 neighbours, "
                        "2 standard deviations) rejects before gridding: isolated points off "
                        "edges; no help on the stone pile, so off by default")
    p.add_argument("--quiet", action="store_true", help="no progress bar, summary lines only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dozervision import passes
    from dozervision.laser import scan_pipeline as sp

    kind = passes.split_inputs(args.scans)
    options = sp.ReprocessOptions(
        output=args.output, camera=args.camera, laser=args.laser, rig=args.rig,
        jobs=args.jobs, force=args.force, no_laser_off=args.no_laser_off,
        estimator=args.estimator, measured_only=args.measured_only, ply=not args.no_ply,
        remove_outliers=args.remove_outliers)
    bar = None
    events = (passes.redo_passes(args.scans, options) if kind == "pass"
              else sp.reprocess_scans(args.scans, options))
    try:
        with closing(events):
            for ev in events:
                if isinstance(ev, passes.DerivedDone):
                    print(_pass_line(ev))
                elif isinstance(ev, sp.Notice):
                    print(ev.text, file=sys.stderr if ev.warning else sys.stdout)
                elif isinstance(ev, sp.FramesQueued):
                    bar = _progress_bar(ev.total, args.quiet)
                elif isinstance(ev, sp.FramesDone) and bar is not None:
                    bar.update(ev.count)
                elif isinstance(ev, sp.ScanExtracted) and bar is not None:
                    bar.clear()
                elif isinstance(ev, sp.ScanDone):
                    if bar is not None:
                        bar.write(ev.line, file=sys.stdout)
                    else:
                        print(ev.line)
    finally:
        if bar is not None:
            bar.close()
    return 0


def _pass_line(ev) -> str:
    """One line per pass: its difference and variables again, or up to date."""
    if ev.diff is None:
        return f"{ev.directory}: diff and aux up to date, skipped"
    vc, s = ev.diff.change, ev.aux
    return (f"{ev.directory}: diff removed {vc.removed_cm3:.2f} cm^3, added {vc.added_cm3:.2f} "
            f"cm^3 over {vc.cells_compared} cells -> {ev.diff.pictures[0].parent}; aux "
            f"{s.rows} rows, {s.found} with a pose -> {s.output}")


def _progress_bar(total_frames: int, quiet: bool):
    """A progress bar over the frames on a terminal's stderr, or None."""
    if quiet or total_frames < PROGRESS_MIN_FRAMES or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=total_frames, desc="reprocessing", unit="frame", file=sys.stderr,
                leave=False, disable=None)  # None: only on a terminal
