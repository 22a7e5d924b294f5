"""``dozervision calibrate`` and ``dozervision calibrate-floor``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dozervision.camera.calibration import CalibrationOptions, CalibrationResult
from dozervision.camera.calibration_run import (
    calibrate_floor_images,
    calibrate_images,
    calibration_summary,
    floor_summary,
)
from dozervision.camera.chessboard import DETECTORS
from dozervision.commands.argtypes import number


def parse_pattern(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners, columns x rows."""
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"pattern must look like 9x6 (inner corners, columns x rows), got '{text}'"
        ) from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"pattern needs at least 2x2 inner corners, got '{text}'")
    return cols, rows


#: a board's square edge, mm: beyond these bounds the calibration's numbers lose precision
#: (at 1e-20 mm OpenCV fails; at 1e4 mm its standard deviations are already wrong)
SQUARE_MM = (0.01, 2000.0)
square_mm = number("a square edge in mm", low=SQUARE_MM[0], high=SQUARE_MM[1])
jobs_count = number("a whole number of threads", integer=True, low=1, high=256)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="intrinsic calibration from chessboard images",
        description="Calibrate a camera's intrinsics and distortion from chessboard views.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGES", help="image paths or globs")
    p.add_argument("--pattern", type=parse_pattern, required=True,
                   help="inner corners, columns x rows, e.g. 9x6")
    p.add_argument("--square", type=square_mm, required=True,
                   help=f"square edge, mm ({SQUARE_MM[0]:g} to {SQUARE_MM[1]:g})")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="camera file to write (.yaml or .yml)")
    p.add_argument("--ros", type=Path, metavar="FILE",
                   help="also write a ROS camera_info YAML (.yaml or .yml)")
    p.add_argument("--detector", choices=DETECTORS, default="classic",
                   help="classic: findChessboardCorners + adaptive cornerSubPix (default); "
                        "sb: findChessboardCornersSB")
    p.add_argument("--rational", action="store_true", help="rational distortion model (k4-k6)")
    p.add_argument("--fix-k3", action="store_true", help="keep k3 = 0")
    p.add_argument("--zero-tangent", action="store_true", help="keep p1 = p2 = 0")
    p.add_argument("--release-object", action="store_true",
                   help="refine the board points too (calibrateCameraRO), for boards not flat")
    p.add_argument("--keep-outliers", action="store_true", help="do not drop outlier views")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write annotated corner images and a summary figure here")
    p.add_argument("--jobs", type=jobs_count, default=2,
                   help="parallel detection threads, 1 or more (default 2)")
    p.set_defaults(func=run_calibrate)

    f = sub.add_parser(
        "calibrate-floor", help="floor pose from a chessboard lying on the floor",
        description="Add the floor pose (world -> camera) to a calibrated camera file.",
    )
    f.add_argument("images", nargs="+", metavar="IMAGE",
                   help="image(s) of the board on the floor, same place; averaged")
    f.add_argument("--camera", type=Path, required=True, help="calibrated camera file")
    f.add_argument("--pattern", type=parse_pattern, required=True,
                   help="inner corners, columns x rows, e.g. 7x5")
    f.add_argument("--square", type=square_mm, required=True,
                   help=f"square edge, mm ({SQUARE_MM[0]:g} to {SQUARE_MM[1]:g})")
    f.add_argument("-o", "--output", type=Path, required=True,
                   help="camera file to write (.yaml or .yml; the --camera file is fine)")
    f.add_argument("--rig", type=Path, default=None,
                   help="rig configuration the floor pose is checked against (default: "
                        "packaged)")
    f.add_argument("--placement", default="unnamed", metavar="NAME",
                   help="a name for where the board lies (e.g. lab-2026-12-17), recorded with "
                        "the pattern and square: the scan and tracking cameras share one world "
                        "frame only if calibrated with the board in one placement (default: "
                        "unnamed)")
    f.add_argument("--detector", choices=DETECTORS, default="classic")
    f.add_argument("--json", action="store_true", help="print a machine-readable summary")
    f.set_defaults(func=run_calibrate_floor)


def run_calibrate(args: argparse.Namespace) -> int:
    opts = CalibrationOptions(
        rational=args.rational, fix_k3=args.fix_k3, zero_tangent=args.zero_tangent,
        release_object=args.release_object, reject_outliers=not args.keep_outliers,
    )
    result = calibrate_images(
        args.images, args.pattern, args.square, args.output, options=opts,
        detector=args.detector, ros=args.ros, report=args.report, jobs=args.jobs,
        progress=not args.json,
    )
    if args.json:
        print(json.dumps(calibration_summary(result, args.output), indent=2))
    else:
        print_calibration(result, args.output)
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
    return 0


def print_calibration(result: CalibrationResult, output: Path) -> None:
    cam, std = result.camera, result.std_intrinsics
    print("errors are RMS of the 2-D per-point reprojection error, px")
    print(f"{'view':<40} {'found':>5} {'rms':>7} {'held-out':>8} {'window':>6}  note")
    for v in result.views:
        name = v.name if len(v.name) <= 40 else "..." + v.name[-37:]
        rms = f"{v.rms_px:7.3f}" if np.isfinite(v.rms_px) else "      -"
        loo = f"{v.loo_rms_px:8.3f}" if np.isfinite(v.loo_rms_px) else "       -"
        note = v.dropped + (" unstable corners" if v.unstable else "")
        print(f"{name:<40} {'yes' if v.found else 'no':>5} {rms} {loo} {v.window_px:>6}  {note}")
    skipped = [v.name for v in result.views if not v.found]
    if skipped:
        print(f"board not found in {len(skipped)} view(s), skipped: {', '.join(skipped)}")
    print(f"views used {len(result.used)} of {len(result.views)}; RMS {result.rms_px:.4f} px; "
          f"leave-one-view-out RMS {result.loo_rms_px:.4f} px")
    print(f"fx {cam.fx:.3f} +- {std['fx']:.3f}  fy {cam.fy:.3f} +- {std['fy']:.3f}  "
          f"cx {cam.cx:.3f} +- {std['cx']:.3f}  cy {cam.cy:.3f} +- {std['cy']:.3f}  (px, 1 sd)")
    names = list(std)[4:]
    print("distortion " + "  ".join(
        f"{n} {v:.5g} +- {std[n]:.2g}" for n, v in zip(names, cam.dist_coeffs, strict=False)))
    gr = result.coverage
    print(f"coverage ({gr.shape[1]}x{gr.shape[0]} grid, corners per cell):")
    for row in gr:
        print("  " + " ".join(f"{c:5d}" for c in row))
    print(f"wrote {output}")


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def run_calibrate_floor(args: argparse.Namespace) -> int:
    from dozervision.config import load_rig

    res = calibrate_floor_images(args.images, args.camera, args.pattern, args.square,
                                 args.output, detector=args.detector, warn=_warn,
                                 rig=load_rig(args.rig), placement=args.placement)
    if args.json:
        print(json.dumps(floor_summary(res, args.output), indent=2))
        return 0
    mx, sx, my, sy = res.error_mm
    print(f"floor pose from {res.images_used} image(s); reprojection RMS {res.rms_px:.4f} px")
    print(f"board corners back-projected to Z = 0: |dX| mean {mx:.3f} mm (sd {sx:.3f}), "
          f"|dY| mean {my:.3f} mm (sd {sy:.3f})")
    print(f"floor resolution {res.resolution_mm_per_px:.3f} mm/px; camera "
          f"{res.camera_height_mm:.1f} mm above the floor")
    print(f"wrote {args.output}")
    for w in res.warnings:
        _warn(w)
    return 0
