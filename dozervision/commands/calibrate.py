"""``dozervision calibrate`` and ``dozervision calibrate-floor``."""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dozervision.camera.calibration import (
    CalibrationOptions,
    CalibrationResult,
    calibrate_intrinsics,
)
from dozervision.camera.chessboard import DETECTORS, Detection, detect_chessboard
from dozervision.camera.files import load_camera, save_camera, save_ros_camera_info
from dozervision.camera.floor import calibrate_floor
from dozervision.commands.argtypes import number
from dozervision.errors import UserError
from dozervision.images import check_same_size, expand_images, read_grey

PROGRESS_MIN_IMAGES = 10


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


positive_mm = number("a length in mm", low=0, low_open=True)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate", help="intrinsic calibration from chessboard images",
        description="Calibrate a camera's intrinsics and distortion from chessboard views.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGES", help="image paths or globs")
    p.add_argument("--pattern", type=parse_pattern, required=True,
                   help="inner corners, columns x rows, e.g. 9x6")
    p.add_argument("--square", type=positive_mm, required=True, help="square edge, mm")
    p.add_argument("-o", "--output", type=Path, required=True, help="camera file to write (YAML)")
    p.add_argument("--ros", type=Path, metavar="FILE", help="also write a ROS camera_info YAML")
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
    p.add_argument("--jobs", type=int, default=2, help="parallel detection threads (default 2)")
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
    f.add_argument("--square", type=positive_mm, required=True, help="square edge, mm")
    f.add_argument("-o", "--output", type=Path, required=True, help="camera file to write")
    f.add_argument("--detector", choices=DETECTORS, default="classic")
    f.add_argument("--json", action="store_true", help="print a machine-readable summary")
    f.set_defaults(func=run_calibrate_floor)


def detect_all(
    paths: list[Path], pattern: tuple[int, int], detector: str, jobs: int, quiet: bool
) -> tuple[list[Detection], tuple[int, int]]:
    """Read and detect every image in parallel threads (OpenCV releases the GIL)."""

    def one(path: Path) -> tuple[Detection, tuple[int, int]]:
        grey = read_grey(path)
        return detect_chessboard(grey, pattern, detector), (grey.shape[1], grey.shape[0])

    results: list = [None] * len(paths)
    bar = None
    if len(paths) >= PROGRESS_MIN_IMAGES and not quiet:
        from tqdm import tqdm

        bar = tqdm(total=len(paths), desc="detecting", unit="img", file=sys.stderr, leave=False,
                   disable=None)  # None: only on a terminal
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        futures = [pool.submit(one, p) for p in paths]
        for k, fut in enumerate(futures):
            results[k] = fut.result()
            if bar:
                bar.update(1)
    if bar:
        bar.close()
    sizes = [r[1] for r in results]
    check_same_size(paths, sizes)
    return [r[0] for r in results], sizes[0]


def _no_board_error(pattern: tuple[int, int], n: int) -> UserError:
    return UserError(
        f"no {pattern[0]}x{pattern[1]} chessboard found in any of the {n} image(s): "
        "check that --pattern counts inner corners (squares minus one), columns x rows"
    )


def run_calibrate(args: argparse.Namespace) -> int:
    paths = expand_images(args.images)
    dets, size = detect_all(paths, args.pattern, args.detector, args.jobs, args.json)
    if not any(d.found for d in dets):
        raise _no_board_error(args.pattern, len(paths))
    opts = CalibrationOptions(
        rational=args.rational, fix_k3=args.fix_k3, zero_tangent=args.zero_tangent,
        release_object=args.release_object, reject_outliers=not args.keep_outliers,
    )
    result = calibrate_intrinsics(
        [str(p) for p in paths], dets, args.pattern, args.square, size, opts
    )
    save_camera(result.camera, args.output)
    if args.ros:
        save_ros_camera_info(result.camera, args.ros, name=args.output.stem)
    if args.report:
        from dozervision.camera.report import write_calibration_report

        write_calibration_report(args.report, paths, dets, result, args.pattern)
    if args.json:
        print(json.dumps(calibration_summary(result, args.output), indent=2))
    else:
        print_calibration(result, args.output)
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
    return 0


def calibration_summary(result: CalibrationResult, output: Path) -> dict:
    cam = result.camera
    return {
        "output": str(output),
        "image_size": list(cam.image_size),
        "statistic": "RMS of the 2-D per-point reprojection error, px",
        "rms_px": result.rms_px,
        "leave_one_out_rms_px": result.loo_rms_px,
        "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
        "distortion": [float(v) for v in cam.dist_coeffs],
        "std": result.std_intrinsics,
        "views_used": len(result.used),
        "views": [
            {"file": v.name, "found": v.found, "used": v.used, "rms_px": _num(v.rms_px),
             "loo_rms_px": _num(v.loo_rms_px), "dropped": v.dropped or None,
             "unstable": v.unstable, "subpix_window_px": v.window_px}
            for v in result.views
        ],
        "coverage": result.coverage.tolist(),
        "warnings": list(result.warnings),
    }


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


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


def run_calibrate_floor(args: argparse.Namespace) -> int:
    paths = expand_images(args.images)
    camera = load_camera(args.camera)
    dets, size = detect_all(paths, args.pattern, args.detector, 2, True)
    camera.check_image_size(*size, source=str(paths[0]))
    missing = [str(p) for p, d in zip(paths, dets, strict=True) if not d.found]
    if len(missing) == len(paths):
        raise _no_board_error(args.pattern, len(paths))
    if missing:
        print(f"warning: board not found in {', '.join(missing)}; skipped", file=sys.stderr)
    used = [(p, d) for p, d in zip(paths, dets, strict=True) if d.found]
    res = calibrate_floor(
        camera, [d.corners_px for _, d in used], args.pattern, args.square,
        [str(p) for p, _ in used],
    )
    save_camera(res.camera, args.output)
    mx, sx, my, sy = res.error_mm
    if args.json:
        print(json.dumps({
            "output": str(args.output), "images_used": res.images_used, "rms_px": res.rms_px,
            "world_error_mm": {"mean_abs_dx": mx, "sd_abs_dx": sx, "mean_abs_dy": my,
                               "sd_abs_dy": sy},
            "resolution_mm_per_px": res.resolution_mm_per_px,
            "camera_height_mm": res.camera_height_mm,
            "rotation_matrix": np.asarray(res.camera.rotation).tolist(),
            "translation_vector_mm": np.asarray(res.camera.translation_mm).tolist(),
        }, indent=2))
        return 0
    print(f"floor pose from {res.images_used} image(s); reprojection RMS {res.rms_px:.4f} px")
    print(f"board corners back-projected to Z = 0: |dX| mean {mx:.3f} mm (sd {sx:.3f}), "
          f"|dY| mean {my:.3f} mm (sd {sy:.3f})")
    print(f"floor resolution {res.resolution_mm_per_px:.3f} mm/px; camera "
          f"{res.camera_height_mm:.1f} mm above the floor")
    print(f"wrote {args.output}")
    return 0
