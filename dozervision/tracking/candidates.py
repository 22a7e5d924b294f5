"""The candidates log (``dozervision track --candidates FILE.csv``): every blob each frame's
search looked at, its shape, its circle fit and why it was not a target.

One row per candidate per frame, written as it happens (a :class:`dozervision.streams.LineFile`
like the pose log). The candidates are those of a search of the frame's region (its ROI, the
full frame after a lost one) by :func:`dozervision.tracking.targets.survey`: the same checks
as the tracker's, so a frame of a pass where the pair is never found says why.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dozervision.errors import UserError
from dozervision.streams import LineFile
from dozervision.tracking.targets import Candidate, survey
from dozervision.tracking.tracker import FrameResult, TrackerModel

__all__ = ["COLUMNS", "TARGET", "CandidatesWriter", "frame_candidates"]

COLUMNS = ("frame", "t_s", "u_px", "v_px", "major_px", "minor_px", "angle_deg", "axis_ratio",
           "fill", "kind", "expected_px", "radius_mm", "residual_mm", "tilt_deg", "reason")
TARGET = "target"  #: the reason column of the pose's two targets


def frame_candidates(model: TrackerModel, grey: np.ndarray, result: FrameResult
                     ) -> list[Candidate]:
    """The candidates of ``result``'s frame ``grey``, searched in its region; the two the pose
    was measured from get reason :data:`TARGET`, other targets found "unpaired"."""
    u0, v0, u1, v1 = result.roi or model.full_frame
    found = survey(grey[v0:v1, u0:u1], (u0, v0), model.finder, model.fixed_level)
    pose = result.pose
    pair = [] if pose is None else [f.ellipse for f in (pose.large, pose.small) if f]
    out = []
    for c in found:
        if not c.reason:
            mine = any(abs(c.ellipse.u_px - e.u_px) + abs(c.ellipse.v_px - e.v_px) < 3.0
                       for e in pair)
            c = Candidate(c.kind, c.ellipse, c.axis_ratio, c.fill, c.expected_px,
                          TARGET if mine else "unpaired", c.radius_mm, c.residual_mm,
                          c.tilt_deg)
        out.append(c)
    return out


def _num(x: float, digits: int) -> str:
    return "" if not math.isfinite(x) else f"{x:.{digits}f}"


def format_rows(result: FrameResult, candidates: list[Candidate]) -> list[list[str]]:
    """The CSV fields of a frame's candidates."""
    rows = []
    for c in candidates:
        e = c.ellipse
        rows.append([str(result.frame), f"{result.t_s:.6f}", _num(e.u_px, 3), _num(e.v_px, 3),
                     _num(e.major_px, 2), _num(e.minor_px, 2), _num(e.angle_deg, 1),
                     _num(c.axis_ratio, 3), _num(c.fill, 3), c.kind, _num(c.expected_px, 2),
                     _num(c.radius_mm, 3), _num(c.residual_mm, 3), _num(c.tilt_deg, 2),
                     c.reason])
    return rows


class CandidatesWriter:
    """Appends every frame's candidate rows to a CSV file, as the pose log does its rows."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._file = LineFile(self.path, "the candidates log")
        try:
            self._file.append(",".join(COLUMNS) + "\r\n")
        except UserError:
            self._file.close()
            self.path.unlink(missing_ok=True)
            raise

    def write(self, result: FrameResult, candidates: list[Candidate]) -> None:
        rows = format_rows(result, candidates)
        if rows:
            self._file.append("".join(",".join(r) + "\r\n" for r in rows))

    def close(self) -> None:
        self._file.close()
