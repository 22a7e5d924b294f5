"""The pose log: one CSV row per tracker frame, written and flushed as it happens.

Columns (units in the names; world frame of the rig, mm; heading in degrees from +X towards
+Y, A.17): ``t_s,frame,x_c_mm,y_c_mm,x_b_mm,y_b_mm,heading_deg,v_b_mm_s,x_a_mm,status``.
A ``lost`` row has empty pose fields (never a stale pose); ``v_b_mm_s`` is empty on the first
frame of a run of found frames (no backward difference).

A row is a :class:`~dozervision.tracking.tracker.FrameResult`: :func:`format_row` writes one,
:func:`read_pose_log` gives them back (with the :class:`~dozervision.tracking.tracker.Pose`
of every found frame, without the target fits and search region the log does not hold).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path

from dozervision.errors import UserError
from dozervision.streams import LineFile
from dozervision.tracking.tracker import LOST, STATUSES, FrameResult, Pose

#: the pose's columns and the decimals they are written with (mm to 1 um, heading to 1e-4 deg)
POSE_COLUMNS = (("x_c_mm", 3), ("y_c_mm", 3), ("x_b_mm", 3), ("y_b_mm", 3), ("heading_deg", 4),
                ("v_b_mm_s", 2), ("x_a_mm", 3))
COLUMNS = ("t_s", "frame", *(name for name, _ in POSE_COLUMNS), "status")


def _num(x: float, digits: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def format_row(result: FrameResult) -> list[str]:
    """The CSV fields of one frame (time to 1 us; the pose as :data:`POSE_COLUMNS` says)."""
    p = result.pose
    row = [f"{result.t_s:.6f}", str(result.frame)]
    if p is None:
        return row + [""] * len(POSE_COLUMNS) + [result.status]
    return row + [_num(getattr(p, name), digits) for name, digits in POSE_COLUMNS] + [
        result.status]


class PoseLogWriter:
    """Appends one row per frame to a CSV file, in the kernel at once, so a crash loses nothing.

    The log is a stream (:class:`dozervision.streams.LineFile`): written where it is named
    from its header on (so it can be followed while the tracker runs), after the path has been
    checked. A write that fails (a full disk) is a :class:`UserError` naming the file; the rows
    before it stay, whole (a torn row is cut off again).
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._file = LineFile(self.path, "the pose log")
        try:
            self._file.append(_line(COLUMNS))
        except UserError:
            self._file.close()
            self.path.unlink(missing_ok=True)  # not even the header fits: leave no empty log
            raise

    def write(self, result: FrameResult) -> None:
        self._file.append(_line(format_row(result)))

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

    A malformed file is a :class:`UserError` naming the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read the pose log: {exc.strerror}") from None
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None or tuple(header) != COLUMNS:
        raise UserError(f"{path}: not a pose log (expected the header {','.join(COLUMNS)})")
    return [_parse_row(path, line_no, fields) for line_no, fields in enumerate(reader, start=2)]


def _parse_row(path: Path, line_no: int, fields: list[str]) -> FrameResult:
    """One row; empty pose fields are NaN, and a lost row has no pose (whatever its fields)."""
    if len(fields) != len(COLUMNS):
        raise UserError(f"{path}:{line_no}: expected {len(COLUMNS)} fields, got {len(fields)}")
    status = fields[-1]
    if status not in STATUSES:
        raise UserError(f"{path}:{line_no}: unknown status {status!r}")
    try:
        t_s, frame = float(fields[0]), int(fields[1])
        values = {name: float(f) if f else math.nan
                  for (name, _), f in zip(POSE_COLUMNS, fields[2:-1], strict=True)}
    except ValueError:
        raise UserError(f"{path}:{line_no}: a field is not a number") from None
    pose = None if status == LOST else Pose(t_s, frame, **values)
    return FrameResult(t_s, frame, status, pose)
