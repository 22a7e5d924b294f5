"""Scan directories: the images of one laser scan and the ``manifest.json`` that describes them.

A scan directory holds

* ``laser_off.png`` - the image taken first, with the laser off (the background, A.6.3 step 1);
* ``frame_0000.png``, ``frame_0001.png``, ... - one laser-on image per stepper position, 8-bit
  grey, all of the camera's size;
* ``manifest.json`` - what was taken, written by the live scan (rewritten after every frame with
  ``complete: false``, and a last time with ``complete: true``) and read by every reprocessing
  tool. Other files (previews, a ``truth/`` folder of a synthetic scan) are ignored.

Manifest (format version 2)::

    {
      "format": "dozervision-scan",
      "version": 2,
      "scan_id": 5668,                              # 0..65535: the id PC1 sees (new_scan_id)
      "start_time": "2024-05-01T10:15:00.123+00:00", # ISO 8601, when the laser-off image was taken
      "complete": true,                             # false: the scan was interrupted
      "camera": "calib/scan_camera.yaml",           # camera file used at capture time, or null
      "rig": {"path": "calib/rig.toml",             # rig file used, or null, and the values
              "laser": {...}, "scan_camera": {...}, "task_space": {...}},  # (canonical units)
      "image_size": [1024, 768],                    # width, height px, or null
      "laser_off": {"file": "laser_off.png", "t_s": 0.0},   # or null: taken without one
      "frames": [{"file": "frame_0000.png", "microstep": 0, "t_s": 0.21}, ...]
    }

``scan_id`` is the u16 the scan's STEP_REQ and SCAN_CTRL messages carry to PC1
(:mod:`dozervision.link.protocol`), so that a manifest names the scan PC1 stepped for; by default
:func:`new_scan_id` derives it from the start time. ``microstep`` is the absolute stepper position
(microsteps, as the laser geometry counts them) at which the frame was captured; ``t_s`` the
capture time in s since ``start_time``, optional (absent or null in a recording without capture
times; nothing reads it to make a height map). Relative paths (``camera``, ``rig.path``) are
relative to the scan directory; image files must be plain names inside it. ``rig`` is a record
of the rig file used at capture: any object (or null), none of its keys is required or read
(``reprocess`` and ``calibrate-laser`` take the rig from ``--rig``).

Version 1 manifests (written before the id went to PC1) carry a free string as ``scan_id``;
they are still read, and get the integer :func:`scan_id_from_text` of that string.

Rules of :func:`read_scan` (each failure is one :class:`UserError` line naming the file):

* fatal: no ``manifest.json``, malformed JSON, a missing or mistyped key (``scan_id`` an integer
  outside 0..65535 included), a newer format version,
  a frame file name used twice or not a plain file name, microsteps not strictly increasing, no
  laser-off image (listed as null or its file absent) unless ``allow_no_laser_off``;
* not fatal, reported in :attr:`Scan.missing` and :attr:`Scan.extra` (and in one line by
  :meth:`Scan.problems`) for the caller to decide: frames listed in the manifest whose file is
  absent (they leave a gap), and ``frame_*.png`` files present but not listed (ignored);
* images are only opened when asked for (:func:`load_grey`): a corrupt image or one of the wrong
  size is an error then.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dozervision.errors import UserError

__all__ = [
    "FORMAT",
    "LASER_OFF_NAME",
    "MANIFEST_NAME",
    "SCAN_ID_MAX",
    "SCAN_VERSION",
    "Scan",
    "ScanFrame",
    "frame_name",
    "load_grey",
    "new_scan_id",
    "read_scan",
    "rig_metadata",
    "scan_id_from_text",
    "write_manifest",
]

FORMAT = "dozervision-scan"
SCAN_VERSION = 2  # 2: scan_id is the integer PC1 sees (1: a free string)
SCAN_ID_MAX = 0xFFFF  # scan ids are u16 on the serial link
MANIFEST_NAME = "manifest.json"
LASER_OFF_NAME = "laser_off.png"
_REQUIRED = ("version", "scan_id", "start_time", "complete", "frames")


def frame_name(index: int) -> str:
    """File name of laser-on frame ``index`` (0-based): ``frame_0000.png``."""
    return f"frame_{index:04d}.png"


def new_scan_id(start_time: _dt.datetime | None = None) -> int:
    """The scan id for a scan started at ``start_time`` (an aware datetime; default now).

    Its UNIX time in whole seconds modulo 65536 (the ids are u16 on the serial link): scans
    started at different seconds less than 18 h 12 min apart get different ids, and the id of
    a manifest can be recomputed from its ``start_time``.
    """
    t = start_time or _dt.datetime.now(_dt.UTC)
    if t.tzinfo is None:
        raise ValueError("start_time must be timezone-aware")
    return math.floor(t.timestamp()) % (SCAN_ID_MAX + 1)


def scan_id_from_text(text: str) -> int:
    """The integer id (0..65535) of a scan whose id was written as text (a version-1 manifest).

    A decimal number in range is that number; any other text is the low 16 bits of the CRC-32
    of its UTF-8 bytes (deterministic, so a scan keeps its id from one run to the next).
    """
    if text.isascii() and text.isdigit() and int(text) <= SCAN_ID_MAX:
        return int(text)
    return zlib.crc32(text.encode("utf-8")) & SCAN_ID_MAX


def _checked_scan_id(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= SCAN_ID_MAX:
        raise ValueError(f"scan_id must be an integer in 0..{SCAN_ID_MAX}, got {value!r}")
    return value


def rig_metadata(rig: Any | None, path: str | os.PathLike | None = None) -> dict | None:
    """The ``rig`` entry of a manifest from a :class:`~dozervision.config.RigConfig`.

    ``{"path": ..., "laser": {...}, "scan_camera": {...}, "task_space": {...}}`` with the
    sections' values in canonical units (field names as in the config dataclasses, e.g.
    ``height_above_floor_mm``). ``path`` defaults to the rig's own source file.
    """
    if rig is None:
        return None if path is None else {"path": os.fspath(path)}
    out: dict[str, Any] = {"path": os.fspath(path) if path is not None else rig.source}
    for name in ("laser", "scan_camera", "task_space"):
        section = getattr(rig, name, None)
        if section is not None and is_dataclass(section):
            out[name] = asdict(section)
    return out


@dataclass(frozen=True)
class ScanFrame:
    """One laser-on frame of a manifest: its file, absolute stepper position and capture time.

    ``index`` is its position in the manifest's frame list (0-based), ``path`` the file in the
    scan directory, ``microstep`` the absolute stepper position (microsteps), ``t_s`` the capture
    time (s since the scan's start time; None for a recording without capture times).
    """

    index: int
    file: str
    path: Path
    microstep: int
    t_s: float | None = None

    def to_json(self) -> dict:
        row: dict[str, Any] = {"file": self.file, "microstep": int(self.microstep)}
        if self.t_s is not None:
            row["t_s"] = float(self.t_s)
        return row


@dataclass(frozen=True)
class Scan:
    """A scan directory as read by :func:`read_scan`; images are loaded on demand.

    ``frames``: the listed frames whose file exists, in manifest order (microsteps strictly
    increasing). ``missing``: listed frames whose file is absent (a gap in the scan).
    ``extra``: ``frame_*.png`` files in the directory the manifest does not list (ignored).
    ``laser_off``: the laser-off image's path, or None when the scan has none and that was
    allowed. ``camera_path``: the manifest's camera file resolved against the directory (None if
    the manifest names none); ``rig``: the manifest's ``rig`` entry as written (or None).
    ``scan_id``: the id PC1 sees, 0..65535 (of a version-1 manifest: :func:`scan_id_from_text`
    of its string; the string stays in ``manifest``).
    """

    directory: Path
    manifest_path: Path
    scan_id: int
    version: int
    start_time: str
    complete: bool
    frames: tuple[ScanFrame, ...]
    laser_off: Path | None
    laser_off_t_s: float | None = None
    camera_file: str | None = None
    camera_path: Path | None = None
    rig: dict | None = None
    image_size: tuple[int, int] | None = None
    missing: tuple[ScanFrame, ...] = ()
    extra: tuple[Path, ...] = ()
    manifest: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def listed(self) -> tuple[ScanFrame, ...]:
        """Every frame the manifest lists, present or missing, in the manifest's order."""
        return tuple(sorted(self.frames + self.missing, key=lambda f: f.index))

    @property
    def microsteps(self) -> np.ndarray:
        """Absolute stepper positions of :attr:`frames` (int64 microsteps)."""
        return np.array([f.microstep for f in self.frames], dtype=np.int64)

    @property
    def times_s(self) -> np.ndarray:
        """Capture times of :attr:`frames`, s since the start time (NaN where the manifest
        gives none)."""
        return np.array([np.nan if f.t_s is None else f.t_s for f in self.frames],
                        dtype=np.float64)

    def problems(self) -> str:
        """One line listing missing and unlisted frames ("" when there are none)."""
        parts = []
        if self.missing:
            parts.append(f"{len(self.missing)} listed frame(s) missing: "
                         + name_list(f.file for f in self.missing))
        if self.extra:
            parts.append(f"{len(self.extra)} frame file(s) not in the manifest (ignored): "
                         + name_list(p.name for p in self.extra))
        if not parts:
            return ""
        return f"{self.directory}: " + "; ".join(parts)

    def load_frame(self, frame: ScanFrame | int) -> np.ndarray:
        """The 8-bit grey image of a frame (a :class:`ScanFrame` or an index into ``frames``)."""
        f = self.frames[frame] if isinstance(frame, int) else frame
        return load_grey(f.path, self.image_size)

    def load_laser_off(self) -> np.ndarray | None:
        """The laser-off image (8-bit grey), or None when the scan has none."""
        return None if self.laser_off is None else load_grey(self.laser_off, self.image_size)


def name_list(names: Iterable[str], limit: int = 8) -> str:
    """``a, b, c, ... (N more)``: at most ``limit`` names, then how many more."""
    names = list(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def load_grey(path: str | os.PathLike, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an 8-bit grey image (H, W) uint8; ``expected_size`` is (width, height) px.

    A colour image is converted to grey. Missing, unreadable or corrupt files (what the decoder
    prints is captured, :mod:`dozervision.native`: a damaged image it decodes all the same is
    refused too), images of another bit depth and images of the wrong size are one-line
    :class:`UserError` s naming the file.
    """
    from dozervision.native import captured, damage_report

    p = Path(path)
    with captured() as noise:
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    damage = damage_report(noise)
    if img is None:
        if not p.exists():
            raise UserError(f"{p}: image file not found")
        if p.is_dir():
            raise UserError(f"{p}: is a directory, not an image")
        raise UserError(f"{p}: cannot read image (corrupt or not an image"
                        + (f": {damage})" if damage else ")"))
    if damage:
        raise UserError(f"{p}: damaged image (the decoder says: {damage})")
    if img.dtype != np.uint8:
        raise UserError(f"{p}: {img.dtype} image; scan images must be 8-bit grey")
    if img.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        img = cv2.cvtColor(img, code)
    if expected_size is not None:
        h, w = img.shape[:2]
        ew, eh = (int(v) for v in expected_size)
        if (w, h) != (ew, eh):
            raise UserError(f"{p}: image is {w}x{h} px, expected {ew}x{eh} px")
    return img


def _start_time(start_time: str | _dt.datetime | None) -> tuple[str, _dt.datetime]:
    """A manifest's ``start_time``: (as written, as an aware datetime). A string is kept as
    given (one without a zone is taken as UTC); a datetime must be aware; None is now, UTC."""
    if isinstance(start_time, _dt.datetime):
        if start_time.tzinfo is None:
            raise ValueError("start_time must be timezone-aware")
        return start_time.isoformat(timespec="milliseconds"), start_time
    if start_time:
        t = _dt.datetime.fromisoformat(start_time)
        return start_time, (t if t.tzinfo is not None else t.replace(tzinfo=_dt.UTC))
    t = _dt.datetime.now(_dt.UTC)
    return t.isoformat(timespec="milliseconds"), t


def write_manifest(
    directory: str | os.PathLike,
    frames: Sequence[ScanFrame | Mapping[str, Any]],
    *,
    scan_id: int | None = None,
    start_time: str | _dt.datetime | None = None,
    complete: bool = True,
    camera: str | os.PathLike | None = None,
    rig: Mapping[str, Any] | None = None,
    image_size: tuple[int, int] | None = None,
    laser_off: str | None = LASER_OFF_NAME,
    laser_off_t_s: float = 0.0,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``directory/manifest.json`` atomically (a temporary file renamed into place).

    ``frames``: :class:`ScanFrame` s or mappings with ``file``, ``microstep`` (absolute, int) and
    ``t_s`` (s since ``start_time``). ``start_time`` is an ISO 8601 string or an aware datetime
    (default: now, UTC; a string is written as given, and one without a zone is taken as UTC
    for the default id); ``scan_id`` (0..65535, the id the scan's messages to PC1 carry)
    defaults to :func:`new_scan_id` of ``start_time``. ``rig`` is the manifest's
    ``rig`` entry (see :func:`rig_metadata`); ``laser_off`` the laser-off file name or None.
    ``extra`` adds keys at the top level (e.g. ``"source": "synthetic"``). The live scan calls
    this after every frame with ``complete=False``. Returns the manifest's path.
    """
    d = Path(directory)
    start_text, start = _start_time(start_time)
    scan_id = new_scan_id(start) if scan_id is None else _checked_scan_id(scan_id)
    rows = []
    for f in frames:
        if isinstance(f, ScanFrame):
            row = f.to_json()
        else:
            row = {"file": str(f["file"]), "microstep": int(f["microstep"])}
            if f.get("t_s") is not None:
                row["t_s"] = float(f["t_s"])
        rows.append(row)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": SCAN_VERSION,
        "scan_id": scan_id,
        "start_time": start_text,
        "complete": bool(complete),
        "camera": None if camera is None else os.fspath(camera),
        "rig": None if rig is None else dict(rig),
        "image_size": None if image_size is None else [int(image_size[0]), int(image_size[1])],
        "laser_off": None if laser_off is None else {"file": laser_off,
                                                     "t_s": float(laser_off_t_s)},
        "frames": rows,
    }
    if extra:
        clash = set(extra) & set(doc)
        if clash:
            raise ValueError(f"extra keys clash with manifest keys: {sorted(clash)}")
        doc.update(extra)
    text = json.dumps(doc, indent=1, allow_nan=False)
    from dozervision.outputs import write_text

    return write_text(d / MANIFEST_NAME, text + "\n")


def _plain_name(value: Any, where: str, manifest: Path) -> str:
    if not isinstance(value, str) or not value:
        raise UserError(f"{manifest}: {where}: 'file' must be a non-empty string")
    if Path(value).name != value or value in (".", ".."):
        raise UserError(f"{manifest}: {where}: file {value!r} must be a plain file name in the "
                        "scan directory")
    return value


def _number(value: Any, where: str, manifest: Path) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise UserError(f"{manifest}: {where}: expected a finite number, got {value!r}")
    return float(value)


def _manifest_doc(d: Path) -> dict:
    """The parsed ``manifest.json`` of directory ``d`` (a JSON object), or a UserError."""
    if not d.is_dir():
        raise UserError(f"{d}: no such scan directory" if not d.exists()
                        else f"{d}: not a directory (a scan is a directory with manifest.json)")
    mpath = d / MANIFEST_NAME
    try:
        text = mpath.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{mpath}: no manifest (not a scan directory?)") from None
    except UnicodeDecodeError:
        raise UserError(f"{mpath}: not UTF-8 text") from None
    except OSError as exc:
        raise UserError(f"{mpath}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{mpath}: malformed JSON: {exc.msg} (line {exc.lineno}, column "
                        f"{exc.colno})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{mpath}: the manifest must be a JSON object")
    return doc


def _version(doc: dict, mpath: Path) -> int:
    """The manifest's format version, after checking its format and required keys."""
    if "format" in doc and doc["format"] != FORMAT:
        raise UserError(f"{mpath}: format {doc['format']!r} is not {FORMAT!r}")
    missing_keys = [k for k in _REQUIRED if k not in doc]
    if missing_keys:
        raise UserError(f"{mpath}: missing key(s): {', '.join(missing_keys)}")
    version = doc["version"]
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise UserError(f"{mpath}: 'version' must be a positive integer, got {version!r}")
    if version > SCAN_VERSION:
        raise UserError(f"{mpath}: format version {version} is newer than this dozervision "
                        f"reads ({SCAN_VERSION})")
    return version


def _scan_id(doc: dict, version: int, mpath: Path) -> int:
    """``scan_id`` as an integer: version 2's as written, version 1's string converted."""
    value = doc["scan_id"]
    if version == 1:
        if not isinstance(value, str) or not value:
            raise UserError(f"{mpath}: 'scan_id' must be a non-empty string (format version 1)")
        return scan_id_from_text(value)
    try:
        return _checked_scan_id(value)
    except ValueError:
        raise UserError(f"{mpath}: 'scan_id' must be an integer in 0..{SCAN_ID_MAX} (the id PC1 "
                        f"sees), got {value!r}") from None


def _header(doc: dict, mpath: Path) -> dict[str, Any]:
    """The manifest's scalar entries, checked: start_time, complete, camera, rig, image_size."""
    if not isinstance(doc["start_time"], str) or not doc["start_time"]:
        raise UserError(f"{mpath}: 'start_time' must be a non-empty string")
    try:
        _dt.datetime.fromisoformat(doc["start_time"])
    except ValueError:
        raise UserError(f"{mpath}: 'start_time' {doc['start_time']!r} is not an ISO 8601 "
                        "time") from None
    if not isinstance(doc["complete"], bool):
        raise UserError(f"{mpath}: 'complete' must be true or false")
    camera = doc.get("camera")
    if camera is not None and (not isinstance(camera, str) or not camera):
        raise UserError(f"{mpath}: 'camera' must be a file name or null")
    rig = doc.get("rig")
    if rig is not None and not isinstance(rig, dict):
        raise UserError(f"{mpath}: 'rig' must be an object or null")
    size = doc.get("image_size")
    image_size = None
    if size is not None:
        if (not isinstance(size, list) or len(size) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                           for v in size)):
            raise UserError(f"{mpath}: 'image_size' must be [width, height] in px or null")
        image_size = (size[0], size[1])
    return {"start_time": doc["start_time"], "complete": doc["complete"], "camera_file": camera,
            "rig": rig, "image_size": image_size}


def _listed_frames(rows: Any, d: Path, mpath: Path) -> list[ScanFrame]:
    """The manifest's ``frames``, checked: plain unique names, integer microsteps strictly
    increasing, finite times."""
    if not isinstance(rows, list):
        raise UserError(f"{mpath}: 'frames' must be a list")
    listed: list[ScanFrame] = []
    seen: set[str] = set()
    for i, row in enumerate(rows):
        where = f"frames[{i}]"
        if not isinstance(row, dict):
            raise UserError(f"{mpath}: {where}: expected an object with file, microstep (and t_s)")
        lack = [k for k in ("file", "microstep") if k not in row]
        if lack:
            raise UserError(f"{mpath}: {where}: missing key(s): {', '.join(lack)}")
        name = _plain_name(row["file"], where, mpath)
        if name in seen:
            raise UserError(f"{mpath}: {where}: file {name} is listed twice")
        seen.add(name)
        ms = row["microstep"]
        if isinstance(ms, bool) or not isinstance(ms, int):
            raise UserError(f"{mpath}: {where}: 'microstep' must be an integer, got {ms!r}")
        t = None if row.get("t_s") is None else _number(row["t_s"], f"{where}: 't_s'", mpath)
        if listed and ms <= listed[-1].microstep:
            raise UserError(f"{mpath}: {where}: microstep {ms} does not increase (previous "
                            f"frame at {listed[-1].microstep})")
        listed.append(ScanFrame(i, name, d / name, ms, t))
    return listed


def _laser_off(doc: dict, d: Path, mpath: Path, frame_names: set[str],
               allow_missing: bool) -> tuple[Path | None, float | None]:
    """The laser-off image's path and time (s), or (None, None) when it is absent and that is
    allowed."""
    off = doc.get("laser_off")
    off_path: Path | None = None
    off_t: float | None = None
    if off is not None:
        if not isinstance(off, dict) or "file" not in off:
            raise UserError(f"{mpath}: 'laser_off' must be an object with 'file' (and 't_s') "
                            "or null")
        name = _plain_name(off["file"], "laser_off", mpath)
        if name in frame_names:
            raise UserError(f"{mpath}: laser_off: {name} is also listed as a frame")
        off_path = d / name
        off_t = (None if off.get("t_s") is None
                 else _number(off["t_s"], "laser_off: 't_s'", mpath))
    if off_path is None or not off_path.is_file():
        if not allow_missing:
            what = (f"{off_path}: laser-off image not found" if off_path is not None
                    else f"{mpath}: the scan has no laser-off image")
            raise UserError(f"{what} (the background must be estimated instead: "
                            "--no-laser-off)")
        return None, None
    return off_path, off_t


def read_scan(directory: str | os.PathLike, *, allow_no_laser_off: bool = False) -> Scan:
    """Read and check a scan directory's manifest; see the module docstring for the rules.

    Image files are checked for existence only (no decoding): use :meth:`Scan.load_frame`,
    :meth:`Scan.load_laser_off` or :func:`load_grey`.
    """
    d = Path(directory)
    doc = _manifest_doc(d)
    mpath = d / MANIFEST_NAME
    version = _version(doc, mpath)
    scan_id = _scan_id(doc, version, mpath)
    header = _header(doc, mpath)
    listed = _listed_frames(doc["frames"], d, mpath)
    seen = {f.file for f in listed}
    off_path, off_t = _laser_off(doc, d, mpath, seen, allow_no_laser_off)
    present = [f for f in listed if f.path.is_file()]
    absent = tuple(f for f in listed if not f.path.is_file())
    names = seen | ({off_path.name} if off_path is not None else set())
    extra = tuple(sorted(p for p in d.glob("frame_*.png") if p.name not in names))
    camera = header["camera_file"]
    cam_path = None
    if camera is not None:
        cp = Path(camera)
        cam_path = cp if cp.is_absolute() else d / cp
    return Scan(
        directory=d, manifest_path=mpath, scan_id=scan_id, version=version,
        frames=tuple(present), laser_off=off_path, laser_off_t_s=off_t, camera_path=cam_path,
        missing=absent, extra=extra, manifest=doc, **header,
    )
