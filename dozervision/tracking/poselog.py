"""The pose log: one CSV row per tracker frame, written and flushed as it happens.

Columns (units in the names; world frame of the rig, mm; heading in degrees from +X towards
+Y, A.17): ``t_s,frame,x_c_mm,y_c_mm,x_b_mm,y_b_mm,heading_deg,v_b_mm_s,x_a_mm,status``.
A ``lost`` row has empty pose fields (never a stale pose); ``v_b_mm_s`` is empty on the first
frame of a run of found frames (no backward difference).

A row is a :class:`~dozervision.tracking.tracker.FrameResult`: :func:`format_row` writes one,
:func:`read_pose_log` gives them back (with the :class:`~dozervision.tracking.tracker.Pose`
of every found frame, without the target fits and search region the log does not hold).

After ``status`` come the targets' heights (:data:`HEIGHT_COLUMNS`: ``target_z_c_mm,
target_z_b_mm,pitch_deg,height_status``, the :class:`~dozervision.tracking.tracker.Pose`'s
``z_c_mm, z_b_mm, pitch_deg, height_status``); a log written before them (:data:`LEGACY_COLUMNS`)
reads the same, its heights unknown.

After those a log may carry the material-profile columns :data:`OPTIONAL_COLUMNS`
(``dozervision aux`` appends them, in that order, any of them left out):
:func:`read_pose_log_columns` gives their fields back too, and :func:`read_pose_log` reads a log
with or without them.

Before the header a log may have metadata lines (:data:`META_KEYS`), each
``# KEY: JSON``: ``floor_placement`` (the tracking camera file's floor board placement,
:class:`~dozervision.camera.files.BoardPlacement`: ``{"name": ..., "pattern": [cols, rows],
"square_mm": ...}``) and ``camera_settings`` (what a live camera's driver reported for the
fixed exposure, gain and white balance: ``{"exposure_us": ..., "gain_db": ...,
"white_balance_k": ...}``, null where it reports nothing). :func:`read_pose_log_meta` gives
them back; the row readers skip them.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

from dozervision.errors import UserError
from dozervision.streams import LineFile
from dozervision.tracking.tracker import LOST, STATUSES, FrameResult, Pose

if TYPE_CHECKING:
    from dozervision.camera.files import BoardPlacement

#: the pose's columns and the decimals they are written with (mm to 1 um, heading to 1e-4 deg)
POSE_COLUMNS = (("x_c_mm", 3), ("y_c_mm", 3), ("x_b_mm", 3), ("y_b_mm", 3), ("heading_deg", 4),
                ("v_b_mm_s", 2), ("x_a_mm", 3))
LEGACY_COLUMNS = ("t_s", "frame", *(name for name, _ in POSE_COLUMNS), "status")
#: the targets' heights (mm to 1 um) and the pitch (deg to 1e-4), then where they come from:
#: "measured", "assumed" or "unknown" (lost rows: empty heights, "unknown")
HEIGHT_COLUMNS = (("target_z_c_mm", 3, "z_c_mm"), ("target_z_b_mm", 3, "z_b_mm"),
                  ("pitch_deg", 4, "pitch_deg"))
COLUMNS = (*LEGACY_COLUMNS, *(name for name, _, _ in HEIGHT_COLUMNS), "height_status")
#: columns a log may carry after ``status``, in this order: the profile variables at the pose
#: (mm), the smallest known share of their regions, their ``valid_mask`` bits, and the post-pass
#: heights under the blade and the robot centre (mm)
OPTIONAL_COLUMNS = ("h_a_mm", "h_b_mm", "h_c_mm", "h_r_l_mm", "h_r_r_mm", "h_r_mm", "h_dr_mm",
                    "known_min", "flags", "z_b_mm", "z_c_mm")


#: the metadata keys a pose log may carry before its header, in this order
META_KEYS = ("floor_placement", "camera_settings")
META_PREFIX = "# "


def meta_lines(meta: dict[str, dict] | None) -> list[str]:
    """The ``# KEY: JSON`` lines of ``meta`` (keys of :data:`META_KEYS`; None values left
    out), in :data:`META_KEYS`' order."""
    meta = meta or {}
    unknown = set(meta) - set(META_KEYS)
    if unknown:
        raise ValueError(f"unknown pose-log metadata {sorted(unknown)}")
    return [f"{META_PREFIX}{key}: {json.dumps(meta[key], sort_keys=True)}"
            for key in META_KEYS if meta.get(key) is not None]


def placement_meta(placement: BoardPlacement | None) -> dict | None:
    """The ``floor_placement`` entry of a board placement (None for None)."""
    if placement is None:
        return None
    return {"name": placement.name, "pattern": list(placement.pattern),
            "square_mm": placement.square_mm}


def _split_meta(path: Path, lines: list[str]) -> tuple[dict[str, dict], int]:
    """The metadata of a log's first lines and how many lines they take."""
    meta: dict[str, dict] = {}
    n = 0
    for line in lines:
        if not line.startswith("#"):
            break
        n += 1
        key, sep, value = line[len(META_PREFIX):].partition(": ")
        if not sep or key not in META_KEYS:
            continue  # a comment another tool wrote: kept out of the rows, not read
        try:
            entry = json.loads(value)
        except ValueError:
            raise UserError(f"{path}:{n}: the {key} line is not JSON") from None
        if not isinstance(entry, dict):
            raise UserError(f"{path}:{n}: the {key} line is not a JSON object")
        meta[key] = entry
    return meta, n


def read_pose_log_meta(path: Path | str) -> dict[str, dict]:
    """The metadata lines of a pose log (``{}`` for a log without them; see the module doc).
    An unreadable file or a malformed metadata line is a :class:`UserError`."""
    path = Path(path)
    return _split_meta(path, _read_text(path).splitlines())[0]


def log_placement(meta: dict[str, dict]) -> BoardPlacement | None:
    """The board placement of a log's metadata (None if it has none or the entry is
    malformed)."""
    from dozervision.camera.files import BoardPlacement

    entry = meta.get("floor_placement") or {}
    try:
        pattern = entry["pattern"]
        return BoardPlacement(str(entry["name"]), (int(pattern[0]), int(pattern[1])),
                              float(entry["square_mm"]))
    except (TypeError, KeyError, IndexError, ValueError):
        return None


def _num(x: float, digits: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def format_row(result: FrameResult) -> list[str]:
    """The CSV fields of one frame (time to 1 us; the pose as :data:`POSE_COLUMNS` says)."""
    p = result.pose
    row = [f"{result.t_s:.6f}", str(result.frame)]
    if p is None:
        return row + [""] * len(POSE_COLUMNS) + [result.status] + [""] * len(
            HEIGHT_COLUMNS) + ["unknown"]
    return row + [_num(getattr(p, name), digits) for name, digits in POSE_COLUMNS] + [
        result.status] + [_num(getattr(p, attr), digits) for _, digits, attr in HEIGHT_COLUMNS
                          ] + [p.height_status]


class PoseLogWriter:
    """Appends one row per frame to a CSV file, in the kernel at once, so a crash loses nothing.

    The log is a stream (:class:`dozervision.streams.LineFile`): written where it is named
    from its header on (so it can be followed while the tracker runs), after the path has been
    checked. A write that fails (a full disk) is a :class:`UserError` naming the file; the rows
    before it stay, whole (a torn row is cut off again). ``extra_columns``: optional columns
    (:data:`OPTIONAL_COLUMNS`, in order) after ``status``, filled by :meth:`write`'s ``extra``.
    ``meta``: the metadata lines written before the header (:func:`meta_lines`).
    """

    def __init__(self, path: Path | str, extra_columns: tuple[str, ...] = (),
                 meta: dict[str, dict] | None = None) -> None:
        if not _in_order(extra_columns):
            raise ValueError(f"extra columns must be some of {OPTIONAL_COLUMNS}, in order")
        self.path = Path(path)
        self.extra_columns = extra_columns
        head = "".join(line + "\r\n" for line in meta_lines(meta))
        self._file = LineFile(self.path, "the pose log")
        try:
            self._file.append(head + _line(COLUMNS + extra_columns))
        except UserError:
            self._file.close()
            self.path.unlink(missing_ok=True)  # not even the header fits: leave no empty log
            raise

    def write(self, result: FrameResult, extra: Iterable[str] = ()) -> None:
        """One row: the frame's fields, then ``extra``, one field per extra column."""
        extra = list(extra)
        if len(extra) != len(self.extra_columns):
            raise ValueError(f"{len(extra)} extra fields for {len(self.extra_columns)} columns")
        self._file.append(_line(format_row(result) + extra))

    def close(self) -> None:
        """Close the file (fsynced). Idempotent."""
        self._file.close()

    def __enter__(self) -> PoseLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _line(fields: Iterable[str]) -> str:
    """One CSV line (the fields are numbers and status words: nothing to quote), ended as
    Python's csv module ends them."""
    return ",".join(fields) + "\r\n"


def read_pose_log(path: Path | str) -> list[FrameResult]:
    """Read a pose log back, one :class:`FrameResult` per row (``pose`` None on a lost row).

    A log with optional columns after ``status`` (:data:`OPTIONAL_COLUMNS`) reads the same. A
    malformed file is a :class:`UserError` naming the file and line.
    """
    return read_pose_log_columns(path)[0]


def read_pose_log_columns(path: Path | str) -> tuple[list[FrameResult], dict[str, list[str]]]:
    """The rows of a pose log and the fields of each optional column it has (name -> one
    string per row, empty where unknown), as in :func:`read_pose_log`."""
    return _read_log(Path(path))[:2]


def read_pose_log_with_meta(path: Path | str) -> tuple[list[FrameResult], dict[str, dict]]:
    """:func:`read_pose_log` and :func:`read_pose_log_meta` of one reading of the file."""
    results, _, meta = _read_log(Path(path))
    return results, meta


def _read_log(path: Path) -> tuple[list[FrameResult], dict[str, list[str]], dict[str, dict]]:
    """The rows, the optional columns' fields and the metadata of the pose log ``path``."""
    lines = _read_text(path).splitlines()
    meta, skip = _split_meta(path, lines)
    reader = csv.reader(lines[skip:])
    header = next(reader, None)
    base = COLUMNS if header is not None and tuple(header[:len(COLUMNS)]) == COLUMNS \
        else LEGACY_COLUMNS
    extra = () if header is None else tuple(header[len(base):])
    if header is None or tuple(header[:len(base)]) != base or not _in_order(extra):
        raise UserError(f"{path}: not a pose log (expected the header {','.join(COLUMNS)}, "
                        f"then optionally some of {','.join(OPTIONAL_COLUMNS)} in that order)")
    results, columns = [], {name: [] for name in extra}
    for line_no, fields in enumerate(reader, start=skip + 2):
        if len(fields) != len(base) + len(extra):
            raise UserError(f"{path}:{line_no}: expected {len(base) + len(extra)} fields, "
                            f"got {len(fields)}")
        results.append(_parse_row(path, line_no, fields[:len(base)]))
        for name, f in zip(extra, fields[len(base):], strict=True):
            columns[name].append(f)
    return results, columns, meta


def _read_text(path: Path) -> str:
    try:
        return path.read_text()
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a pose log (not UTF-8 text)") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read the pose log: {exc.strerror}") from None


def _in_order(names: tuple[str, ...]) -> bool:
    """Whether ``names`` are distinct optional columns in :data:`OPTIONAL_COLUMNS`' order."""
    if not set(names) <= set(OPTIONAL_COLUMNS) or len(set(names)) != len(names):
        return False
    idx = [OPTIONAL_COLUMNS.index(n) for n in names]
    return idx == sorted(idx)


def _parse_row(path: Path, line_no: int, fields: list[str]) -> FrameResult:
    """One row (:data:`COLUMNS` or :data:`LEGACY_COLUMNS`); empty pose fields are NaN, and a
    lost row has no pose (whatever its fields)."""
    n = len(LEGACY_COLUMNS)
    if len(fields) not in (n, len(COLUMNS)):
        raise UserError(f"{path}:{line_no}: expected {len(COLUMNS)} fields, got {len(fields)}")
    status, heights = fields[n - 1], fields[n:]
    if status not in STATUSES:
        raise UserError(f"{path}:{line_no}: unknown status {status!r}")
    if heights and heights[-1] not in HEIGHT_STATUSES:
        raise UserError(f"{path}:{line_no}: unknown height_status {heights[-1]!r}")
    try:
        t_s, frame = float(fields[0]), int(fields[1])
        values = {name: float(f) if f else math.nan
                  for (name, _), f in zip(POSE_COLUMNS, fields[2:n - 1], strict=True)}
        if heights:
            values.update({attr: float(f) if f else math.nan
                           for (_, _, attr), f in zip(HEIGHT_COLUMNS, heights, strict=False)})
            values["height_status"] = heights[-1]
    except ValueError:
        raise UserError(f"{path}:{line_no}: a field is not a number") from None
    pose = None if status == LOST else Pose(t_s, frame, **values)
    return FrameResult(t_s, frame, status, pose)


#: the words of the ``height_status`` column
HEIGHT_STATUSES = ("measured", "assumed", "unknown")
