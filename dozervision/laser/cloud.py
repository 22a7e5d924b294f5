"""A scan's points as an open3d point cloud: outlier removal, ``cloud.ply``, floor alignment.

Everything is in the world frame of SPEC.md, millimetres, Z up out of the floor. open3d is
imported inside the functions that need it (about a second), so only ``reprocess`` writing a
cloud or removing outliers, ``diff --align`` and ``view`` pay for it.

* :func:`point_cloud` - (N, 3) points (and 0..1 RGB) -> ``open3d.geometry.PointCloud``;
* :func:`inlier_mask` - statistical outlier removal (open3d's ``remove_statistical_outlier``):
  a point whose mean distance to its ``neighbours`` nearest points exceeds the cloud's mean of
  that distance by more than ``std_ratio`` standard deviations is an outlier;
* :func:`stage_cloud` - ``cloud.ply`` written by open3d into an :class:`~dozervision.outputs.
  OutputSet` (a temporary path with the ``.ply`` suffix, checked whole, then renamed with the
  set);
* :func:`align_on_floor` / :func:`apply_alignment` - a post-pass height map brought onto a
  pre-pass one on their bare-floor cells (point-to-plane ICP), for a scan camera bumped between
  the two scans;
* :func:`load_view_cloud` / :func:`show` - ``dozervision view``: a ``.ply`` or a height map in
  open3d's desktop viewer (the wheel's offscreen renderer needs a Vulkan library, which a
  headless machine usually lacks, so no picture is rendered without a display).

Alignment on the floor
----------------------
Both maps are turned into clouds (one point per known cell at its centre and height). The
bare floor is what both scans see unchanged: the cells of PRE within ``floor_tol_mm`` of the
floor plane Z = 0, at least ``margin_mm`` from any cell above that band or unknown (the pile's
foot, stones, shadows), where POST is known and within ``floor_tol_mm`` of PRE after their
median offset (a ridge the pass left on the floor is not floor). POST's floor points are then
registered to PRE's by point-to-plane ICP (open3d ``registration_icp`` with
``TransformationEstimationPointToPlane``, PRE's normals from ``estimate_normals``), started
from the median offset along Z. A plane fixes only three of the six degrees of freedom (the
height and the two tilts): the shift along the floor and the turn about Z are not observable
from it, so :func:`apply_alignment` applies only the vertical part of the transform, per cell
(Z of T [x, y, h] at the cell's own X, Y).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dozervision.errors import UserError, full_disk_note

if TYPE_CHECKING:
    from dozervision.laser.heightmap import HeightMap
    from dozervision.outputs import OutputSet

__all__ = [
    "FLOOR_MARGIN_MM",
    "FLOOR_TOL_MM",
    "OUTLIER_NEIGHBOURS",
    "OUTLIER_STD_RATIO",
    "FloorAlignment",
    "ViewCloud",
    "align_on_floor",
    "apply_alignment",
    "display_available",
    "floor_cells",
    "inlier_mask",
    "load_view_cloud",
    "ply_check",
    "point_cloud",
    "show",
    "stage_cloud",
]

#: statistical outlier removal: neighbours per point and the threshold in standard deviations
#: of the mean neighbour distance (open3d's tutorial values)
OUTLIER_NEIGHBOURS = 20
OUTLIER_STD_RATIO = 2.0
#: a bare-floor cell lies within this of the floor (PRE) and of PRE after the offset (POST), mm
FLOOR_TOL_MM = 1.5
#: ... and at least this far from any cell that is not floor, mm
FLOOR_MARGIN_MM = 10.0
#: ICP: largest point-to-point distance of a correspondence after the initial offset, mm
ICP_MAX_DISTANCE_MM = 4.0
ICP_ITERATIONS = 30
#: fewer floor cells than this: no alignment (a UserError)
MIN_FLOOR_CELLS = 500
_PLY_BYTES_PER_POINT = 27  # x y z double, red green blue uchar (binary PLY, open3d's layout)


def point_cloud(points_mm: np.ndarray, rgb: np.ndarray | None = None):
    """An ``open3d.geometry.PointCloud`` of (N, 3) world points (mm), with (N, 3) colours in
    0..1 when given."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.ascontiguousarray(points_mm, dtype=np.float64)))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(rgb, dtype=np.float64))
    return pcd


def inlier_mask(points_mm: np.ndarray, neighbours: int = OUTLIER_NEIGHBOURS,
                std_ratio: float = OUTLIER_STD_RATIO) -> np.ndarray:
    """Which of the (N, 3) points (mm) statistical outlier removal keeps: (N,) bool.

    open3d's ``remove_statistical_outlier(neighbours, std_ratio)``; fewer points than
    ``neighbours + 1`` are all kept.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    if len(pts) <= neighbours:
        return keep
    _, idx = point_cloud(pts).remove_statistical_outlier(int(neighbours), float(std_ratio))
    keep[:] = False
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def ply_check(n_points: int, path: Path):
    """A check of a staged binary PLY of ``n_points`` (open3d reports a failed or short write
    only by its return value, or not at all): its header names that many vertices and the
    file holds them all. ``path``: the final name, for the message."""

    def check(tmp: Path) -> None:
        with open(tmp, "rb") as fh:
            head = fh.read(512)
        end = head.find(b"end_header\n")
        ok = end >= 0 and f"element vertex {n_points}\n".encode() in head[:end] \
            and tmp.stat().st_size >= end + 11 + _PLY_BYTES_PER_POINT * n_points
        if not ok:
            raise UserError(f"{path}: the point cloud was not written whole"
                            f"{full_disk_note(tmp) or ' (open3d wrote a short file)'}")

    return check


def stage_cloud(files: OutputSet, name: str, points_mm: np.ndarray, rgb: np.ndarray) -> None:
    """Stage ``name`` in ``files``: the (N, 3) points (mm) and their 0..1 colours as a binary
    PLY written by open3d (``write_point_cloud`` to the temporary path, which keeps the
    ``.ply`` suffix open3d chooses the format by), checked by :func:`ply_check`."""
    import open3d as o3d

    pcd = point_cloud(points_mm, rgb)
    final = files.path(name)

    def write(tmp: Path) -> None:
        _check_room(final, 512 + _PLY_BYTES_PER_POINT * len(points_mm))
        # open3d's PLY writer prints a line per vertex it fails to write (a full disk) straight
        # to the error stream: the check below says it once instead
        with _stderr_silenced():
            ok = o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False,
                                          print_progress=False)
        if not ok:
            raise UserError(f"{final}: cannot write the point cloud{full_disk_note(tmp)}")

    files.write_with(name, write, check=ply_check(len(points_mm), final))


def _check_room(path: Path, n_bytes: int) -> None:
    """A UserError naming ``path`` when its file system has less than ``n_bytes`` free."""
    try:
        st = os.statvfs(path.parent)
    except OSError:
        return
    if st.f_bavail * st.f_frsize < n_bytes:
        raise UserError(f"{path}: cannot write (no space left on the device: the point "
                        f"cloud needs {n_bytes / 1e6:.1f} MB)")


@contextlib.contextmanager
def _stderr_silenced() -> Iterator[None]:
    """File descriptor 2 sent to /dev/null for the block (what a C library prints there)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
        finally:
            os.close(null)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


# --------------------------------------------------------------------------------------------
# Alignment on the bare floor


@dataclasses.dataclass(frozen=True)
class FloorAlignment:
    """POST registered onto PRE on their bare floor.

    ``transform``: 4x4 world -> world (mm), applied to POST's points; ``floor_cells``: cells
    used; ``offset_mm``: the initial median offset POST - PRE along Z; ``fitness``: share of
    POST's floor points with a correspondence in the last ICP iteration; ``before_rms_mm`` and
    ``after_rms_mm``: RMS of POST - PRE over the floor cells before and after (the vertical
    part applied, :func:`apply_alignment`); ``tilt_deg``:
    the transform's tilt of the floor; ``lift_mm``: its vertical correction at the floor
    cells' centroid.
    """

    transform: np.ndarray
    floor_cells: int
    offset_mm: float
    fitness: float
    before_rms_mm: float
    after_rms_mm: float
    tilt_deg: float
    lift_mm: float

    def as_dict(self) -> dict:
        """JSON-ready: the transform as nested lists, mm and degrees."""
        return {"transform": [[float(v) for v in row] for row in self.transform],
                "floor_cells": self.floor_cells, "offset_mm": self.offset_mm,
                "fitness": self.fitness, "before_rms_mm": self.before_rms_mm,
                "after_rms_mm": self.after_rms_mm, "tilt_deg": self.tilt_deg,
                "lift_mm": self.lift_mm}


def floor_cells(pre: HeightMap, post: HeightMap, floor_tol_mm: float = FLOOR_TOL_MM,
                margin_mm: float = FLOOR_MARGIN_MM) -> tuple[np.ndarray, float]:
    """The bare-floor cells of two maps on one grid (see the module's description): (ny, nx)
    bool, and the median offset POST - PRE over PRE's floor (mm)."""
    from scipy import ndimage

    flat = pre.known & (np.abs(np.nan_to_num(pre.height_mm, nan=np.inf)) <= floor_tol_mm)
    r = int(np.ceil(margin_mm / pre.cell_mm))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disk = (xx * xx + yy * yy) <= r * r
    core = ndimage.binary_erosion(flat, structure=disk, border_value=1)
    both = core & post.known
    if not both.any():
        return both, 0.0
    d = post.height_mm - pre.height_mm
    offset = float(np.median(d[both]))
    return both & (np.abs(d - offset) <= floor_tol_mm), offset


def _cell_points(hm: HeightMap, mask: np.ndarray) -> np.ndarray:
    xs, ys = hm.centres()
    return np.column_stack([xs[mask], ys[mask], hm.height_mm[mask]])


def align_on_floor(pre: HeightMap, post: HeightMap, floor_tol_mm: float = FLOOR_TOL_MM,
                   margin_mm: float = FLOOR_MARGIN_MM) -> FloorAlignment:
    """Register POST onto PRE on their bare-floor cells by point-to-plane ICP.

    Both maps must be on one grid (the caller checks). Too few floor cells
    (:data:`MIN_FLOOR_CELLS`) is a UserError: the scans share no bare floor to align on.
    """
    import open3d as o3d

    mask, offset = floor_cells(pre, post, floor_tol_mm, margin_mm)
    n = int(mask.sum())
    if n < MIN_FLOOR_CELLS:
        raise UserError(f"only {n} bare-floor cells known in both maps (within "
                        f"{floor_tol_mm:g} mm of the floor, {margin_mm:g} mm from anything "
                        f"else; {MIN_FLOOR_CELLS} needed): nothing to align on")
    src = point_cloud(_cell_points(post, mask))
    dst = point_cloud(_cell_points(pre, mask))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * pre.cell_mm, max_nn=30))
    dst.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    init = np.eye(4)
    init[2, 3] = -offset
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, ICP_MAX_DISTANCE_MM, init,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=ICP_ITERATIONS))
    t = np.array(reg.transformation, dtype=np.float64)
    pts = _cell_points(post, mask)
    after = pts @ t[2, :3] + t[2, 3] - pre.height_mm[mask]
    before = pts[:, 2] - pre.height_mm[mask]
    centroid = pts.mean(axis=0)
    lift = float((t[2, :3] @ centroid + t[2, 3]) - centroid[2])
    tilt = float(np.degrees(np.arccos(np.clip(t[2, 2], -1.0, 1.0))))
    return FloorAlignment(t, n, offset, float(reg.fitness), _rms(before), _rms(after), tilt,
                          lift)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(a * a)))


def apply_alignment(hm: HeightMap, alignment: FloorAlignment) -> HeightMap:
    """``hm`` with every known cell's height replaced by Z of ``transform @ [x, y, h, 1]`` at
    its own centre (the vertical part of the alignment: see the module's description)."""
    xs, ys = hm.centres()
    t = alignment.transform
    h = t[2, 0] * xs + t[2, 1] * ys + t[2, 2] * hm.height_mm + t[2, 3]
    return dataclasses.replace(hm, height_mm=np.where(hm.known, h, np.nan))


# --------------------------------------------------------------------------------------------
# Viewing


@dataclasses.dataclass(frozen=True, eq=False)
class ViewCloud:
    """What ``dozervision view`` shows: the points (N, 3) world mm, their 0..1 colours and a
    one-line description of where they came from."""

    points_mm: np.ndarray
    rgb: np.ndarray
    what: str

    def summary(self) -> str:
        """Points, and the extent in X, Y, Z (mm)."""
        lo, hi = self.points_mm.min(axis=0), self.points_mm.max(axis=0)
        return (f"{self.what}: {len(self.points_mm)} points, X {lo[0]:.1f}..{hi[0]:.1f}, "
                f"Y {lo[1]:.1f}..{hi[1]:.1f}, Z {lo[2]:.2f}..{hi[2]:.2f} mm")


def load_view_cloud(path: str | os.PathLike) -> ViewCloud:
    """A ``.ply`` point cloud (``cloud.ply`` of ``reprocess``, or any PLY with points), or a
    height map ``.npz`` (its known cells at their centres), coloured by height unless the PLY
    has colours. A missing file, another kind of file, a PLY open3d cannot read or one without
    points: one-line UserError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: not found" if not path.exists() else
                        f"{path}: not a file")
    suffix = path.suffix.lower()
    from dozervision.laser.heightmap_files import height_colours

    if suffix == ".npz":
        from dozervision.laser.heightmap_files import cloud_points, load_npz

        hm = load_npz(path)
        pts = cloud_points(hm)
        if not len(pts):
            raise UserError(f"{path}: the height map has no known cell to show")
        return ViewCloud(pts, height_colours(pts[:, 2]), f"{path} (height map)")
    if suffix != ".ply":
        raise UserError(f"{path}: expected a .ply point cloud or a .npz height map")
    import open3d as o3d

    _check_ply_size(path)
    with _stderr_silenced():  # a broken file: the reader prints its complaints there
        pcd = o3d.io.read_point_cloud(str(path), format="ply")
    pts = np.asarray(pcd.points, dtype=np.float64)
    if not len(pts):
        raise UserError(f"{path}: no points could be read (an empty PLY)")
    rgb = (np.asarray(pcd.colors, dtype=np.float64) if pcd.has_colors()
           else height_colours(pts[:, 2]))
    return ViewCloud(pts, rgb, f"{path} (point cloud)")


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


def _check_ply_size(path: Path) -> None:
    """A UserError unless ``path`` starts like a PLY and, if binary with fixed-size vertices,
    holds every vertex its header announces (open3d reads a cut-short file as zeros)."""
    with open(path, "rb") as fh:
        head = fh.read(4096)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        raise UserError(f"{path}: not a PLY file (no 'ply' ... 'end_header' header)")
    lines = head[:end].decode("ascii", "replace").splitlines()
    if not any(ln.startswith("format binary") for ln in lines):
        return
    n, size, element = 0, 0, None
    for ln in lines:
        words = ln.split()
        if words[:1] == ["element"] and len(words) == 3:
            element = words[1]
            n = int(words[2]) if element == "vertex" and words[2].isdigit() else n
        elif words[:1] == ["property"] and element == "vertex":
            if len(words) != 3 or words[1] not in _PLY_SIZES:
                return  # list properties: no fixed size to check
            size += _PLY_SIZES[words[1]]
    need = end + len("end_header\n") + n * size
    if path.stat().st_size < need:
        raise UserError(f"{path}: cut short: its header announces {n} points of {size} bytes, "
                        f"the file holds {path.stat().st_size} of {need} bytes")


def display_available() -> bool:
    """Whether a desktop window can be opened (an X11 or Wayland display is set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def show(cloud: ViewCloud, title: str) -> None:
    """Open open3d's desktop viewer on the cloud (returns when its window is closed). No
    display: a UserError. Mouse: drag to turn, wheel to zoom; keys as in open3d (H: help)."""
    if not display_available():
        raise UserError("no display to open the viewer on (DISPLAY and WAYLAND_DISPLAY are "
                        "not set): run it on the desktop, or look at heightmap.png")
    import open3d as o3d

    o3d.visualization.draw_geometries([point_cloud(cloud.points_mm, cloud.rgb)],
                                      window_name=title, width=1280, height=800)
