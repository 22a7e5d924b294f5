"""Calibration runs over image files: read, detect the board in parallel, calibrate, write.

These are the engines of ``dozervision calibrate`` and ``dozervision calibrate-floor``: image
paths or globs in, camera files out, and the result (plus a JSON-ready summary) for the
command to print. Every error a user can cause is a one-line :class:`UserError`.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from dozervision.camera.calibration import (
    CalibrationOptions,
    CalibrationResult,
    calibrate_intrinsics,
)
from dozervision.camera.chessboard import Detection, detect_chessboard
from dozervision.camera.files import load_camera, save_camera, save_ros_camera_info
from dozervision.camera.floor import FloorResult, calibrate_floor
from dozervision.errors import UserError
from dozervision.images import check_same_size, expand_images, read_grey

PROGRESS_MIN_IMAGES = 10  # a progress bar (on a terminal) from this many images on


def detect_views(
    paths: list[Path], pattern: tuple[int, int], detector: str = "classic", jobs: int = 2,
    progress: bool = False,
) -> tuple[list[Detection], tuple[int, int]]:
    """Read every image and find its ``pattern`` (cols, rows) board, in ``jobs`` threads.

    OpenCV releases the GIL, so the threads run in parallel. ``progress`` shows a bar on
    stderr (only on a terminal, and only for PROGRESS_MIN_IMAGES images or more). Returns one
    :class:`Detection` per path, in order, and the common image size (width, height) px; an
    unreadable image or one of another size is a :class:`UserError` naming it.
    """

    def one(path: Path) -> tuple[Detection, tuple[int, int]]:
        grey = read_grey(path)
        return detect_chessboard(grey, pattern, detector), (grey.shape[1], grey.shape[0])

    results: list = [None] * len(paths)
    bar = None
    if len(paths) >= PROGRESS_MIN_IMAGES and progress:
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


def calibrate_images(
    images: Iterable[str],
    pattern: tuple[int, int],
    square_mm: float,
    output: str | os.PathLike,
    *,
    options: CalibrationOptions | None = None,
    detector: str = "classic",
    ros: str | os.PathLike | None = None,
    report: str | os.PathLike | None = None,
    jobs: int = 2,
    progress: bool = False,
) -> CalibrationResult:
    """Intrinsic calibration of the chessboard images ``images`` (paths or globs).

    Detects the board (:func:`detect_views`), calibrates (:func:`calibrate_intrinsics` with
    ``options``) and writes the camera file ``output`` (OpenCV YAML), with ``ros`` also a ROS
    camera_info file, with ``report`` a directory of annotated corner images and a summary
    figure. ``pattern`` counts inner corners (cols, rows); ``square_mm`` is the square edge.
    """
    paths = expand_images(images)
    dets, size = detect_views(paths, pattern, detector, jobs, progress)
    if not any(d.found for d in dets):
        raise _no_board_error(pattern, len(paths))
    result = calibrate_intrinsics([str(p) for p in paths], dets, pattern, square_mm, size,
                                  options)
    output = Path(output)
    save_camera(result.camera, output)
    if ros:
        save_ros_camera_info(result.camera, ros, name=output.stem)
    if report:
        from dozervision.camera.report import write_calibration_report

        write_calibration_report(Path(report), paths, dets, result, pattern)
    return result


def calibrate_floor_images(
    images: Iterable[str],
    camera_file: str | os.PathLike,
    pattern: tuple[int, int],
    square_mm: float,
    output: str | os.PathLike,
    *,
    detector: str = "classic",
    warn: Callable[[str], None] | None = None,
) -> FloorResult:
    """The floor pose from images of one chessboard lying on the floor, added to a camera file.

    Reads the calibrated camera ``camera_file``, detects the board in every image (which must
    have the camera's image size), averages the images in which it was found (the others are
    reported to ``warn``, one message, when it is given), solves the pose
    (:func:`calibrate_floor`) and writes the camera with its floor pose to ``output``.
    """
    paths = expand_images(images)
    camera = load_camera(camera_file)
    dets, size = detect_views(paths, pattern, detector)
    camera.check_image_size(*size, source=str(paths[0]))
    missing = [str(p) for p, d in zip(paths, dets, strict=True) if not d.found]
    if len(missing) == len(paths):
        raise _no_board_error(pattern, len(paths))
    if missing and warn is not None:
        warn(f"board not found in {', '.join(missing)}; skipped")
    used = [(p, d) for p, d in zip(paths, dets, strict=True) if d.found]
    res = calibrate_floor(
        camera, [d.corners_px for _, d in used], pattern, square_mm, [str(p) for p, _ in used],
    )
    save_camera(res.camera, output)
    return res


def _num(v: float) -> float | None:
    return None if not np.isfinite(v) else float(v)


def calibration_summary(result: CalibrationResult, output: str | os.PathLike) -> dict:
    """A JSON-ready summary of an intrinsic calibration written to ``output`` (errors in px)."""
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


def floor_summary(res: FloorResult, output: str | os.PathLike) -> dict:
    """A JSON-ready summary of a floor calibration written to ``output`` (mm, px)."""
    mx, sx, my, sy = res.error_mm
    return {
        "output": str(output), "images_used": res.images_used, "rms_px": res.rms_px,
        "world_error_mm": {"mean_abs_dx": mx, "sd_abs_dx": sx, "mean_abs_dy": my,
                           "sd_abs_dy": sy},
        "resolution_mm_per_px": res.resolution_mm_per_px,
        "camera_height_mm": res.camera_height_mm,
        "rotation_matrix": np.asarray(res.camera.rotation).tolist(),
        "translation_vector_mm": np.asarray(res.camera.translation_mm).tolist(),
    }
