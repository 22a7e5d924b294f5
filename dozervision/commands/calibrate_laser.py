"""``dozervision calibrate-laser``: fit the laser model of the scan rig from scans, print mm.

Without ``--known-height`` the scans are of the bare floor (exact model); with it they are of
objects of those heights, and ``--floor`` adds bare-floor scans. The engine, its checks and
its files are :mod:`dozervision.laser.calibration_run`'s; a fit that fails its checks exits 2
after printing its residuals, the file not written unless ``--force``. The output is checked
before any scan is read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dozervision.commands.argtypes import number
from dozervision.laser.calibration_run import DEFAULT_MAX_RESIDUAL_MM, MODELS
from dozervision.laser.laser_files import DEFAULT_LASER_FILE


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-laser", help="fit the scan laser's geometry (or the reference model) to scans",
        description="Fit the laser model from scans and print the residuals in mm. Without "
                    "--known-height the scans are of the bare floor; with it they are of objects "
                    "of those heights (the floor visible around them), and --floor adds "
                    "bare-floor scans (exact model).",
    )
    p.add_argument("scans", nargs="+", type=Path, metavar="SCAN_DIR",
                   help="scan directories: bare floor, or objects of --known-height heights")
    p.add_argument("--camera", type=Path, default=None,
                   help="scan camera file with a floor pose (default: the scans' manifest "
                        "camera, else the rig config's scan_camera.calibration)")
    p.add_argument("--known-height", type=_height, action="extend", nargs="+", default=[],
                   metavar="MM", dest="known_heights",
                   help="heights of the known objects' tops above the floor, mm (one or more; "
                        "repeatable)")
    p.add_argument("--floor", type=Path, action="extend", nargs="+", default=[],
                   metavar="SCAN_DIR",
                   help="additional bare-floor scans (one or more; repeatable; exact model)")
    p.add_argument("--model", choices=MODELS, default="exact",
                   help="exact: laser planes from the stepper geometry (default); reference: "
                        "the reference rig's model (A.24-A.30), needs --known-height")
    p.add_argument("--rig", type=Path, default=None, help="rig configuration (default: packaged)")
    p.add_argument("-o", "--output", type=Path, default=DEFAULT_LASER_FILE,
                   help=f"calibration file to write (default {DEFAULT_LASER_FILE})")
    p.add_argument("--start", type=Path, default=None, metavar="LASER_FILE",
                   help="exact model: start from this laser calibration (default: the rig's "
                        "nominal geometry)")
    p.add_argument("--fit-known", action=argparse.BooleanOptionalAction, default=True,
                   help="exact model: fit the known-height scans together with the --floor "
                        "scans (default), or only check the floor fit on them (--no-fit-known)")
    p.add_argument("--fit-deg-per-microstep", action="store_true",
                   help="exact model: also fit the angle per microstep (needs known heights "
                        "to be well conditioned)")
    p.add_argument("--f-degree", type=_degree, default=2, metavar="N",
                   help="reference model: degree of f(p) (1: the thesis's linear f; default 2)")
    p.add_argument("--max-residual", type=_max_res, default=DEFAULT_MAX_RESIDUAL_MM,
                   metavar="MM",
                   help="fail when a mean absolute residual exceeds this, mm (default "
                        f"{DEFAULT_MAX_RESIDUAL_MM:g})")
    p.add_argument("--force", action="store_true",
                   help="write the output file even when the fit fails the checks")
    p.add_argument("--no-laser-off", action="store_true",
                   help="estimate the background of each frame instead of subtracting the "
                        "laser-off image (for scans without one)")
    p.set_defaults(func=run)


_height = number("a height in mm", low=0, low_open=True)
_degree = number("a polynomial degree", integer=True, low=1, high=4)
_max_res = number("a residual in mm", low=0, low_open=True)


def run(args: argparse.Namespace) -> int:
    from dozervision.laser.calibration_run import LaserCalibrationRequest, calibrate_from_scans

    request = LaserCalibrationRequest(
        scans=tuple(args.scans), known_heights_mm=tuple(args.known_heights),
        floor_scans=tuple(args.floor), model=args.model, camera=args.camera, rig=args.rig,
        output=args.output, start=args.start, fit_known=args.fit_known,
        fit_deg_per_microstep=args.fit_deg_per_microstep, f_degree=args.f_degree,
        max_residual_mm=args.max_residual, force=args.force, no_laser_off=args.no_laser_off)
    for line in calibrate_from_scans(request):
        print(line)
    return 0
