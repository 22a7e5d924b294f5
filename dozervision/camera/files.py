"""Camera files: OpenCV FileStorage YAML (the project's format), ROS ``camera_info`` YAML, and
the JSON entry of a camera inside another JSON document.

The OpenCV file uses the keys OpenCV's own calibration sample writes (``image_width``,
``image_height``, ``camera_matrix``, ``distortion_coefficients``, ``avg_reprojection_error``)
plus the floor pose (``rotation_matrix``, ``translation_vector`` in mm, world -> camera) and
the calibration's provenance. See docs/calibration.md.

The JSON entry (:func:`camera_to_json`, :func:`camera_from_json`) is the camera model alone,
without the calibration's provenance, as plain JSON values: ``image_size`` [width, height] px,
``camera_matrix`` 3x3 px (rows), ``dist_coeffs`` (OpenCV order, 4-14 values) and, when the
floor pose is known, ``rotation`` 3x3 and ``translation_mm`` 3 (world -> camera,
``p_cam = R p_world + t``). The synthetic data sets keep their true cameras in this form in
their ``truth.json``, and key their caches on it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.model import CalibrationInfo, CameraModel
from dozervision.errors import UserError, full_disk_note
from dozervision.native import captured
from dozervision.outputs import write_text, write_with

#: the board placement name ``calibrate-floor`` records when none is given
DEFAULT_PLACEMENT = "unnamed"


@dataclass(frozen=True)
class BoardPlacement:
    """Where the floor board lay when a floor pose was taken: the name the user gave at
    ``calibrate-floor`` (``--placement``), the board's inner corners (columns, rows) and its
    square (mm). Two floor poses are in one world frame only if they come from one placement
    (the same name, pattern and square)."""

    name: str
    pattern: tuple[int, int]
    square_mm: float

    def describe(self) -> str:
        """E.g. ``'lab-1' (7x5, 30 mm squares)``."""
        return f"'{self.name}' ({self.pattern[0]}x{self.pattern[1]}, {self.square_mm:g} mm squares)"


def placement_warning(a: BoardPlacement | None, a_file: str, b: BoardPlacement | None,
                      b_file: str) -> str | None:
    """One line when two files' floor poses come from different board placements (None when
    they agree or either file records none)."""
    if a is None or b is None or a == b:
        return None
    return (f"{a_file} has the floor board placement {a.describe()} but {b_file} has "
            f"{b.describe()}: the two are not in one world frame unless the board lay in the "
            "same place")


def read_placement(path: str | os.PathLike) -> BoardPlacement | None:
    """The board placement an OpenCV camera file records (``floor_placement``,
    ``floor_board_width``, ``floor_board_height``, ``floor_square_size``); None for a file
    without one (older files, ROS files, a file that cannot be read)."""
    path = Path(path)
    try:
        if _is_ros_text(path.read_text(errors="replace")):
            return None
        with captured():
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (OSError, cv2.error):
        return None
    try:
        if not fs.isOpened() or fs.getNode("floor_placement").empty():
            return None
        name = fs.getNode("floor_placement").string()
        w, h = fs.getNode("floor_board_width"), fs.getNode("floor_board_height")
        sq = fs.getNode("floor_square_size")
        pattern = (int(w.real()), int(h.real())) if not (w.empty() or h.empty()) else (0, 0)
        return BoardPlacement(name, pattern, float(sq.real()) if not sq.empty() else float("nan"))
    finally:
        with captured():
            fs.release()


INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
                   "s1", "s2", "s3", "s4", "tx", "ty")


def camera_to_json(cam: CameraModel) -> dict:
    """The JSON entry of ``cam`` (see the module docstring): lists of floats, no provenance."""
    out = {
        "image_size": list(cam.image_size),
        "camera_matrix": np.asarray(cam.camera_matrix).tolist(),
        "dist_coeffs": np.asarray(cam.dist_coeffs).tolist(),
    }
    if cam.rotation is not None:
        out["rotation"] = np.asarray(cam.rotation).tolist()
        out["translation_mm"] = np.asarray(cam.translation_mm).tolist()
    return out


def camera_from_json(entry: dict, source: str = "camera entry") -> CameraModel:
    """The camera of a JSON entry made by :func:`camera_to_json`.

    A missing key or a malformed value is a :class:`UserError` naming ``source`` (the file
    holding the entry).
    """
    try:
        return CameraModel(
            tuple(entry["image_size"]), np.array(entry["camera_matrix"], dtype=np.float64),
            np.array(entry["dist_coeffs"], dtype=np.float64),
            np.array(entry["rotation"], dtype=np.float64) if "rotation" in entry else None,
            np.array(entry["translation_mm"], dtype=np.float64)
            if "translation_mm" in entry else None,
        )
    except KeyError as exc:
        raise UserError(f"{source}: camera entry has no key {exc}") from None
    except (TypeError, ValueError) as exc:
        raise UserError(f"{source}: malformed camera entry ({exc})") from None


def _is_ros_text(text: str) -> bool:
    return "distortion_model" in text and "%YAML:1.0" not in text


def load_camera(path: str | os.PathLike, image_size: tuple[int, int] | None = None, *,
                missing_hint: str = "") -> CameraModel:
    """Read a camera file (OpenCV YAML or ROS camera_info, detected from its content).

    ``image_size`` (width, height), when given, must match the calibration; a mismatch, a
    missing or malformed key, a file cut short is a :class:`UserError` naming the file.
    ``missing_hint`` is added to the message of a file that does not exist (say which option
    gives the file, e.g. ``"give it with --camera"``).
    """
    path = Path(path)
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        hint = f"; {missing_hint}" if missing_hint else ""
        raise UserError(f"{path}: camera file not found{hint}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read camera file ({exc.strerror})") from None
    cam = _load_ros(path, text) if _is_ros_text(text) else _load_opencv(path)
    if image_size is not None:
        cam.check_image_size(*image_size, source=f"{path}")
    return cam


def _check_camera_matrix(path: Path, k: np.ndarray) -> None:
    """fx, fy > 0, finite, last row 0 0 1 (a camera matrix that maps rays to pixels)."""
    if (not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0
            or not np.allclose(k[2], [0, 0, 1])):
        raise UserError(f"{path}: camera_matrix is not a valid camera matrix (fx, fy must be"
                        " positive, the last row 0 0 1)")


def _load_opencv(path: Path) -> CameraModel:
    """An OpenCV FileStorage camera file; OpenCV's own errors on a file cut short or damaged
    (raised while a node is read, not only when the file is opened) are one line."""
    with captured():  # the parser's complaints are said in our message
        try:
            fs = cv2.FileStorage(str(path),
                                 cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
        except (cv2.error, SystemError):
            raise UserError(f"{path}: not an OpenCV YAML camera file (cannot parse)") from None
        if not fs.isOpened():
            raise UserError(f"{path}: not an OpenCV YAML camera file (cannot parse)")
        try:
            return _read_opencv(path, fs)
        except (cv2.error, SystemError):
            raise UserError(f"{path}: cannot parse the camera file (cut short or damaged?)"
                            ) from None
        finally:
            fs.release()


def _read_opencv(path: Path, fs: cv2.FileStorage) -> CameraModel:
    def node(key: str, required: bool = True) -> cv2.FileNode | None:
        n = fs.getNode(key)
        if n.empty() or n.isNone():
            if required:
                raise UserError(f"{path}: missing key '{key}'")
            return None
        return n

    def number(key: str, required: bool = True) -> float | None:
        n = node(key, required)
        if n is None:
            return None
        if not (n.isReal() or n.isInt()):
            raise UserError(f"{path}: key '{key}' must be a number")
        return float(n.real())

    def matrix(key: str, shape: tuple[int, ...] | None, required: bool = True):
        n = node(key, required)
        if n is None:
            return None
        m = n.mat()
        if m is None:
            raise UserError(f"{path}: key '{key}' must be an !!opencv-matrix")
        m = np.asarray(m, dtype=np.float64)
        if shape is not None and m.size != int(np.prod(shape)):
            raise UserError(
                f"{path}: key '{key}' must have {int(np.prod(shape))} elements, "
                f"has {m.size}"
            )
        if not np.all(np.isfinite(m)):
            raise UserError(f"{path}: key '{key}' holds non-finite values")
        return m.reshape(shape) if shape is not None else m.ravel()

    width, height = number("image_width"), number("image_height")
    if width <= 0 or height <= 0 or width != int(width) or height != int(height):
        raise UserError(f"{path}: image_width/image_height must be positive integers")
    k = matrix("camera_matrix", (3, 3))
    _check_camera_matrix(path, k)
    dist = matrix("distortion_coefficients", None)
    if dist.size not in (4, 5, 8, 12, 14):
        raise UserError(
            f"{path}: distortion_coefficients must have 4, 5, 8, 12 or 14 elements, "
            f"has {dist.size}"
        )
    rot = matrix("rotation_matrix", (3, 3), required=False)
    trans = matrix("translation_vector", (3,), required=False)
    if (rot is None) != (trans is None):
        raise UserError(
            f"{path}: floor pose needs both 'rotation_matrix' and 'translation_vector'"
        )
    if rot is not None and (
        not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0
    ):
        raise UserError(f"{path}: 'rotation_matrix' is not a rotation matrix")
    info = _read_info(fs, path)
    try:
        return CameraModel((int(width), int(height)), k, dist, rot, trans, info)
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None


def _read_info(fs: cv2.FileStorage, path: Path) -> CalibrationInfo:
    def real(key: str) -> float:
        n = fs.getNode(key)
        return float(n.real()) if not n.empty() and (n.isReal() or n.isInt()) else float("nan")

    def vec(key: str) -> np.ndarray:
        n = fs.getNode(key)
        m = None if n.empty() else n.mat()
        return np.zeros(0) if m is None else np.asarray(m, dtype=np.float64).ravel()

    std = vec("std_dev_intrinsics")
    date = fs.getNode("calibration_time")
    floor_err = vec("floor_world_error_mm")
    return CalibrationInfo(
        date=date.string() if not date.empty() else "",
        rms_px=real("avg_reprojection_error"),
        views_used=int(real("nframes")) if np.isfinite(real("nframes")) else 0,
        pattern=(
            (int(real("board_width")), int(real("board_height")))
            if np.isfinite(real("board_width")) and np.isfinite(real("board_height"))
            else (0, 0)
        ),
        square_mm=real("square_size"),
        std_intrinsics={n: float(v) for n, v in zip(INTRINSIC_NAMES, std, strict=False)},
        per_view_rms_px=tuple(float(v) for v in vec("per_view_reprojection_errors")),
        floor_rms_px=real("floor_reprojection_error"),
        floor_error_mm=tuple(float(v) for v in floor_err) if floor_err.size == 4 else (),
        flags=fs.getNode("flags_text").string() if not fs.getNode("flags_text").empty() else "",
    )


def save_camera(cam: CameraModel, path: str | os.PathLike,
                placement: BoardPlacement | None = None) -> None:
    """Write ``cam`` as an OpenCV FileStorage YAML file (``%YAML:1.0``), safely: a temporary
    file beside ``path``, read back and compared with ``cam``, then renamed over ``path``
    (:func:`dozervision.outputs.write_with`); on any failure the old file is untouched and the
    error is one line naming ``path``. ``placement``: the floor board's placement, recorded
    with the floor pose."""
    write_with(path, lambda tmp: write_camera_yaml(cam, tmp, placement),
               check=camera_file_check(cam, Path(path)))


def camera_file_check(cam: CameraModel, target: Path):
    """A check for :func:`~dozervision.outputs.write_with`: the written file must read back as
    ``cam`` (the same image size, camera matrix, distortion and floor pose, exactly), so a
    file cut short by a full disk is never put in place of ``target``."""

    def failed(what: str) -> UserError:
        kept = "the old file is untouched" if target.exists() else "nothing was written"
        return UserError(f"{target}: cannot write the camera file ({what}"
                         f"{full_disk_note(target)}); {kept}")

    def check(tmp: Path) -> None:
        try:
            back = _load_opencv(tmp)
        except UserError:
            raise failed("the file written does not read back") from None
        same = back.image_size == tuple(cam.image_size) and all(
            (a is None and b is None) or (a is not None and b is not None
                                          and np.array_equal(np.asarray(a), np.asarray(b)))
            for a, b in ((back.camera_matrix, cam.camera_matrix),
                         (back.dist_coeffs, np.ravel(cam.dist_coeffs)),
                         (back.rotation, cam.rotation),
                         (back.translation_mm, cam.translation_mm)))
        if not same:
            raise failed("the file written reads back other values")

    return check


def write_camera_yaml(cam: CameraModel, path: Path,
                      placement: BoardPlacement | None = None) -> None:
    """Write ``cam`` to ``path`` as OpenCV FileStorage YAML, directly (no temporary file: the
    writer for :func:`save_camera` and for sets of files committed together); ``placement``
    (with a floor pose only): the board placement it came from."""
    with captured():
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    if not fs.isOpened():
        raise UserError(f"{path}: cannot write camera file")
    info = cam.info
    if info.date:
        fs.write("calibration_time", info.date)
    if info.views_used:
        fs.write("nframes", int(info.views_used))
    fs.write("image_width", int(cam.image_size[0]))
    fs.write("image_height", int(cam.image_size[1]))
    if info.pattern != (0, 0):
        fs.write("board_width", int(info.pattern[0]))
        fs.write("board_height", int(info.pattern[1]))
    if np.isfinite(info.square_mm):
        fs.write("square_size", float(info.square_mm))
        fs.writeComment("square_size in mm; translation_vector in mm")
    if info.flags:
        fs.write("flags_text", info.flags)
    fs.write("camera_matrix", np.asarray(cam.camera_matrix))
    fs.write("distortion_coefficients", np.asarray(cam.dist_coeffs).reshape(-1, 1))
    if info.std_intrinsics:
        fs.writeComment("standard deviations of " + " ".join(info.std_intrinsics))
        fs.write("std_dev_intrinsics", np.array(list(info.std_intrinsics.values())).reshape(-1, 1))
    if np.isfinite(info.rms_px):
        fs.writeComment("RMS of the 2-D per-point reprojection error, px")
        fs.write("avg_reprojection_error", float(info.rms_px))
    if info.per_view_rms_px:
        fs.write("per_view_reprojection_errors", np.array(info.per_view_rms_px).reshape(-1, 1))
    if cam.rotation is not None:
        fs.writeComment("floor pose: p_camera = R p_world + t (world frame of SPEC.md, mm)")
        fs.write("rotation_matrix", np.asarray(cam.rotation))
        fs.write("translation_vector", np.asarray(cam.translation_mm).reshape(3, 1))
        if np.isfinite(info.floor_rms_px):
            fs.write("floor_reprojection_error", float(info.floor_rms_px))
        if info.floor_error_mm:
            fs.writeComment("floor corners at Z=0: mean|dX| sd|dX| mean|dY| sd|dY|, mm")
            fs.write("floor_world_error_mm", np.array(info.floor_error_mm).reshape(-1, 1))
        if placement is not None:
            fs.writeComment("the floor board's placement (calibrate-floor --placement), its "
                            "inner corners and square (mm)")
            fs.write("floor_placement", placement.name)
            fs.write("floor_board_width", int(placement.pattern[0]))
            fs.write("floor_board_height", int(placement.pattern[1]))
            fs.write("floor_square_size", float(placement.square_mm))
    with captured():
        fs.release()
    # OpenCV 5 writes "%YAML 1.2"; the header of OpenCV 4 and of its sample files, which
    # both versions read, is "%YAML:1.0"
    text = path.read_text()
    first, _, rest = text.partition("\n")
    if first.startswith("%YAML") and first != "%YAML:1.0":
        with open(path, "w") as fh:
            fh.write("%YAML:1.0\n" + rest)
            fh.flush()


# --- ROS camera_info ------------------------------------------------------------------------


def _load_ros(path: Path, text: str) -> CameraModel:
    import yaml  # only needed for ROS files

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        raise UserError(f"{path}: not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a ROS camera_info file")

    def get(key: str):
        if key not in data:
            raise UserError(f"{path}: missing key '{key}'")
        return data[key]

    def mat(key: str, rows: int | None, cols: int | None) -> np.ndarray:
        m = get(key)
        try:
            arr = np.asarray(m["data"], dtype=np.float64)
            r, c = int(m["rows"]), int(m["cols"])
        except (TypeError, KeyError, ValueError):
            raise UserError(f"{path}: key '{key}' must have rows, cols and data") from None
        wrong_shape = (rows is not None and r != rows) or (cols is not None and c != cols)
        if arr.size != r * c or wrong_shape:
            raise UserError(f"{path}: key '{key}' has the wrong size")
        return arr.reshape(r, c)

    try:
        width, height = int(get("image_width")), int(get("image_height"))
    except (TypeError, ValueError):
        raise UserError(f"{path}: image_width/image_height must be integers") from None
    model = get("distortion_model")
    if model not in ("plumb_bob", "rational_polynomial"):
        raise UserError(f"{path}: distortion_model '{model}' is not supported")
    if width <= 0 or height <= 0:
        raise UserError(f"{path}: image_width/image_height must be positive integers")
    k = mat("camera_matrix", 3, 3)
    _check_camera_matrix(path, k)
    dist = mat("distortion_coefficients", None, None).ravel()
    if dist.size not in (4, 5, 8, 12, 14):
        raise UserError(f"{path}: distortion_coefficients has {dist.size} elements")
    if not np.all(np.isfinite(dist)):
        raise UserError(f"{path}: key 'distortion_coefficients' holds non-finite values")
    try:
        return CameraModel((width, height), k, dist)
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None


def save_ros_camera_info(cam: CameraModel, path: str | os.PathLike, name: str = "camera") -> None:
    """Write the intrinsics as a ROS ``camera_info`` YAML (monocular: R = I, P = [K | 0]),
    safely (:func:`dozervision.outputs.write_text`)."""
    write_text(path, ros_camera_info_text(cam, path, name))


def ros_camera_info_text(cam: CameraModel, path: str | os.PathLike, name: str = "camera") -> str:
    """The ROS ``camera_info`` YAML text of ``cam`` (``path`` names the file in errors)."""
    import yaml

    dist = np.asarray(cam.dist_coeffs)
    model = "plumb_bob" if dist.size <= 5 else "rational_polynomial"
    if model == "plumb_bob":
        dist = np.pad(dist, (0, 5 - dist.size))
    elif dist.size > 8:
        if np.any(dist[8:]):
            raise UserError(f"{path}: ROS camera_info cannot hold thin-prism distortion terms")
        dist = dist[:8]
    k = np.asarray(cam.camera_matrix)
    p = np.hstack([k, np.zeros((3, 1))])

    def m(a: np.ndarray) -> dict:
        a = np.atleast_2d(a)
        return {"rows": a.shape[0], "cols": a.shape[1], "data": [float(v) for v in a.ravel()]}

    doc = {
        "image_width": cam.image_size[0],
        "image_height": cam.image_size[1],
        "camera_name": name,
        "camera_matrix": m(k),
        "distortion_model": model,
        "distortion_coefficients": m(dist.reshape(1, -1)),
        "rectification_matrix": m(np.eye(3)),
        "projection_matrix": m(p),
    }
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
