"""``dozervision aux``'s work: the profile variables at every pose of a pose log, into aux.csv.

aux.csv is the pose log with the columns of :data:`AUX_COLUMNS` appended (and ``z_b_mm,
z_c_mm`` with a post-pass map): one row per pose-log row, lost rows lost (empty variables,
flags 0), NaN written as an empty field. Columns of an earlier run on the input log are
replaced, never duplicated.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dozervision.config import default_rig, load_rig
from dozervision.errors import UserError
from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import load_npz
from dozervision.outputs import check_outputs, write_bytes, write_text
from dozervision.profile.variables import (
    VARIABLES,
    PoseArrays,
    ProfileArrays,
    RobotGeometry,
    post_heights,
    profile_variables,
)
from dozervision.tracking.poselog import (
    COLUMNS,
    format_row,
    log_placement,
    meta_lines,
    read_pose_log_with_meta,
)

#: the columns aux.csv appends to the pose log (``z_b_mm, z_c_mm`` follow with a post map)
AUX_COLUMNS = (*VARIABLES, "known_min", "flags")
POST_COLUMNS = ("z_b_mm", "z_c_mm")

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class AuxSummary:
    """What a run did: rows written, rows with a pose, and per variable the rows it is known
    in (name -> count); the output path."""

    output: Path
    rows: int
    found: int
    known: dict[str, int]
    plot: Path | None = None
    #: one line each: the pose log's and a map's floor poses from different board placements
    warnings: tuple[str, ...] = ()


def _mm(x: float) -> str:
    if not math.isfinite(x):
        return ""
    text = f"{x:.3f}"
    return "0.000" if text == "-0.000" else text


def _covers_any(hm: HeightMap, poses: PoseArrays) -> bool:
    x0, x1, y0, y1 = hm.extent
    ok = ~poses.lost
    inside = ((poses.x_b_mm >= x0) & (poses.x_b_mm <= x1) & (poses.y_b_mm >= y0)
              & (poses.y_b_mm <= y1)) | ((poses.x_c_mm >= x0) & (poses.x_c_mm <= x1)
                                         & (poses.y_c_mm >= y0) & (poses.y_c_mm <= y1))
    return bool(np.any(ok & inside))


def aux_fields(prof: ProfileArrays, i: int) -> list[str]:
    """The :data:`AUX_COLUMNS` fields of pose ``i``: heights to 1 um, NaN empty."""
    km = float(prof.known_min[i])
    return [_mm(float(prof.values[n][i])) for n in VARIABLES] + [
        "" if not math.isfinite(km) else f"{km:.4f}", str(int(prof.flags[i]))]


def aux_csv_text(results: list, prof: ProfileArrays,
                 post: tuple[np.ndarray, np.ndarray] | None, meta: dict | None = None) -> str:
    """The text of aux.csv for the pose-log rows ``results`` and their variables, after the
    pose log's metadata lines ``meta``."""
    header = [*COLUMNS, *AUX_COLUMNS, *(POST_COLUMNS if post is not None else ())]
    lines = [*meta_lines(meta), ",".join(header)]
    for i, r in enumerate(results):
        row = format_row(r) + aux_fields(prof, i)
        if post is not None:
            row += [_mm(float(post[0][i])), _mm(float(post[1][i]))]
        lines.append(",".join(row))
    return "\r\n".join(lines) + "\r\n"


def run_aux(heightmap: PathLike, poses: PathLike, output: PathLike, *,
            post: PathLike | None = None, regions: str = "rotated",
            rig: PathLike | None = None, method: str = "auto",
            plot: PathLike | None = None) -> AuxSummary:
    """Compute the variables at every pose of the pose log ``poses`` on the pre-pass map
    ``heightmap`` (and z_b, z_c on ``post``) and write ``output`` (aux.csv) safely.
    ``method``: the region sums' method (:data:`dozervision.profile.variables.METHODS`);
    ``plot``: also write this PNG (:func:`dozervision.profile.plot.aux_plot_png`).

    Raises :class:`UserError` (one line naming the file) for a malformed or unreadable input,
    a map whose grid covers none of the poses, or an output that cannot be written.
    """
    check_outputs([output, plot], [heightmap, poses, post, rig])
    geometry = RobotGeometry.from_rig(default_rig() if rig is None else load_rig(rig))
    results, meta = read_pose_log_with_meta(poses)
    if not results:
        raise UserError(f"{poses}: the pose log has no rows")
    pa = PoseArrays.from_results(results)
    if np.all(pa.lost):
        raise UserError(f"{poses}: no row of the pose log has a pose (every frame lost)")
    pre = load_npz(heightmap)
    maps = [(heightmap, pre)]
    post_map = None
    if post is not None:
        post_map = load_npz(post)
        maps.append((post, post_map))
    for path, hm in maps:
        if not _covers_any(hm, pa):
            x0, x1, y0, y1 = hm.extent
            raise UserError(f"{path}: the height map's grid (X {x0:g}..{x1:g} mm, Y {y0:g}.."
                            f"{y1:g} mm) covers none of the poses of {poses}")
    prof = profile_variables(pre, pa, geometry, regions, method)
    z = post_heights(post_map, pa, geometry, regions, method) if post_map is not None else None
    png = None
    if plot is not None:  # drawn before anything is written: a failure leaves no aux.csv
        from dozervision.profile.plot import aux_plot_png

        png = aux_plot_png(pre, pa, prof, geometry, regions, z)
    write_text(output, aux_csv_text(results, prof, z, meta))
    if png is not None:
        write_bytes(plot, png)  # type: ignore[arg-type]
    known = {n: int(np.count_nonzero(np.isfinite(prof.values[n]))) for n in VARIABLES}
    return AuxSummary(Path(output), len(results), int(np.count_nonzero(~pa.lost)), known,
                      None if plot is None else Path(plot), _placement_warnings(poses, meta, maps))


def _placement_warnings(poses: PathLike, meta: dict, maps: list) -> tuple[str, ...]:
    """One line per map whose floor board placement differs from the pose log's (the two
    are then not in one world frame; nothing when either records none)."""
    from dozervision.camera.files import placement_warning
    from dozervision.laser.heightmap_files import load_placement

    mine = log_placement(meta)
    lines = (placement_warning(load_placement(path), str(path), mine, str(poses))
             for path, _ in maps)
    return tuple(line for line in lines if line is not None)
