"""Calibration runs over image files: read, detect the board in parallel, calibrate, write.

These are the engines of ``dozervision calibrate`` and ``dozervision calibrate-floor``: image
paths or globs in, camera files out, and the result (plus a JSON-ready summary) for the
command to print. Every error a user can cause is a one-line :class:`UserError`.

Outputs (docs/errors.md): every output is checked before the first image is read (a camera
file is a ``.yaml``/``.yml`` file; an existing one must be a camera file; none may be an
input), and all of a run's files (camera file, ROS file, report pictures) are staged under
temporary names and renamed into place together once every one is written: a failure or an
interruption leaves the old files as they were.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dozervision.camera.calibration import (
    CalibrationOptions,
    CalibrationResult,
    calibrate_intrinsics,
)
from dozervision.camera.chessboard import Detection, detect_chessboard
from dozervision.camera.files import (
    DEFAULT_PLACEMENT,
    BoardPlacement,
    camera_file_check,
    load_camera,
    ros_camera_info_text,
    write_camera_yaml,
)
from dozervision.camera.floor import FloorResult, calibrate_floor, floor_pose_warnings
from dozervision.camera.model import CameraModel
from dozervision.errors import UserError
from dozervision.images import check_same_size, expand_images, read_grey
from dozervision.outputs import OutputSet, check_outputs, check_parent, interrupts_held

if TYPE_CHECKING:
    from dozervision.config import RigConfig

PROGRESS_MIN_IMAGES = 10  # a progress bar (on a terminal) from this many images on
CAMERA_SUFFIXES = (".yaml", ".yml")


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
    pool = ThreadPoolExecutor(max_workers=max(1, jobs))
    try:
        futures = [pool.submit(one, p) for p in paths]
        for k, fut in enumerate(futures):
            results[k] = fut.result()
            if bar:
                bar.update(1)
    finally:
        # on an error or Ctrl-C the images not yet started are not read: only those being
        # detected are waited for
        pool.shutdown(wait=True, cancel_futures=True)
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


def check_camera_output(path: Path, inputs: Iterable[Path] = (), option: str = "-o") -> None:
    """Refuse, before any work, a camera file ``path`` that cannot or must not be written: not
    a ``.yaml``/``.yml`` name (``-o views/*.png`` with the name forgotten makes the first image
    the output), a directory, a device, a missing or read-only directory, one of ``inputs``,
    or an existing file that is not a camera file (it would be lost)."""
    check_outputs([path], inputs)
    if path.suffix.lower() not in CAMERA_SUFFIXES:
        raise UserError(f"{path}: {option} names the camera file to write, a .yaml or .yml file"
                        " (did a glob expand into the option?)")
    if path.exists():
        try:
            load_camera(path)
        except UserError:
            raise UserError(f"{path}: exists and is not a camera file; refusing to replace it"
                            f" ({option} names the camera file to write)") from None


def check_report_dir(report: Path, paths: list[Path], outputs: list[Path]) -> list[Path]:
    """Refuse, before any work, a ``--report`` directory that cannot be written (a file, a
    missing or read-only parent, report names that clash or replace an input). Returns the
    outputs to check together with the run's others."""
    from dozervision.camera.report import report_names

    names = report_names(paths)
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise UserError(f"{report}: two views would both write {dup} (views of one name in "
                        "different directories)")
    if report.exists() and not report.is_dir():
        raise UserError(f"{report}: --report names a directory; this is a file")
    if not report.exists():
        check_parent(report)
        return outputs
    if not os.access(report, os.W_OK | os.X_OK):
        raise UserError(f"{report}: the directory is not writable")
    return outputs + [report / n for n in names]


class StagedFiles:
    """Files in one or more directories committed together: each is staged (written under a
    temporary name beside its target and fsynced, :class:`~dozervision.outputs.OutputSet`)
    and only when every one is staged are they renamed into place, ``last`` at the very end.
    On an exception nothing new is in place, the temporaries are removed, and a directory
    made for the files is removed again if it stayed empty."""

    def __init__(self, last: Path | None = None) -> None:
        self._sets: dict[Path, OutputSet] = {}
        self._made: list[Path] = []
        self._last = last

    def __enter__(self) -> StagedFiles:
        return self

    def _set(self, path: Path) -> OutputSet:
        directory = path.parent if str(path.parent) else Path(".")
        if directory not in self._sets:
            if not directory.exists():
                try:
                    directory.mkdir()
                except OSError as exc:
                    raise UserError(f"{directory}: cannot create the directory "
                                    f"({exc.strerror})") from None
                self._made.append(directory)
            last = self._last
            self._sets[directory] = OutputSet(
                directory, last=last.name if last is not None and last.parent == path.parent
                else None)
        return self._sets[directory]

    def write_bytes(self, path: Path, data: bytes) -> None:
        self._set(path).write_bytes(path.name, data)

    def write_with(self, path: Path, writer: Callable[[Path], object],
                   check: Callable[[Path], None] | None = None) -> None:
        self._set(path).write_with(path.name, writer, check=check)

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                last_dir = self._last.parent if self._last is not None else None
                with interrupts_held():  # the directories' sets renamed whole, together
                    for directory in sorted(self._sets, key=lambda d: d == last_dir):
                        self._sets[directory].commit()
                return
            except BaseException:
                self._discard()
                raise
        self._discard()

    def _discard(self) -> None:
        for files in self._sets.values():
            files.discard()
        for directory in reversed(self._made):
            with contextlib.suppress(OSError):
                directory.rmdir()  # only if it stayed empty


def _stage_camera(files: StagedFiles, camera: CameraModel, path: Path,
                  placement: BoardPlacement | None = None) -> None:
    files.write_with(path, lambda tmp: write_camera_yaml(camera, tmp, placement),
                     check=camera_file_check(camera, path))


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

    Checks every output first (:func:`check_camera_output`, :func:`check_report_dir`), detects
    the board (:func:`detect_views`), calibrates (:func:`calibrate_intrinsics` with
    ``options``) and writes the camera file ``output`` (OpenCV YAML), with ``ros`` also a ROS
    camera_info file, with ``report`` a directory of annotated corner images and a summary
    figure, all committed together (:class:`StagedFiles`). ``pattern`` counts inner corners
    (cols, rows); ``square_mm`` is the square edge.
    """
    paths = expand_images(images)
    output = Path(output)
    ros_path = Path(ros) if ros else None
    report_dir = Path(report) if report else None
    check_camera_output(output, paths)
    if ros_path is not None:
        check_camera_output(ros_path, paths, option="--ros")
    outputs = [output] + ([ros_path] if ros_path is not None else [])
    if report_dir is not None:
        outputs = check_report_dir(report_dir, paths, outputs)
    check_outputs(outputs, paths)
    dets, size = detect_views(paths, pattern, detector, jobs, progress)
    if not any(d.found for d in dets):
        raise _no_board_error(pattern, len(paths))
    result = calibrate_intrinsics([str(p) for p in paths], dets, pattern, square_mm, size,
                                  options)
    with StagedFiles(last=output) as files:
        if report_dir is not None:
            from dozervision.camera.report import calibration_report

            for name, data in calibration_report(paths, dets, result, pattern):
                files.write_bytes(report_dir / name, data)
        if ros_path is not None:
            text = ros_camera_info_text(result.camera, ros_path, name=output.stem)
            files.write_bytes(ros_path, text.encode("utf-8"))
        _stage_camera(files, result.camera, output)
    return result


def rig_camera_height(camera: CameraModel, rig: RigConfig) -> float | None:
    """The rig file's nominal height of ``camera`` above the floor, mm: the tracking camera's
    ``height_above_floor`` when the camera has the tracking camera's image size (and not the
    scan camera's); None when the rig file gives none for it."""
    tc, sc = rig.tracking_camera, rig.scan_camera
    size = tuple(camera.image_size)
    if size == (tc.image_width_px, tc.image_height_px) and size != (
            sc.image_width_px, sc.image_height_px):
        return tc.height_above_floor_mm
    return None


def calibrate_floor_images(
    images: Iterable[str],
    camera_file: str | os.PathLike,
    pattern: tuple[int, int],
    square_mm: float,
    output: str | os.PathLike,
    *,
    detector: str = "classic",
    warn: Callable[[str], None] | None = None,
    rig: RigConfig | None = None,
    placement: str = DEFAULT_PLACEMENT,
) -> FloorResult:
    """The floor pose from images of one chessboard lying on the floor, added to a camera file.

    ``placement``: the name of where the board lay, recorded in the file with the pattern and
    square (:class:`~dozervision.camera.files.BoardPlacement`): the floor poses of the scan
    and the tracking camera must share one placement to share one world frame.

    Checks the output first (it may be ``camera_file`` itself: it is replaced only once the
    new file is written whole), reads the calibrated camera ``camera_file``, detects the board
    in every image (which must have the camera's image size), averages the images in which
    it was found (the others are reported to ``warn``, one message, when it is given), solves
    the pose (:func:`calibrate_floor`), checks it against ``rig`` (None: the packaged rig
    file; :func:`floor_pose_warnings`, in the result's ``warnings``) and writes the camera
    with its floor pose to ``output``.
    """
    from dozervision.config import default_rig

    paths = expand_images(images)
    output = Path(output)
    check_camera_output(output, paths)
    camera = load_camera(camera_file, missing_hint="give the calibrated camera with --camera")
    rig = rig or default_rig()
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
    task = (0.0, rig.task_space.scanned_length_mm, -rig.task_space.width_mm, 0.0)
    checks = floor_pose_warnings(res, camera.info.rms_px,
                                 expected_height_mm=rig_camera_height(camera, rig),
                                 task_space_mm=task)
    res = replace(res, warnings=tuple(checks))
    with StagedFiles() as files:
        _stage_camera(files, res.camera, output,
                      BoardPlacement(placement, tuple(pattern), float(square_mm)))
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
        "warnings": list(res.warnings),
    }
