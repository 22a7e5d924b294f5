"""Height maps: world points of a laser scan -> a regular grid of mean heights (SPEC pipeline 5).

Everything here is in the world frame of SPEC.md: millimetres, origin at the floor board's first
inner corner, Z up out of the floor (heights are positive). On the reference rig the task space
is X 0..1200 mm (the scanned length) and Y 0..-500 mm (the width, on the negative side of the
board's first row); :func:`task_space_grid` builds that grid from the rig configuration.

A grid (:class:`GridSpec`) is regular: cell ``(iy, ix)`` covers
``[x0 + ix*cell, x0 + (ix+1)*cell) x [y0 + iy*cell, y0 + (iy+1)*cell)`` (half-open, so a point on
a shared edge belongs to exactly one cell) and its centre is at ``x0 + (ix + 0.5)*cell``.
Arrays are indexed ``[iy, ix]``, with X and Y both increasing with the index. Regular centres
make strip means over rotated rectangles (the material-profile variables of SPEC pipeline 6)
a matter of :meth:`HeightMap.locate` on sample points or of a mask from :meth:`HeightMap.centres`.

Points are binned by their *world* X, Y, never by image row and frame number: a raised point
moves sideways in the scan camera's image. A cell's height is the mean Z of its points; a cell
with no point stays unknown (NaN) and is never invented. Two fills are offered, and both flag
the cells they fill (``filled``, ``count == 0``): :func:`bridge_sweep_gaps` interpolates
along the sweep between the stripes of neighbouring frames (frames are 3-7 mm apart on the
reference rig, so with 2 mm cells about half the cells lie between two stripes), and
:func:`fill_small_holes` fills small holes enclosed by measured cells.

Gridding is vectorised (``np.bincount``) and splits into :func:`accumulate` (per-cell sums and
counts, a :class:`PartialGrid`) and :func:`merge`, so a caller can grid frame by frame or in
parallel workers and combine the partial grids exactly (a worker sends only the cells it
touched, :meth:`PartialGrid.sparse`). A partial grid may also keep which frames measured each
cell (:class:`CellFrames`), so that the bridges never span a frame missing from the scan: its
gap stays unknown. :func:`scanned_area` is the part of the grid a scan swept and its camera
sees, over which coverage is reported.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dozervision.errors import UserError

if TYPE_CHECKING:
    from dozervision.config import RigConfig
    from dozervision.laser.plane import LaserGeometry

#: two grids are the same if their origins and cell sizes agree within this (mm)
GRID_TOLERANCE_MM = 1e-6

#: default largest hole (4-connected unknown cells) that :func:`fill_small_holes` fills
DEFAULT_MAX_HOLE_CELLS = 4

#: :func:`sweep_gap_limits_mm`: a gap may be this many local stripe spacings (plus a cell)
DEFAULT_BRIDGE_FACTOR = 2.0


class GridMismatchError(UserError):
    """Two height maps (or partial grids) are not on the same grid; the message says how."""


# --------------------------------------------------------------------------------------------
# Grid geometry
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridSpec:
    """A regular grid over the floor: lower-left cell edge (x0_mm, y0_mm), nx x ny square cells.

    World frame, mm. ``x0_mm``/``y0_mm`` are the lower *edges* of the first cell, not its centre.
    """

    x0_mm: float
    y0_mm: float
    nx: int
    ny: int
    cell_mm: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cell_mm) and self.cell_mm > 0):
            raise ValueError(f"cell size must be a positive length in mm, got {self.cell_mm}")
        if self.nx < 1 or self.ny < 1:
            raise ValueError(f"grid must have at least 1x1 cells, got {self.nx}x{self.ny}")
        if not (math.isfinite(self.x0_mm) and math.isfinite(self.y0_mm)):
            raise ValueError("grid origin must be finite")

    @classmethod
    def from_ranges(
        cls, cell_mm: float, x_range_mm: tuple[float, float], y_range_mm: tuple[float, float]
    ) -> GridSpec:
        """The grid of ``cell_mm`` cells starting at the lower ends of the two ranges (mm).

        A range is (low, high) in either order. If its length is not a whole number of cells
        (within 1e-6 of a cell), the last cell reaches past the high end.
        """
        cells = []
        for lo, hi in (x_range_mm, y_range_mm):
            lo, hi = sorted((float(lo), float(hi)))
            if not hi > lo:
                raise ValueError(f"empty range {lo}..{hi} mm")
            n = (hi - lo) / cell_mm
            cells.append((lo, max(1, round(n) if abs(n - round(n)) < 1e-6 else math.ceil(n))))
        (x0, nx), (y0, ny) = cells
        return cls(x0, y0, nx, ny, float(cell_mm))

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx): the shape of every per-cell array."""
        return (self.ny, self.nx)

    @property
    def x_mm(self) -> np.ndarray:
        """Cell centres along X, mm, (nx,)."""
        return self.x0_mm + (np.arange(self.nx) + 0.5) * self.cell_mm

    @property
    def y_mm(self) -> np.ndarray:
        """Cell centres along Y, mm, (ny,)."""
        return self.y0_mm + (np.arange(self.ny) + 0.5) * self.cell_mm

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the outer cell edges, mm (matplotlib's order)."""
        return (self.x0_mm, self.x0_mm + self.nx * self.cell_mm,
                self.y0_mm, self.y0_mm + self.ny * self.cell_mm)

    def difference(self, other: GridSpec) -> str | None:
        """None if the grids are the same, else a short description of how they differ."""
        if abs(self.cell_mm - other.cell_mm) > GRID_TOLERANCE_MM:
            return f"cell {self.cell_mm:g} mm vs {other.cell_mm:g} mm"
        if self.shape != other.shape:
            return f"{self.nx}x{self.ny} cells vs {other.nx}x{other.ny}"
        if (abs(self.x0_mm - other.x0_mm) > GRID_TOLERANCE_MM
                or abs(self.y0_mm - other.y0_mm) > GRID_TOLERANCE_MM):
            return (f"origin ({self.x0_mm:g}, {self.y0_mm:g}) mm vs "
                    f"({other.x0_mm:g}, {other.y0_mm:g}) mm")
        return None

    def check_same(self, other: GridSpec) -> None:
        """Raise :class:`GridMismatchError` unless ``other`` is the same grid."""
        diff = self.difference(other)
        if diff is not None:
            raise GridMismatchError(f"different grids ({diff})")

    def locate(
        self, x_mm: np.ndarray | float, y_mm: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices (iy, ix) of world points (mm); -1 for both where a point is outside."""
        fx = (np.asarray(x_mm, dtype=np.float64) - self.x0_mm) / self.cell_mm
        fy = (np.asarray(y_mm, dtype=np.float64) - self.y0_mm) / self.cell_mm
        inside = (fx >= 0) & (fx < self.nx) & (fy >= 0) & (fy < self.ny)
        ix = np.where(inside, np.floor(np.where(inside, fx, 0.0)), -1).astype(np.intp)
        iy = np.where(inside, np.floor(np.where(inside, fy, 0.0)), -1).astype(np.intp)
        return iy, ix


def task_space_grid(rig: RigConfig) -> GridSpec:
    """The height-map grid of a rig: ``[heightmap]`` X x_min..x_max, Y y_min..y_max (mm, world;
    the reference rig's X 0..1200, Y -500..0), cells of ``cell_size``."""
    hm = rig.heightmap
    return GridSpec.from_ranges(hm.cell_size_mm, (hm.x_min_mm, hm.x_max_mm),
                                (hm.y_min_mm, hm.y_max_mm))


def grid_from_centres(x_mm: np.ndarray, y_mm: np.ndarray, cell_mm: float) -> GridSpec:
    """The :class:`GridSpec` whose cell centres are ``x_mm``, ``y_mm`` (mm).

    Raises ValueError unless both are strictly increasing with a constant step of ``cell_mm``
    (within 1e-6 mm per cell).
    """
    x = np.asarray(x_mm, dtype=np.float64)
    y = np.asarray(y_mm, dtype=np.float64)
    for name, c in (("x_mm", x), ("y_mm", y)):
        if c.ndim != 1 or c.size < 1 or not np.all(np.isfinite(c)):
            raise ValueError(f"{name} must be a non-empty 1-D array of finite cell centres")
        expected = c[0] + np.arange(c.size) * cell_mm
        if np.max(np.abs(c - expected)) > GRID_TOLERANCE_MM * max(1, c.size):
            raise ValueError(f"{name} is not a regular grid of {cell_mm:g} mm cells")
    return GridSpec(float(x[0] - cell_mm / 2), float(y[0] - cell_mm / 2), x.size, y.size,
                    float(cell_mm))


# --------------------------------------------------------------------------------------------
# The height map
# --------------------------------------------------------------------------------------------


def _frozen(a: np.ndarray, dtype: type) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class HeightMap:
    """A height map on a regular grid, world frame (mm, Z up).

    Attributes:
        height_mm: (ny, nx) float64, mean height of each cell in mm; NaN where unknown.
        x_mm: (nx,) float64, cell centres along world X, mm, increasing by ``cell_mm``.
        y_mm: (ny,) float64, cell centres along world Y, mm, increasing by ``cell_mm``.
        count: (ny, nx) int64, number of points averaged in each cell (0: none).
        filled: (ny, nx) bool, True where :func:`fill_small_holes` gave the cell its value
            (such a cell has ``count == 0`` and a finite height).
        cell_mm: side of one square cell, mm.
        points_outside: points offered to the grid that fell outside it or were not finite
            (not counted in any cell).

    The arrays are read-only copies. A cell is *measured* if ``count > 0``, *known* if its height
    is finite (measured or filled); a measured cell's height is always finite and an unmeasured,
    unfilled cell's height is always NaN.
    """

    height_mm: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    count: np.ndarray
    filled: np.ndarray
    cell_mm: float
    points_outside: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "cell_mm", float(self.cell_mm))
        set_(self, "x_mm", _frozen(self.x_mm, np.float64))
        set_(self, "y_mm", _frozen(self.y_mm, np.float64))
        grid = grid_from_centres(self.x_mm, self.y_mm, self.cell_mm)  # checks regularity
        set_(self, "_grid", grid)
        for name, dtype in (("height_mm", np.float64), ("count", np.int64), ("filled", np.bool_)):
            arr = np.asarray(getattr(self, name))
            if arr.shape != grid.shape:
                raise ValueError(f"{name} is {arr.shape}, expected (ny, nx) = {grid.shape}")
            if name == "count" and arr.dtype.kind not in "iu":
                raise ValueError("count must hold whole numbers")
            if name == "filled" and arr.dtype != np.bool_:
                raise ValueError("filled must be boolean")
            set_(self, name, _frozen(arr, dtype))
        if np.any(self.count < 0):
            raise ValueError("count must not be negative")
        finite = np.isfinite(self.height_mm)
        if np.any(np.isinf(self.height_mm)):
            raise ValueError("height_mm must be finite or NaN")
        if np.any((self.count > 0) & ~finite):
            raise ValueError("a cell with points must have a finite height")
        if np.any(self.filled & (self.count > 0)) or np.any(self.filled & ~finite):
            raise ValueError("a filled cell must have no points and a finite height")
        if np.any(finite & (self.count == 0) & ~self.filled):
            raise ValueError("a cell without points must be NaN unless flagged filled")
        set_(self, "points_outside", int(self.points_outside))

    # -- geometry ------------------------------------------------------------------------------

    @property
    def grid(self) -> GridSpec:
        """The map's grid (origin at the lower cell edges, mm)."""
        return self._grid  # type: ignore[attr-defined]

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx)."""
        return self.height_mm.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the outer cell edges, mm."""
        return self.grid.extent

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(X, Y) of every cell centre, each (ny, nx), mm."""
        return np.meshgrid(self.x_mm, self.y_mm)

    def locate(
        self, x_mm: np.ndarray | float, y_mm: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices (iy, ix) of world points (mm); -1 where outside the grid."""
        return self.grid.locate(x_mm, y_mm)

    # -- coverage ------------------------------------------------------------------------------

    @property
    def measured(self) -> np.ndarray:
        """(ny, nx) bool: cells with at least one point."""
        return self.count > 0

    @property
    def known(self) -> np.ndarray:
        """(ny, nx) bool: cells with a height, measured or filled."""
        return np.isfinite(self.height_mm)

    @property
    def coverage(self) -> float:
        """Fraction (0..1) of the grid's cells that were measured (filled cells excluded)."""
        return float(np.count_nonzero(self.count)) / self.count.size

    @property
    def known_fraction(self) -> float:
        """Fraction (0..1) of the grid's cells with a height, filled cells included."""
        return float(np.count_nonzero(self.known)) / self.height_mm.size

    @property
    def n_points(self) -> int:
        """Points averaged into the map's cells."""
        return int(self.count.sum())

    def summary(self) -> str:
        """One line: cells, cell size, coverage, height range."""
        known = self.height_mm[self.known]
        rng = (f"heights {known.min():.2f}..{known.max():.2f} mm" if known.size
               else "no known cell")
        fill = f", {np.count_nonzero(self.filled)} filled" if self.filled.any() else ""
        return (f"{self.shape[1]}x{self.shape[0]} cells of {self.cell_mm:g} mm, "
                f"{100 * self.coverage:.1f} % measured{fill}, {rng}")


# --------------------------------------------------------------------------------------------
# Gridding
# --------------------------------------------------------------------------------------------


#: :attr:`CellFrames.first` of a cell without points
NO_FIRST_FRAME = np.iinfo(np.int32).max


@dataclass(frozen=True, eq=False)
class CellFrames:
    """Which frames measured each cell: the lowest (``first``) and highest (``last``) index of
    the frames (in the scan's listed order, missing frames counted) whose points fell in it;
    (ny, nx) int32, ``NO_FIRST_FRAME`` / -1 where none did. A bridge between two cells
    (:func:`bridge_sweep_gaps`) spans the frames between them."""

    first: np.ndarray
    last: np.ndarray

    def transposed(self) -> CellFrames:
        return CellFrames(self.first.T, self.last.T)


@dataclass(eq=False)
class PartialGrid:
    """Per-cell sums of Z (mm, float64) and point counts on a grid: gridding not yet averaged.

    Add points with :meth:`add`, combine partial grids from frames or workers with :func:`merge`
    (exact: sums and counts add), and average with :meth:`to_heightmap`. Picklable. When made
    with ``track_frames``, it also keeps the lowest and highest frame index of each cell's
    points (``frame_first``, ``frame_last``: :meth:`frames`), given to :meth:`add` per point.
    """

    grid: GridSpec
    sum_mm: np.ndarray
    count: np.ndarray
    outside: int = 0
    frame_first: np.ndarray | None = None
    frame_last: np.ndarray | None = None

    @classmethod
    def empty(cls, grid: GridSpec, track_frames: bool = False) -> PartialGrid:
        """No points yet."""
        first = last = None
        if track_frames:
            first = np.full(grid.shape, NO_FIRST_FRAME, np.int32)
            last = np.full(grid.shape, -1, np.int32)
        return cls(grid, np.zeros(grid.shape, np.float64), np.zeros(grid.shape, np.int64),
                   0, first, last)

    @property
    def tracks_frames(self) -> bool:
        return self.frame_first is not None

    def add(self, points_xyz_mm: np.ndarray, frames: np.ndarray | None = None) -> PartialGrid:
        """Bin (N, 3) world points (X, Y, Z in mm) into this grid, in place; returns self.

        Points outside the grid or with a non-finite coordinate are not binned; they are counted
        in ``outside``. ``frames`` (N,): the frame index of each point, needed when the grid
        tracks frames.
        """
        if self.tracks_frames != (frames is not None):
            raise ValueError("frames are given exactly when the grid tracks them")
        s, c, out, flat, ok = _bin(points_xyz_mm, self.grid)
        self.sum_mm += s
        self.count += c
        self.outside += out
        if frames is not None:
            f = np.asarray(frames).reshape(-1)[ok].astype(np.int32)
            np.minimum.at(self.frame_first.reshape(-1), flat, f)
            np.maximum.at(self.frame_last.reshape(-1), flat, f)
        return self

    def merge_in(self, part: PartialGrid) -> PartialGrid:
        """Add another partial grid of the same grid into this one, in place (no copy of
        either: a fine grid is big); returns self. The frames of the cells stay tracked only
        if both track them. Raises :class:`GridMismatchError` if the grids differ."""
        self.grid.check_same(part.grid)
        self.sum_mm += part.sum_mm
        self.count += part.count
        self.outside += part.outside
        if self.tracks_frames and part.tracks_frames:
            np.minimum(self.frame_first, part.frame_first, out=self.frame_first)
            np.maximum(self.frame_last, part.frame_last, out=self.frame_last)
        else:
            self.frame_first = self.frame_last = None
        return self

    def sparse(self) -> SparseGrid:
        """The cells with points only (what a worker sends back: a chunk of frames touches a
        small part of the grid)."""
        flat = np.flatnonzero(self.count)
        first = last = None
        if self.tracks_frames:
            first, last = self.frame_first.ravel()[flat], self.frame_last.ravel()[flat]
        return SparseGrid(self.grid, flat, self.sum_mm.ravel()[flat], self.count.ravel()[flat],
                          self.outside, first, last)

    def add_sparse(self, part: SparseGrid) -> PartialGrid:
        """Add a :class:`SparseGrid` of the same grid into this one, in place; returns self."""
        self.grid.check_same(part.grid)
        self.sum_mm.ravel()[part.cells] += part.sum_mm
        self.count.ravel()[part.cells] += part.count
        self.outside += part.outside
        if self.tracks_frames and part.frame_first is not None:
            f, la = self.frame_first.ravel(), self.frame_last.ravel()
            f[part.cells] = np.minimum(f[part.cells], part.frame_first)
            la[part.cells] = np.maximum(la[part.cells], part.frame_last)
        else:
            self.frame_first = self.frame_last = None
        return self

    def frames(self) -> CellFrames | None:
        """The frames of each cell (None unless the grid tracks them)."""
        if not self.tracks_frames:
            return None
        return CellFrames(self.frame_first, self.frame_last)

    def to_heightmap(self) -> HeightMap:
        """Mean Z of each cell; NaN where no point fell."""
        with np.errstate(invalid="ignore", divide="ignore"):
            height = np.where(self.count > 0, self.sum_mm / self.count, np.nan)
        g = self.grid
        return HeightMap(height, g.x_mm, g.y_mm, self.count, np.zeros(g.shape, bool), g.cell_mm,
                         self.outside)


@dataclass(eq=False)
class SparseGrid:
    """A :class:`PartialGrid`'s cells that have points: their flat indices ``cells``
    (``iy * nx + ix``, increasing) and, per cell, the sum of Z (mm), the count and (optionally)
    the first and last frame. :meth:`PartialGrid.add_sparse` adds it into a grid."""

    grid: GridSpec
    cells: np.ndarray
    sum_mm: np.ndarray
    count: np.ndarray
    outside: int = 0
    frame_first: np.ndarray | None = None
    frame_last: np.ndarray | None = None


def _bin(points_xyz_mm: np.ndarray, grid: GridSpec
         ) -> tuple[np.ndarray, np.ndarray, int, np.ndarray, np.ndarray]:
    """Per-cell sums and counts of (N, 3) points, how many were outside or not finite, the
    flat cell index of each binned point and which points were binned (N,) bool."""
    p = np.asarray(points_xyz_mm)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array of X, Y, Z in mm, got {p.shape}")
    n = grid.nx * grid.ny
    if p.shape[0] == 0:
        return (np.zeros(grid.shape), np.zeros(grid.shape, np.int64), 0,
                np.empty(0, np.intp), np.zeros(0, bool))
    inv = 1.0 / grid.cell_mm
    # float64 even for float32 points, so a point is binned the same whatever its dtype
    fx = np.subtract(p[:, 0], grid.x0_mm, dtype=np.float64)
    fx *= inv
    fy = np.subtract(p[:, 1], grid.y0_mm, dtype=np.float64)
    fy *= inv
    z = p[:, 2]
    ok = (fx >= 0) & (fx < grid.nx) & (fy >= 0) & (fy < grid.ny) & np.isfinite(z)
    # comparisons with NaN are False, so a NaN X or Y is outside too
    flat = fy[ok].astype(np.intp)
    flat *= grid.nx
    flat += fx[ok].astype(np.intp)  # fx, fy >= 0 here, so truncation is floor
    s = np.bincount(flat, weights=z[ok], minlength=n).reshape(grid.shape)
    c = np.bincount(flat, minlength=n).reshape(grid.shape).astype(np.int64, copy=False)
    return s, c, int(p.shape[0] - flat.size), flat, ok


def accumulate(points_xyz_mm: np.ndarray, grid: GridSpec,
               frames: np.ndarray | None = None) -> PartialGrid:
    """Per-cell sums and counts of (N, 3) world points (mm) on ``grid``: a :class:`PartialGrid`
    (tracking the frames of the cells when ``frames``, each point's frame index, is given)."""
    return PartialGrid.empty(grid, frames is not None).add(points_xyz_mm, frames)


def merge(parts: Iterable[PartialGrid]) -> PartialGrid:
    """Combine partial grids of the same grid (sums, counts and outside counts add; the frames
    of the cells are kept when every part tracks them). The parts are consumed one at a time,
    so a generator of them never holds more than one besides the sum.

    Raises :class:`GridMismatchError` if the grids differ, ValueError if there is none.
    """
    out: PartialGrid | None = None
    for part in parts:
        if out is None:
            out = PartialGrid.empty(part.grid, part.tracks_frames)
        out.merge_in(part)
    if out is None:
        raise ValueError("merge needs at least one partial grid")
    return out


def grid_points(
    points_xyz_mm: np.ndarray, cell_mm: float, x_range_mm: tuple[float, float],
    y_range_mm: tuple[float, float],
) -> HeightMap:
    """Height map of (N, 3) world points (X, Y, Z in mm): mean Z per cell, NaN where none.

    The grid starts at the low ends of ``x_range_mm`` and ``y_range_mm`` (mm) with square cells
    of ``cell_mm`` (see :meth:`GridSpec.from_ranges`). Points outside it, or with a non-finite
    coordinate, are ignored and counted in ``points_outside``. About 40 ms per million points.
    """
    return accumulate(points_xyz_mm, GridSpec.from_ranges(cell_mm, x_range_mm, y_range_mm)) \
        .to_heightmap()


# --------------------------------------------------------------------------------------------
# Hole fill
# --------------------------------------------------------------------------------------------


def fill_small_holes(hm: HeightMap, max_hole_cells: int = DEFAULT_MAX_HOLE_CELLS) -> HeightMap:
    """Fill the small holes of a height map from their known neighbours; a new map.

    A hole is a 4-connected group of unknown cells. Only holes of at most ``max_hole_cells``
    cells that do not touch the grid's border (so are enclosed by known cells) are filled;
    larger unknown regions and unknown regions at the border stay NaN: they are unmeasured,
    not holes in a measurement. The filled values solve Laplace's equation over the hole with the
    known neighbours as boundary values (a plane or a ramp is reproduced exactly). Filled cells
    are flagged in ``filled`` and keep ``count == 0``.
    """
    if max_hole_cells < 1:
        return hm
    from scipy import ndimage, sparse
    from scipy.sparse.linalg import spsolve

    unknown = ~hm.known
    labels, n = ndimage.label(unknown)  # 4-connectivity
    if n == 0:
        return hm
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    small = sizes <= max_hole_cells
    small[0] = False
    border = np.unique(np.concatenate(
        [labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    small[border] = False
    hole = small[labels]
    if not hole.any():
        return hm

    ny, nx = hm.shape
    idx = np.full(hm.shape, -1, np.intp)
    iy, ix = np.nonzero(hole)
    m = iy.size
    idx[iy, ix] = np.arange(m)
    h = hm.height_mm
    rows, cols = [], []
    diag = np.zeros(m)
    rhs = np.zeros(m)
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        jy, jx = iy + dy, ix + dx  # never off the grid: holes do not touch the border
        nb = idx[jy, jx]
        diag += 1.0
        is_hole = nb >= 0
        rows.append(np.nonzero(is_hole)[0])
        cols.append(nb[is_hole])
        rhs[~is_hole] += h[jy[~is_hole], jx[~is_hole]]
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    a = sparse.csr_matrix(
        (np.concatenate([diag, -np.ones(r.size)]),
         (np.concatenate([np.arange(m), r]), np.concatenate([np.arange(m), c]))),
        shape=(m, m))
    values = np.atleast_1d(spsolve(a.tocsc(), rhs))

    height = h.copy()
    height[iy, ix] = values
    filled = hm.filled.copy()
    filled[iy, ix] = True
    return HeightMap(height, hm.x_mm, hm.y_mm, hm.count, filled, hm.cell_mm, hm.points_outside)


def bridge_sweep_gaps(
    hm: HeightMap, max_gap_mm: float | np.ndarray, axis: str = "x", *,
    frames: CellFrames | None = None, missing: np.ndarray | None = None,
) -> HeightMap:
    """Interpolate across the gaps the sweep leaves between neighbouring stripes; a new map.

    A swept laser measures the floor along one stripe per frame: with frames 3-7 mm apart
    along the sweep and 2 mm cells, every other line of cells across the sweep has no point.
    Along the sweep ``axis`` (``"x"``: each grid row, along X; ``"y"``: each column), a run of
    unknown cells with a *measured* cell on both sides whose centres are at most the allowed
    gap apart is filled by linear interpolation between those two cells. Longer runs (laser
    shadows, occlusions, the unscanned border) and runs open at either end stay NaN.

    ``max_gap_mm``: the largest distance (mm) between the two bounding cells' centres, one
    number or one per cell along the sweep axis (the local frame spacing plus a cell: see
    :func:`sweep_gap_limits_mm`), taken at the middle of the gap. Filled cells are flagged in
    ``filled`` and keep ``count == 0``; measured cells are never changed, and cells filled
    before (e.g. by :func:`fill_small_holes`) neither bound nor receive a bridge.

    ``frames`` (which frames measured each cell) and ``missing`` (bool, one per frame in the
    scan's listed order: the frame's image is absent): a bridge only joins stripes of frames
    that are neighbours among those the scan took; one whose two cells' frames enclose a
    missing frame is not made, and its gap stays unknown (the scan never saw it).
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    measured = hm.measured
    h = hm.height_mm
    if axis == "y":
        measured, h = measured.T, h.T
        frames = frames.transposed() if frames is not None else None
    n_lines, n = measured.shape
    limit = np.broadcast_to(np.asarray(max_gap_mm, dtype=np.float64), (n,))
    idx = np.arange(n)
    # index of the nearest measured cell at or before / at or after each cell (-1 / n if none)
    left = np.maximum.accumulate(np.where(measured, idx, -1), axis=1)
    right = np.flip(np.minimum.accumulate(np.flip(np.where(measured, idx, n), axis=1), axis=1),
                    axis=1)
    cand = ~measured & ~np.isfinite(h) & (left >= 0) & (right < n)
    li, ri = np.where(cand, left, 0), np.where(cand, right, 0)
    mid = (li + ri) // 2
    cand &= (ri - li) * hm.cell_mm <= limit[mid] + 1e-9
    if frames is not None and missing is not None and np.any(missing):
        cand[cand] = ~_spans_missing(frames, missing, np.nonzero(cand), li[cand], ri[cand])
    if not cand.any():
        return hm
    rows = np.nonzero(cand)
    lo, hi = li[rows], ri[rows]
    t = (rows[1] - lo) / (hi - lo)
    values = h[rows[0], lo] + t * (h[rows[0], hi] - h[rows[0], lo])
    height = h.copy()
    height[rows] = values
    filled = (hm.filled.T if axis == "y" else hm.filled).copy()
    filled[rows] = True
    if axis == "y":
        height, filled = height.T, filled.T
    return HeightMap(height, hm.x_mm, hm.y_mm, hm.count, filled, hm.cell_mm, hm.points_outside)


def _spans_missing(frames: CellFrames, missing: np.ndarray, rows: tuple[np.ndarray, ...],
                   left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """For bridges from cell ``(line, left)`` to ``(line, right)`` (``rows[0]`` the lines):
    whether a missing frame lies strictly between the lowest and highest frame of the two
    cells (bool, one per bridge)."""
    line = rows[0]
    lo = np.minimum(frames.first[line, left], frames.first[line, right]).astype(np.int64)
    hi = np.maximum(frames.last[line, left], frames.last[line, right]).astype(np.int64)
    # before[k]: missing frames with an index < k
    before = np.concatenate([[0], np.cumsum(np.asarray(missing, dtype=np.int64))])
    n = len(missing)
    lo, hi = np.clip(lo, 0, n - 1), np.clip(hi, 0, n - 1)
    return (hi > lo + 1) & (before[hi] - before[np.minimum(lo + 1, n)] > 0)


def sweep_gap_limits_mm(
    stripe_positions_mm: np.ndarray, cell_positions_mm: np.ndarray, cell_mm: float,
    factor: float = DEFAULT_BRIDGE_FACTOR,
) -> np.ndarray:
    """The largest gap :func:`bridge_sweep_gaps` may bridge at each cell along the sweep, mm.

    ``stripe_positions_mm``: where each frame's stripe lies on the floor along the sweep axis
    (e.g. :meth:`~dozervision.laser.plane.LaserGeometry.floor_x` of the scan's microsteps, mm);
    ``cell_positions_mm``: the grid's cell centres along that axis. The limit is ``factor``
    times the local spacing of neighbouring stripes (interpolated at each cell; the end
    spacings beyond the first and last stripe) plus one cell, since binning can put two points
    a spacing apart into cells a spacing plus a cell apart.
    """
    x = np.sort(np.asarray(stripe_positions_mm, dtype=np.float64).ravel())
    x = x[np.isfinite(x)]
    cells = np.asarray(cell_positions_mm, dtype=np.float64)
    if x.size < 2:
        return np.full(cells.shape, float(cell_mm))
    spacing = np.diff(x)
    local = np.interp(cells, 0.5 * (x[1:] + x[:-1]), spacing)
    return factor * local + cell_mm


def bridge_scan_gaps(
    hm: HeightMap, laser: LaserGeometry, microsteps: np.ndarray,
    factor: float = DEFAULT_BRIDGE_FACTOR, *, frames: CellFrames | None = None,
    missing: np.ndarray | None = None,
) -> HeightMap:
    """:func:`bridge_sweep_gaps` of a scan's map, with limits from its laser geometry.

    ``microsteps``: the stepper position of every frame the scan lists (those whose image is
    missing included, flagged in ``missing``, so that a missing frame does not widen the local
    spacing); their stripes lie on the floor at ``laser.floor_x(microsteps)`` (world X, mm, at
    the grid's middle Y) and sweep along X; a gap may span ``factor`` local spacings plus a
    cell (:func:`sweep_gap_limits_mm`), and never a missing frame (with ``frames``, the frames
    that measured each cell). ``factor`` 0 returns ``hm`` unchanged.
    """
    if factor <= 0 or len(microsteps) < 2:
        return hm
    y_mid = float(np.mean(hm.y_mm))
    xs = laser.floor_x(np.asarray(microsteps, dtype=np.float64), y_mid)
    return bridge_sweep_gaps(hm, sweep_gap_limits_mm(xs, hm.x_mm, hm.cell_mm, factor), "x",
                             frames=frames, missing=missing)


def scanned_area(grid: GridSpec, camera, laser: LaserGeometry,
                 microsteps: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: the cells of ``grid`` the scan swept and the camera sees: between the
    floor stripes of the first and last of ``microsteps`` (per grid row, at Z = 0), with the
    cell centre at Z = 0 inside the image of ``camera`` (a
    :class:`~dozervision.camera.model.CameraModel` with a floor pose)."""
    ms = np.asarray(microsteps, dtype=np.float64)
    out = np.zeros(grid.shape, bool)
    if ms.size == 0:
        return out
    xs = laser.floor_x(ms[[0, -1]][:, None], grid.y_mm[None, :])
    lo, hi = np.nanmin(xs, axis=0), np.nanmax(xs, axis=0)  # per grid row
    w, h = camera.image_size
    rows = max(1, 2**18 // grid.nx)  # a block of rows at a time: a fine grid is big
    for r0 in range(0, grid.ny, rows):
        y = grid.y_mm[r0:r0 + rows]
        cx, cy = np.meshgrid(grid.x_mm, y)
        swept = (cx >= lo[r0:r0 + rows, None]) & (cx <= hi[r0:r0 + rows, None])
        uv = camera.world_to_pixel(np.stack([cx, cy, np.zeros_like(cx)], axis=-1))
        seen = ((uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0)
                & (uv[..., 1] <= h - 1))
        out[r0:r0 + rows] = swept & seen
    return out


# --------------------------------------------------------------------------------------------
# Mean heights and differences
# --------------------------------------------------------------------------------------------


def mean_height_along_x(hm: HeightMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x_mm, mean_mm, fraction_known): for each X column, the mean height of its known cells
    across Y (mm; NaN if none is known) and the fraction (0..1) of its cells that are known.

    The thesis's Fig. 5.1. Unknown cells are excluded, never counted as zero.
    """
    known = hm.known
    k = known.sum(axis=0)
    total = np.where(known, hm.height_mm, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(k > 0, total / k, np.nan)
    return hm.x_mm.copy(), mean, k / hm.shape[0]


@dataclass(frozen=True)
class VolumeChange:
    """Material moved between two height maps of the same grid (pre -> post).

    ``removed_cm3`` is the volume where the surface went down, ``added_cm3`` where it went up,
    both positive, over the cells known in both maps; ``net_cm3 = added - removed``. Changes of
    at most ``threshold_mm`` in a cell are ignored for removed and added (not for net): per-cell
    noise of sd s would otherwise add about 0.4 s x area to each. ``cells_filled``: compared
    cells that are filled (not measured) in either map.
    """

    removed_cm3: float
    added_cm3: float
    net_cm3: float
    cells_compared: int
    cells_total: int
    cell_mm: float
    threshold_mm: float
    max_lowering_mm: float
    max_raise_mm: float
    cells_lowered: int
    cells_raised: int
    cells_filled: int

    @property
    def area_compared_cm2(self) -> float:
        """Floor area of the compared cells, cm^2."""
        return self.cells_compared * self.cell_mm**2 / 100.0

    @property
    def fraction_compared(self) -> float:
        """Compared cells as a fraction (0..1) of the grid."""
        return self.cells_compared / self.cells_total

    @property
    def fraction_compared_filled(self) -> float:
        """Compared cells filled in either map, as a fraction (0..1) of the compared cells."""
        return self.cells_filled / self.cells_compared if self.cells_compared else 0.0

    def as_dict(self) -> dict:
        """Plain JSON-ready numbers."""
        return {
            "removed_cm3": self.removed_cm3, "added_cm3": self.added_cm3,
            "net_cm3": self.net_cm3, "cells_compared": self.cells_compared,
            "cells_total": self.cells_total,
            "fraction_compared": self.fraction_compared,
            "area_compared_cm2": self.area_compared_cm2, "cell_mm": self.cell_mm,
            "threshold_mm": self.threshold_mm, "max_lowering_mm": self.max_lowering_mm,
            "max_raise_mm": self.max_raise_mm, "cells_lowered": self.cells_lowered,
            "cells_raised": self.cells_raised, "cells_filled": self.cells_filled,
        }


def height_difference(pre: HeightMap, post: HeightMap, use_filled: bool = False) -> np.ndarray:
    """post - pre per cell (mm, (ny, nx)); NaN where either is unknown.

    Filled cells count as unknown unless ``use_filled``. Raises :class:`GridMismatchError` if the
    maps are on different grids: there is no resampling, since both maps of a pass come from one
    rig configuration and resampling would average across cells and invent values at edges.
    """
    pre.grid.check_same(post.grid)
    a, b = pre.height_mm, post.height_mm
    if not use_filled:
        a = np.where(pre.filled, np.nan, a)
        b = np.where(post.filled, np.nan, b)
    return b - a


def volume_change(
    pre: HeightMap, post: HeightMap, threshold_mm: float = 0.0, use_filled: bool = False
) -> VolumeChange:
    """Volume removed and added (cm^3) from ``pre`` to ``post`` over the cells known in both.

    Each compared cell contributes |post - pre| x cell area to removed (surface went down) or
    added (went up) when the change exceeds ``threshold_mm``. Filled cells are not compared
    unless ``use_filled``. Different grids raise :class:`GridMismatchError` (no resampling).
    """
    if not threshold_mm >= 0:
        raise ValueError(f"threshold must be >= 0 mm, got {threshold_mm}")
    d = height_difference(pre, post, use_filled)
    both = np.isfinite(d)
    dd = d[both]
    area_cm2 = pre.cell_mm**2 / 100.0  # cm^2 per cell; mm x cm^2 / 10 = cm^3
    down = dd < -threshold_mm
    up = dd > threshold_mm
    return VolumeChange(
        removed_cm3=float(-dd[down].sum() * area_cm2 / 10.0),
        added_cm3=float(dd[up].sum() * area_cm2 / 10.0),
        net_cm3=float(dd.sum() * area_cm2 / 10.0),
        cells_compared=int(dd.size), cells_total=int(d.size), cell_mm=pre.cell_mm,
        threshold_mm=float(threshold_mm),
        max_lowering_mm=float(max(0.0, -dd.min())) if dd.size else 0.0,
        max_raise_mm=float(max(0.0, dd.max())) if dd.size else 0.0,
        cells_lowered=int(down.sum()), cells_raised=int(up.sum()),
        cells_filled=int(np.count_nonzero(both & (pre.filled | post.filled))),
    )
