"""The pose log: one CSV row per tracker frame, written and flushed as it happens.

Columns (units in the names; world frame of the rig, mm; heading in degrees from +X towards
+Y, A.17): ``t_s,frame,x_c_mm,y_c_mm,x_b_mm,y_b_mm,heading_deg,v_b_mm_s,x_a_mm,status``.
A ``lost`` row has empty pose fields (never a stale pose); ``v_b_mm_s`` is empty on the first
frame of a run of found frames (no backward difference).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from dozervision.errors import UserError
from dozervision.tracking.tracker import FrameResult

COLUMNS = (
    "t_s", "frame", "x_c_mm", "y_c_mm", "x_b_mm", "y_b_mm", "heading_deg", "v_b_mm_s", "x_a_mm",
    "status",
)
STATUSES = ("tracked", "reacquired", "lost")


def _num(x: float, digits: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def format_row(result: FrameResult) -> list[str]:
    """The CSV fields of one frame (mm to 1 um, heading to 1e-4 deg, time to 1 us)."""
    p = result.pose
    row = [f"{result.t_s:.6f}", str(result.frame)]
    if p is None:
        return row + [""] * 7 + [result.status]
    return row + [
        _num(p.x_c_mm, 3), _num(p.y_c_mm, 3), _num(p.x_b_mm, 3), _num(p.y_b_mm, 3),
        _num(p.heading_deg, 4), _num(p.v_b_mm_s, 2), _num(p.x_a_mm, 3), result.status,
    ]


class PoseLogWriter:
    """Appends one row per frame to a CSV file and flushes it, so a crash loses nothing."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh: TextIO = open(self.path, "w", newline="")  # noqa: SIM115 (kept open)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write the pose log: {exc.strerror}") from None
        self._csv = csv.writer(self._fh)
        self._csv.writerow(COLUMNS)
        self._fh.flush()

    def write(self, result: FrameResult) -> None:
        self._csv.writerow(format_row(result))
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> PoseLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class LogRow:
    """One parsed pose-log row; pose fields are NaN on a lost frame."""

    t_s: float
    frame: int
    x_c_mm: float
    y_c_mm: float
    x_b_mm: float
    y_b_mm: float
    heading_deg: float
    v_b_mm_s: float
    x_a_mm: float
    status: str


def read_pose_log(path: Path | str) -> list[LogRow]:
    """Read a pose log; a malformed file is a :class:`UserError` naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read the pose log: {exc.strerror}") from None
    reader = csv.reader(text.splitlines())
    header = next(reader, None)
    if header is None or tuple(header) != COLUMNS:
        raise UserError(f"{path}: not a pose log (expected the header {','.join(COLUMNS)})")
    rows = []
    for line_no, fields in enumerate(reader, start=2):
        if len(fields) != len(COLUMNS):
            raise UserError(f"{path}:{line_no}: expected {len(COLUMNS)} fields, got {len(fields)}")
        status = fields[-1]
        if status not in STATUSES:
            raise UserError(f"{path}:{line_no}: unknown status {status!r}")
        try:
            nums = [float(f) if f else math.nan for f in fields[2:9]]
            rows.append(LogRow(float(fields[0]), int(fields[1]), *nums, status))
        except ValueError:
            raise UserError(f"{path}:{line_no}: a field is not a number") from None
    return rows
