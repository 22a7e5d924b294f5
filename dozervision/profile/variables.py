"""The material-profile variables at the robot pose (thesis A.7, A.31-A.41, Eq. 3.9; SPEC 6).

World frame of SPEC.md throughout: mm, Z up; the heading in degrees from +X towards +Y (A.17).
At a pose (blade point x_b, y_b; heading; robot centre x_c, y_c) each variable is the mean height
of a rectangle the pose defines. With ``u`` the unit vector along the heading and ``n`` the one
to its left (``u`` turned +90 deg):

========== ======================================= ================= =====================
variable   centre                                  across (along n)  along (along u)
========== ======================================= ================= =====================
h_b        (x_b, y_b)                              w_b               2 eps
h_r_l      (x_b, y_b) + (w_b + w_r)/2 n            w_r               2 eps
h_r_r      (x_b, y_b) - (w_b + w_r)/2 n            w_r               2 eps
h_a        (x_b, y_b) + delta_a u                  w_b               2 eps
h_c        (x_c, y_c)                              robot width       2 eps
========== ======================================= ================= =====================

``h_r = (h_r_l + h_r_r) / 2`` and ``h_dr = h_r - h_b``. These rotated rectangles are the default
form (``"rotated"``). The thesis's own form (``"thesis"``, A.39-A.41) keeps each region's centre
but takes X within +-eps of it and Y between the Y of the two ends of its across line: an
axis-aligned rectangle of width ``across * |cos(heading)|``, equal to the rotated one only at
heading 0 (and empty at +-90 deg).

A region's mean is the area-weighted mean of the known cells it overlaps, the weight being the
exact overlap area of the rectangle with the cell (cells outside the map are unknown). Measured
and filled cells both count; :class:`ProfileArrays` reports, per region, the share of its area
that was known and the share that was filled. A region with less than ``min_known_share`` of its
area known gives NaN and its "too little known area" bit; h_a with x_a past the removal edge
(world X beyond ``removal_edge_x_mm``, the end of the task space, mode 7) gives NaN and its
"past the removal edge" bit; a lost pose (any coordinate NaN) gives NaN for all and no bit. The
bits are :class:`dozervision.link.protocol.ProfileValid`'s, the PROFILE message's ``valid_mask``.

The overlap areas are exact: for a counter-clockwise polygon P and a cell [X0, X1] x [Y0, Y1],
area(P n cell) = -sum over the edges of the oriented integral over the edge's X (clipped to
[X0, X1]) of clamp(y(x), Y0, Y1) - Y0 (Green's theorem; the upper edges run towards -X). Along an
edge y(x) is linear, and the integral of a clamped linear function is closed-form, so every cell
of every region of every pose is evaluated at once with numpy (in chunks of poses).

Two methods give these sums (``method=``): ``"exact"``, the cell-by-cell overlap areas above
(work ~ the cells of each region's bounding box), and ``"fast"``
(:mod:`dozervision.profile.fast`: prefix tables of the map, integrated along each region's
edges by Green's theorem; work ~ the grid lines the edges cross). Both are exact up to rounding
(measured: the fast method within 1e-8 mm of the exact one at any heading, see
docs/profile-variables.md), so ``"auto"`` (the default) is the fast method, except for a few
poses (under 64) on a bare :class:`HeightMap`, where building the tables would cost more than
the exact sums. A function given a :class:`HeightMap` with the fast method builds the map's
tables on each call (~0.1 s); build them once with :func:`prepare` (a
:class:`~dozervision.profile.fast.ProfileTables`) and pass that instead for many calls (a live
run).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Union

import numpy as np

from dozervision.link.protocol import (
    PROFILE_PAST_EDGE_SHIFT,
    PROFILE_SPARSE_SHIFT,
    Profile,
    ProfileValid,
)

if TYPE_CHECKING:
    from dozervision.config import RigConfig
    from dozervision.laser.heightmap import GridSpec, HeightMap
    from dozervision.profile.fast import ProfileTables
    from dozervision.tracking.tracker import FrameResult, Pose

#: a height map, or its fast-method tables (:func:`prepare`)
MapSource = Union["HeightMap", "ProfileTables"]

#: the variables in the PROFILE message's order (bit k of ``valid_mask`` is the k-th)
VARIABLES: tuple[str, ...] = (
    "h_a_mm", "h_b_mm", "h_c_mm", "h_r_l_mm", "h_r_r_mm", "h_r_mm", "h_dr_mm",
)
#: the variables that are the mean of a region of their own (h_r, h_dr are derived)
REGION_VARIABLES: tuple[str, ...] = VARIABLES[:5]
#: the region forms: rotated rectangles (default) or the thesis's axis-aligned form
REGION_FORMS: tuple[str, ...] = ("rotated", "thesis")
#: the methods of the region sums: ``auto`` (the default: ``fast``), ``exact``, ``fast``
METHODS: tuple[str, ...] = ("auto", "exact", "fast")

#: elements (poses x edges x cells) evaluated at once; bounds the working memory (~0.3 GB)
_CHUNK_ELEMENTS = 2_000_000
#: a known share this close below the threshold still counts as enough (rounding of areas)
_SHARE_TOLERANCE = 1e-9

_BIT = {name: int(ProfileValid[name[:-3].upper()]) for name in VARIABLES}


@dataclass(frozen=True)
class RobotGeometry:
    """The lengths the regions are built from (mm) and the rules that make a variable known.

    ``blade_width_mm`` w_b, ``ridge_width_mm`` w_r, ``delta_a_mm`` (x_a = x_b + delta_a along
    the heading), ``robot_width_mm`` (h_c's width), ``epsilon_mm`` (half-length of every region
    along the heading); ``min_known_share`` (0..1] of a region's area must have a height;
    ``removal_edge_x_mm``: world X of the removal edge, past which h_a is undefined.
    """

    blade_width_mm: float
    ridge_width_mm: float
    delta_a_mm: float
    robot_width_mm: float
    epsilon_mm: float
    min_known_share: float = 0.5
    removal_edge_x_mm: float = math.inf

    def __post_init__(self) -> None:
        for name in ("blade_width_mm", "ridge_width_mm", "delta_a_mm", "robot_width_mm",
                     "epsilon_mm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive length in mm, got {value}")
        if not 0 < self.min_known_share <= 1:
            raise ValueError(f"min_known_share must be in (0, 1], got {self.min_known_share}")
        if math.isnan(self.removal_edge_x_mm):
            raise ValueError("removal_edge_x_mm must not be NaN")

    @classmethod
    def from_rig(cls, rig: RigConfig) -> RobotGeometry:
        """The rig's ``[robot]`` lengths; the removal edge at ``[heightmap] x_max`` (the end of
        the task space along world X)."""
        rb = rig.robot
        return cls(rb.blade_width_mm, rb.ridge_width_mm, rb.delta_a_mm, rb.robot_width_mm,
                   rb.epsilon_mm, rb.min_known_share, rig.heightmap.x_max_mm)


@dataclass(frozen=True, eq=False)
class PoseArrays:
    """Poses as arrays, each (P,) float64: blade point ``x_b_mm, y_b_mm``, ``heading_deg``,
    robot centre ``x_c_mm, y_c_mm`` (world frame, mm, deg). A pose with any NaN is lost."""

    x_b_mm: np.ndarray
    y_b_mm: np.ndarray
    heading_deg: np.ndarray
    x_c_mm: np.ndarray
    y_c_mm: np.ndarray

    def __post_init__(self) -> None:
        arrays = [np.atleast_1d(np.asarray(getattr(self, f), dtype=np.float64))
                  for f in _POSE_FIELDS]
        shape = arrays[0].shape
        if len(shape) != 1 or any(a.shape != shape for a in arrays):
            raise ValueError("pose arrays must all be 1-D and of one length")
        for f, a in zip(_POSE_FIELDS, arrays, strict=True):
            a = a.copy()
            a.setflags(write=False)
            object.__setattr__(self, f, a)

    def __len__(self) -> int:
        return int(self.x_b_mm.size)

    @property
    def lost(self) -> np.ndarray:
        """(P,) bool: poses with a coordinate that is not finite."""
        stacked = np.stack([getattr(self, f) for f in _POSE_FIELDS])
        return ~np.all(np.isfinite(stacked), axis=0)

    @classmethod
    def from_poses(cls, poses: Iterable[Pose | None]) -> PoseArrays:
        """From tracker poses; None (a lost frame) becomes a lost pose."""
        rows = [(p.x_b_mm, p.y_b_mm, p.heading_deg, p.x_c_mm, p.y_c_mm) if p is not None
                else (math.nan,) * 5 for p in poses]
        cols = np.array(rows, dtype=np.float64).reshape(-1, 5).T
        return cls(*cols)

    @classmethod
    def from_results(cls, results: Sequence[FrameResult]) -> PoseArrays:
        """From tracker frame results (a pose log read back): lost frames stay lost."""
        return cls.from_poses(r.pose for r in results)


_POSE_FIELDS = ("x_b_mm", "y_b_mm", "heading_deg", "x_c_mm", "y_c_mm")


@dataclass(frozen=True, eq=False)
class Rects:
    """Rectangles, each (P,) float64: centre (``cx``, ``cy``) mm, unit axis ``(ux, uy)`` (the
    along direction; across is it turned +90 deg), half-lengths ``half_along``, ``half_across``
    mm."""

    cx: np.ndarray
    cy: np.ndarray
    ux: np.ndarray
    uy: np.ndarray
    half_along: np.ndarray
    half_across: np.ndarray

    @property
    def area(self) -> np.ndarray:
        """(P,) mm^2."""
        return 4.0 * self.half_along * self.half_across

    def corners(self) -> np.ndarray:
        """(P, 4, 2) corners, counter-clockwise, mm."""
        signs = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64)
        a = signs[None, :, 0] * self.half_along[:, None]
        c = signs[None, :, 1] * self.half_across[:, None]
        x = self.cx[:, None] + a * self.ux[:, None] - c * self.uy[:, None]
        y = self.cy[:, None] + a * self.uy[:, None] + c * self.ux[:, None]
        return np.stack([x, y], axis=-1)


def regions(poses: PoseArrays, geometry: RobotGeometry, form: str = "rotated") -> dict[str, Rects]:
    """The rectangle of every region variable at every pose (lost poses give NaN rectangles).

    ``form``: ``"rotated"`` (the pose's rectangles) or ``"thesis"`` (A.39-A.41's axis-aligned
    form, see the module docstring).
    """
    if form not in REGION_FORMS:
        raise ValueError(f"regions must be one of {REGION_FORMS}, got {form!r}")
    g = geometry
    th = np.radians(poses.heading_deg)
    ux, uy = np.cos(th), np.sin(th)
    nx, ny = -uy, ux
    side = (g.blade_width_mm + g.ridge_width_mm) / 2
    centres = {
        "h_a_mm": (poses.x_b_mm + g.delta_a_mm * ux, poses.y_b_mm + g.delta_a_mm * uy,
                   g.blade_width_mm),
        "h_b_mm": (poses.x_b_mm, poses.y_b_mm, g.blade_width_mm),
        "h_c_mm": (poses.x_c_mm, poses.y_c_mm, g.robot_width_mm),
        "h_r_l_mm": (poses.x_b_mm + side * nx, poses.y_b_mm + side * ny, g.ridge_width_mm),
        "h_r_r_mm": (poses.x_b_mm - side * nx, poses.y_b_mm - side * ny, g.ridge_width_mm),
    }
    eps = np.full(len(poses), g.epsilon_mm)
    out = {}
    for name, (cx, cy, across) in centres.items():
        if form == "rotated":
            out[name] = Rects(cx, cy, ux, uy, eps, np.full(len(poses), across / 2))
        else:
            out[name] = Rects(cx, cy, np.ones(len(poses)), np.zeros(len(poses)), eps,
                              across / 2 * np.where(np.abs(ux) < 1e-12, 0.0, np.abs(ux)))
    return out


# --------------------------------------------------------------------------------------------
# Exact overlap areas
# --------------------------------------------------------------------------------------------


def _mean_ramp(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Mean of max(z, 0) over z running linearly from ``p`` to ``q``."""
    hi, lo = np.maximum(p, q), np.minimum(p, q)
    mixed = hi * hi / (2.0 * np.where(hi > lo, hi - lo, 1.0))
    return np.where(lo >= 0, 0.5 * (p + q), np.where(hi <= 0, 0.0, mixed))


def _first_cell(lo: np.ndarray, origin: float, cell: float) -> np.ndarray:
    """(P,) index of the cell holding each coordinate ``lo`` (mm) along one axis."""
    return np.floor((lo - origin) / cell).astype(np.int64)


def overlap_areas(
    grid: GridSpec, rects: Rects
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact overlap area of each rectangle with the cells around it.

    Returns (iy, ix, area): ``iy`` (P, Ky) and ``ix`` (P, Kx) the row and column indices of each
    rectangle's window of cells (they may fall outside the grid), ``area`` (P, Ky, Kx) mm^2. The
    window covers the rectangle's bounding box; a rectangle with a NaN gets an all-zero area.
    """
    corners = rects.corners()
    bad = ~np.all(np.isfinite(corners), axis=(1, 2))
    corners = np.where(bad[:, None, None], 0.0, corners)
    x, y = corners[..., 0], corners[..., 1]
    cell = grid.cell_mm
    ix0 = _first_cell(x.min(axis=1), grid.x0_mm, cell)
    iy0 = _first_cell(y.min(axis=1), grid.y0_mm, cell)
    kx = int(np.max(_first_cell(x.max(axis=1), grid.x0_mm, cell) - ix0, initial=0)) + 1
    ky = int(np.max(_first_cell(y.max(axis=1), grid.y0_mm, cell) - iy0, initial=0)) + 1
    ix = ix0[:, None] + np.arange(kx)[None, :]
    iy = iy0[:, None] + np.arange(ky)[None, :]
    cx0 = grid.x0_mm + ix * cell  # (P, Kx) left edges
    cy0 = grid.y0_mm + iy * cell  # (P, Ky) lower edges
    area = np.zeros((len(x), ky, kx))
    chunk = max(1, _CHUNK_ELEMENTS // (4 * kx * ky))
    for s in range(0, len(x), chunk):
        sl = slice(s, s + chunk)
        area[sl] = _areas_chunk(x[sl], y[sl], cx0[sl], cy0[sl], cell)
    area[bad] = 0.0
    return iy, ix, area


def _areas_chunk(x: np.ndarray, y: np.ndarray, cx0: np.ndarray, cy0: np.ndarray,
                 cell: float) -> np.ndarray:
    """(P, Ky, Kx) overlap areas of the CCW quadrilaterals (x, y: (P, 4)) with the cells whose
    lower-left corners are the outer product of ``cx0`` (P, Kx) and ``cy0`` (P, Ky)."""
    xa, ya = x[:, :, None], y[:, :, None]  # (P, 4, 1): edge starts
    xb, yb = np.roll(x, -1, axis=1)[:, :, None], np.roll(y, -1, axis=1)[:, :, None]
    run = xb - xa
    sign = np.sign(run)
    slope = np.where(run != 0, (yb - ya) / np.where(run != 0, run, 1.0), 0.0)
    col0, col1 = cx0[:, None, :], cx0[:, None, :] + cell  # (P, 1, Kx)
    xl = np.maximum(np.minimum(xa, xb), col0)
    xr = np.minimum(np.maximum(xa, xb), col1)
    dx = np.maximum(xr - xl, 0.0) * (sign != 0)  # (P, 4, Kx)
    yl = ya + slope * (xl - xa)
    yr = ya + slope * (xr - xa)
    # row boundaries Y_0..Y_Ky; clamp(y, Y_j, Y_j+1) - Y_j = ramp(y - Y_j) - ramp(y - Y_j+1)
    bounds = np.concatenate([cy0, cy0[:, -1:] + cell], axis=1)[:, None, :, None]
    ramp = _mean_ramp(yl[:, :, None, :] - bounds, yr[:, :, None, :] - bounds)  # (P,4,Ky+1,Kx)
    clamped = ramp[:, :, :-1] - ramp[:, :, 1:]
    return -np.einsum("pe,pek,pejk->pjk", sign[:, :, 0], dx, clamped)


@dataclass(frozen=True, eq=False)
class RegionStats:
    """Per rectangle, each (P,): the area-weighted mean height of its known cells (mm; NaN if
    none), and the shares (0..1) of its area that are known and that are filled."""

    mean_mm: np.ndarray
    known_share: np.ndarray
    filled_share: np.ndarray


def _stacked(rects: Sequence[Rects]) -> Rects:
    """One :class:`Rects` of all of ``rects``, one after the other."""
    fields = ("cx", "cy", "ux", "uy", "half_along", "half_across")
    return Rects(*(np.concatenate([getattr(r, f) for r in rects]) for f in fields))


def _take(rects: Rects, idx: np.ndarray) -> Rects:
    fields = ("cx", "cy", "ux", "uy", "half_along", "half_across")
    return Rects(*(getattr(rects, f)[idx] for f in fields))


def _window_cells(grid: GridSpec, rects: Rects) -> np.ndarray:
    """(P,) cells in each rectangle's bounding-box window (0 for a rectangle with a NaN)."""
    c = rects.corners()
    with np.errstate(invalid="ignore"):
        span_x = (c[..., 0].max(axis=1) - c[..., 0].min(axis=1)) / grid.cell_mm + 2
        span_y = (c[..., 1].max(axis=1) - c[..., 1].min(axis=1)) / grid.cell_mm + 2
    return np.nan_to_num(span_x * span_y, nan=0.0)


def prepare(hm: HeightMap) -> ProfileTables:
    """The fast method's tables of ``hm``, to pass as the map to every function here."""
    from dozervision.profile.fast import profile_tables

    return profile_tables(hm)


#: ``auto`` on a bare height map (no tables) with fewer regions than this takes the exact
#: method: building the tables (~0.1 s) costs more than the exact sums of so few
_AUTO_EXACT_BELOW = 320


def _resolve(source: MapSource, method: str, regions_: int = 0
             ) -> tuple[HeightMap, ProfileTables | None]:
    """(the height map, its tables if the method is the fast one) for ``regions_`` regions."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    hm = getattr(source, "heightmap", source)
    if method == "exact" or (method == "auto" and hm is source
                             and regions_ < _AUTO_EXACT_BELOW):
        return hm, None
    return hm, source if hm is not source else prepare(hm)  # type: ignore[return-value]


def region_stats(source: MapSource, rects: Rects, method: str = "auto") -> RegionStats:
    """Area-weighted statistics of each rectangle on the map (cells outside it unknown).

    ``method``: see the module. The exact method takes the rectangles in groups of similar
    windows (sorted by window size), so that one large window (a turned strip) does not widen
    every other one's.
    """
    hm, tables = _resolve(source, method, len(rects.cx))
    if tables is not None:
        from dozervision.profile.fast import polygon_sums

        c = rects.corners()
        value, known, filled = polygon_sums(tables, c[..., 0], c[..., 1]).T
        return _stats(np.stack([known, filled, value]), rects)
    return _stats(_exact_sums(hm, rects), rects)


def _exact_sums(hm: HeightMap, rects: Rects) -> np.ndarray:
    """(3, P) by the exact method: see :func:`_group_sums`."""
    size = _window_cells(hm.grid, rects)
    order = np.argsort(size, kind="stable")
    sums = np.zeros((3, len(size)))
    start = 0
    while start < len(order):
        stop = start + 1
        while (stop < len(order) and (stop - start + 1) * size[order[stop]] * 4
               <= _CHUNK_ELEMENTS):
            stop += 1
        idx = order[start:stop]
        sums[:, idx] = _group_sums(hm, _take(rects, idx))
        start = stop
    return sums


def _stats(sums: np.ndarray, rects: Rects) -> RegionStats:
    """The statistics of the rectangles from their (3, P) known area, filled area (mm^2) and
    area-weighted sum of known heights (mm^3)."""
    w_known, w_filled, sum_h = sums
    total = rects.area
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(w_known > 0, sum_h / np.where(w_known > 0, w_known, 1.0), np.nan)
        known_share = np.where(total > 0, w_known / np.where(total > 0, total, 1.0), 0.0)
        filled_share = np.where(total > 0, w_filled / np.where(total > 0, total, 1.0), 0.0)
    lost = ~np.isfinite(total) | ~np.isfinite(rects.cx) | ~np.isfinite(rects.cy)
    for a in (mean, known_share, filled_share):
        a[lost] = np.nan
    return RegionStats(mean, known_share, filled_share)


def _group_sums(hm: HeightMap, rects: Rects) -> np.ndarray:
    """(3, P): known area, filled area (mm^2) and the area-weighted sum of known heights."""
    iy, ix, area = overlap_areas(hm.grid, rects)
    ny, nx = hm.shape
    in_y, in_x = (iy >= 0) & (iy < ny), (ix >= 0) & (ix < nx)
    h = hm.height_mm[np.clip(iy, 0, ny - 1)[:, :, None], np.clip(ix, 0, nx - 1)[:, None, :]]
    filled = hm.filled[np.clip(iy, 0, ny - 1)[:, :, None], np.clip(ix, 0, nx - 1)[:, None, :]]
    inside = in_y[:, :, None] & in_x[:, None, :]
    known = inside & np.isfinite(h)
    w_known = np.sum(area * known, axis=(1, 2))
    w_filled = np.sum(area * (inside & filled), axis=(1, 2))
    sum_h = np.sum(area * np.where(known, h, 0.0), axis=(1, 2))
    return np.stack([w_known, w_filled, sum_h])


# --------------------------------------------------------------------------------------------
# The variables
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ProfileArrays:
    """The variables at P poses.

    ``values``: name in :data:`VARIABLES` -> (P,) mm, NaN where unknown; ``known_share`` and
    ``filled_share``: name in :data:`REGION_VARIABLES` -> (P,) share 0..1 of the region's area
    (NaN for a lost pose); ``flags``: (P,) int64 :class:`ProfileValid` bits; ``known_min``: (P,)
    the smallest known share of the five regions (NaN for a lost pose).
    """

    values: dict[str, np.ndarray]
    known_share: dict[str, np.ndarray]
    filled_share: dict[str, np.ndarray]
    flags: np.ndarray
    known_min: np.ndarray

    def __len__(self) -> int:
        return int(self.flags.size)

    def state(self, name: str) -> np.ndarray:
        """(P,) str: ``"known"``, ``"sparse"``, ``"past_edge"`` or ``"unknown"`` for ``name``."""
        bit = _BIT[name]
        f = self.flags
        return np.where(f & bit, "known", np.where(
            f & (bit << PROFILE_SPARSE_SHIFT), "sparse",
            np.where(f & (bit << PROFILE_PAST_EDGE_SHIFT), "past_edge", "unknown")))


def _derive(values: dict[str, np.ndarray], flags: np.ndarray, name: str,
            parts: tuple[str, str], combined: np.ndarray) -> None:
    """Set the derived variable ``name`` from two parts: known if both are, else past the
    edge if either is, else too little known area (lost poses, with no bits, stay bit-free)."""
    bits = [_BIT[p] for p in parts]
    known = ((flags & bits[0]) != 0) & ((flags & bits[1]) != 0)
    past = ((flags & (bits[0] << PROFILE_PAST_EDGE_SHIFT)) != 0) | (
        (flags & (bits[1] << PROFILE_PAST_EDGE_SHIFT)) != 0)
    sparse = ((flags & (bits[0] << PROFILE_SPARSE_SHIFT)) != 0) | (
        (flags & (bits[1] << PROFILE_SPARSE_SHIFT)) != 0)
    bit = _BIT[name]
    flags |= np.where(known, bit, np.where(past, bit << PROFILE_PAST_EDGE_SHIFT,
                                            np.where(sparse, bit << PROFILE_SPARSE_SHIFT, 0)))
    values[name] = np.where(known, combined, np.nan)


#: up to this many poses the five regions go through one call (fewer numpy calls for a live
#: frame); more poses go region by region (each region's window of cells fits it)
_STACK_POSES = 16


def _all_region_stats(source: MapSource, rects: dict[str, Rects], n: int,
                      method: str) -> dict[str, RegionStats]:
    hm, tables = _resolve(source, method, n * len(rects))
    if tables is None and n > _STACK_POSES:
        return {name: region_stats(hm, rect, "exact") for name, rect in rects.items()}
    every = region_stats(tables if tables is not None else hm, _stacked(list(rects.values())),
                         "exact" if tables is None else "fast")
    parts = {}
    for k, name in enumerate(rects):
        part = slice(k * n, (k + 1) * n)
        parts[name] = RegionStats(every.mean_mm[part], every.known_share[part],
                                  every.filled_share[part])
    return parts


def profile_variables(
    hm: MapSource, poses: PoseArrays, geometry: RobotGeometry, form: str = "rotated",
    method: str = "auto",
) -> ProfileArrays:
    """The variables at every pose: area-weighted means on the map ``hm`` (a height map or its
    :func:`prepare` tables) by ``method`` (see the module)."""
    rects = regions(poses, geometry, form)
    lost = poses.lost
    values: dict[str, np.ndarray] = {}
    known_share: dict[str, np.ndarray] = {}
    filled_share: dict[str, np.ndarray] = {}
    flags = np.zeros(len(poses), dtype=np.int64)
    stats = _all_region_stats(hm, rects, len(poses), method)
    for name, rect in rects.items():
        st = stats[name]
        enough = st.known_share >= geometry.min_known_share - _SHARE_TOLERANCE
        enough &= np.isfinite(st.mean_mm) & ~lost
        bit = _BIT[name]
        state = np.where(enough, bit, bit << PROFILE_SPARSE_SHIFT)
        value = np.where(enough, st.mean_mm, np.nan)
        if name == "h_a_mm":
            past = rect.cx > geometry.removal_edge_x_mm
            state = np.where(past, bit << PROFILE_PAST_EDGE_SHIFT, state)
            value = np.where(past, np.nan, value)
        flags |= np.where(lost, 0, state)
        values[name] = value
        known_share[name] = np.where(lost, np.nan, st.known_share)
        filled_share[name] = np.where(lost, np.nan, st.filled_share)
    _derive(values, flags, "h_r_mm", ("h_r_l_mm", "h_r_r_mm"),
            (values["h_r_l_mm"] + values["h_r_r_mm"]) / 2)
    _derive(values, flags, "h_dr_mm", ("h_r_mm", "h_b_mm"),
            values["h_r_mm"] - values["h_b_mm"])
    with np.errstate(invalid="ignore"):
        known_min = np.min(np.stack([known_share[n] for n in REGION_VARIABLES]), axis=0)
    return ProfileArrays({n: values[n] for n in VARIABLES}, known_share, filled_share, flags,
                         known_min)


def post_heights(
    post: MapSource, poses: PoseArrays, geometry: RobotGeometry, form: str = "rotated",
    method: str = "auto",
) -> tuple[np.ndarray, np.ndarray]:
    """(z_b, z_c), each (P,) mm: the post-pass map's mean heights over h_b's and h_c's regions
    (the elevation estimates of thesis section 5.3.2); NaN where too little of the region is
    known or the pose is lost."""
    rects = regions(poses, geometry, form)
    st = region_stats(post, _stacked([rects["h_b_mm"], rects["h_c_mm"]]), method)
    enough = st.known_share >= geometry.min_known_share - _SHARE_TOLERANCE
    z = np.where(enough & ~np.concatenate([poses.lost, poses.lost]), st.mean_mm, np.nan)
    return z[:len(poses)], z[len(poses):]


def profile_at(
    hm: MapSource, pose: Pose | None, geometry: RobotGeometry, form: str = "rotated",
    method: str = "auto",
) -> ProfileArrays:
    """The variables at one pose (None: lost), as :class:`ProfileArrays` of length 1.

    Given the map's tables (:func:`prepare`) and the fast method, this is a live frame's path:
    the regions and the rules in plain Python around one call of the fast method's sums (the
    same numbers as :func:`profile_variables`)."""
    if method == "exact" or getattr(hm, "heightmap", None) is None:
        return profile_variables(hm, PoseArrays.from_poses([pose]), geometry, form, method)
    return _one_pose(hm, pose, geometry, form)  # type: ignore[arg-type]


_CORNER_SIGNS = ((1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0))


def _region_corners(pose: Pose, g: RobotGeometry, form: str
                    ) -> tuple[list[float], list[float], list[float], float]:
    """The corners (x, y: 20 each, 4 per region of :data:`REGION_VARIABLES`, CCW), the areas
    (mm^2) and h_a's centre X of one pose, in plain Python (the same as :func:`regions`)."""
    th = math.radians(pose.heading_deg)
    ux, uy = math.cos(th), math.sin(th)
    xb, yb = pose.x_b_mm, pose.y_b_mm
    side = (g.blade_width_mm + g.ridge_width_mm) / 2
    centres = ((xb + g.delta_a_mm * ux, yb + g.delta_a_mm * uy, g.blade_width_mm),
               (xb, yb, g.blade_width_mm), (pose.x_c_mm, pose.y_c_mm, g.robot_width_mm),
               (xb - side * uy, yb + side * ux, g.ridge_width_mm),
               (xb + side * uy, yb - side * ux, g.ridge_width_mm))
    if form == "thesis":
        scale = 0.0 if abs(ux) < 1e-12 else abs(ux)
        ux, uy = 1.0, 0.0
    else:
        scale = 1.0
    a = g.epsilon_mm
    xs, ys, areas = [], [], []
    for cx, cy, across in centres:
        c = across / 2 * scale
        areas.append(4 * a * c)
        for sa, sc in _CORNER_SIGNS:
            xs.append(cx + sa * a * ux - sc * c * uy)
            ys.append(cy + sa * a * uy + sc * c * ux)
    return xs, ys, areas, centres[0][0]


def _one_pose(tables: ProfileTables, pose: Pose | None, g: RobotGeometry,
              form: str) -> ProfileArrays:
    """:func:`profile_at` on the fast method's tables (see there)."""
    from dozervision.profile.fast import few_polygon_sums

    if form not in REGION_FORMS:
        raise ValueError(f"regions must be one of {REGION_FORMS}, got {form!r}")
    nan = math.nan
    lost = pose is None or not all(math.isfinite(v) for v in (
        pose.x_b_mm, pose.y_b_mm, pose.heading_deg, pose.x_c_mm, pose.y_c_mm))
    if lost:
        return _one_result([nan] * 7, [nan] * 5, [nan] * 5, 0)
    xs, ys, areas, x_a = _region_corners(pose, g, form)  # type: ignore[arg-type]
    sums = few_polygon_sums(tables, xs, ys).tolist()
    values, known, filled = [], [], []
    flags = 0
    for k, (name, (s_h, s_k, s_f), area) in enumerate(zip(REGION_VARIABLES, sums, areas,
                                                            strict=True)):
        share_k = s_k / area if area > 0 else 0.0
        known.append(share_k)
        filled.append(s_f / area if area > 0 else 0.0)
        bit = _BIT[name]
        if k == 0 and x_a > g.removal_edge_x_mm:
            values.append(nan)
            flags |= bit << PROFILE_PAST_EDGE_SHIFT
        elif s_k > 0 and share_k >= g.min_known_share - _SHARE_TOLERANCE:
            values.append(s_h / s_k)
            flags |= bit
        else:
            values.append(nan)
            flags |= bit << PROFILE_SPARSE_SHIFT
    named = dict(zip(REGION_VARIABLES, values, strict=True))
    for name, (p, q), combine in (
            ("h_r_mm", ("h_r_l_mm", "h_r_r_mm"), lambda a, b: (a + b) / 2),
            ("h_dr_mm", ("h_r_mm", "h_b_mm"), lambda a, b: a - b)):
        bp, bq, bit = _BIT[p], _BIT[q], _BIT[name]
        if flags & bp and flags & bq:
            named[name] = combine(named[p], named[q])
            flags |= bit
        else:
            named[name] = nan
            past = (bp | bq) << PROFILE_PAST_EDGE_SHIFT
            flags |= bit << (PROFILE_PAST_EDGE_SHIFT if flags & past else PROFILE_SPARSE_SHIFT)
    return _one_result([named[n] for n in VARIABLES], known, filled, flags)


def _one_result(values: list[float], known: list[float], filled: list[float],
                flags: int) -> ProfileArrays:
    """A :class:`ProfileArrays` of one pose from plain numbers (one array, sliced)."""
    flat = np.array(values + known + filled + [min(known)])
    col = [flat[i:i + 1] for i in range(flat.size)]
    regions_ = REGION_VARIABLES
    return ProfileArrays(dict(zip(VARIABLES, col[:7], strict=True)),
                         dict(zip(regions_, col[7:12], strict=True)),
                         dict(zip(regions_, col[12:17], strict=True)),
                         np.array([flags], dtype=np.int64), col[17])


def profile_message(result: ProfileArrays, index: int, frame: int,
                    capture_time_us: int) -> Profile:
    """The PROFILE message of pose ``index`` of ``result``: its heights and ``valid_mask``."""
    flags = int(result.flags[index])
    heights = {n: float(result.values[n][index]) for n in VARIABLES}
    sparse = [n for n in VARIABLES if flags & (_BIT[n] << PROFILE_SPARSE_SHIFT)]
    past = [n for n in VARIABLES if flags & (_BIT[n] << PROFILE_PAST_EDGE_SHIFT)]
    return Profile.from_heights(frame, capture_time_us, sparse=sparse, past_edge=past,
                                **heights)
