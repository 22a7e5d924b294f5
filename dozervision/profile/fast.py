"""The fast method: region sums from prefix tables of the map, along the regions' edges.

World frame of SPEC.md (mm, Z up). For a field g on the cells (the known height, the known
indicator, the filled indicator: zero outside the map), let Phi(x, y) be the integral of g over
(-inf, x] x (-inf, y] (the summed-area table, made continuous), F_x = dPhi/dy (the integral of g
along X up to x in the row of y) and F_y = dPhi/dx. For a region R with counter-clockwise
boundary, Green's theorem gives

    integral of g over R = sum over the edges e of  J_x(e),   J_x(e) = integral along e of F_x dy,

and along any edge J_x(e) + J_y(e) = Phi(end) - Phi(start), J_y(e) = integral along e of F_y dx.
An edge that is shallow (|dy| <= |dx|) is split where it crosses the rows: within row r, F_x is
a piecewise-linear function of x with antiderivative T_r (piecewise quadratic, tabulated at the
cell edges), so its piece gives (dy/dx) (T_r(x2) - T_r(x1)); summed over the pieces, J_x(e) =
(dy/dx) (T(end) - T(start) + the row-to-row steps of T where e crosses a row line). A steep edge
takes J_y from the same construction on the transposed field, and Phi(end) - Phi(start).

Every step is exact (the same area-weighted sums as :mod:`dozervision.profile.variables`, up to
rounding: |dy/dx| <= 1 always multiplies, never divides), and the work per region is the number
of grid lines its edges cross along their shorter axis, not the cells it covers. The tables are
built once per map (:func:`profile_tables`, ~0.1-0.3 s for 600 x 250 cells).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dozervision.laser.heightmap import HeightMap

#: the fields summed: the known height (mm), the known and the filled indicators
FIELDS = 3
#: poses' edges handled at once (bounds the working memory to ~50 MB)
_CHUNK_EDGES = 40_000


@dataclass(frozen=True, eq=False)
class _Axis:
    """The tables of one orientation (rows of the map, or rows of its transpose).

    ``x0``/``y0`` mm the grid's lower edges in this orientation, ``nx`` x ``ny`` cells.
    ``t``: ((ny + 2) * (nx + 2), 9) per padded row and column (-1..ny, -1..nx): T, F_x at the
    cell's left edge, g, each for the three fields. ``d``: ((nx + 2) * (ny + 3), 9): the same
    for T_(j-1) - T_j at row line j (-1..ny+1), column by column (an edge's crossings of
    successive row lines are neighbours in memory).
    """

    x0: float
    y0: float
    nx: int
    ny: int
    t: np.ndarray
    d: np.ndarray

    @property
    def d_rows(self) -> np.ndarray:
        """``d`` as one 72-byte item per row (one gather of whole rows)."""
        return self.d.view(np.dtype((np.void, self.d.itemsize * 9))).ravel()


@dataclass(frozen=True, eq=False)
class ProfileTables:
    """The prefix tables of one height map for the fast method (read-only arrays).

    ``heightmap``: the map; ``rows``/``cols``: the tables of the map and of its transpose;
    ``phi``: ((ny + 2) * (nx + 2), 12) per padded cell: Phi at its lower-left corner, dPhi/dx
    there per mm of x (the column sum of g below), F_x at the cell's left edge and g, for the
    three fields.
    """

    heightmap: HeightMap
    rows: _Axis
    cols: _Axis
    phi: np.ndarray
    #: the four tables of ``rows`` and ``cols`` one after the other, one 72-byte item a row
    every: np.ndarray
    #: (2, 8) per orientation (rows, cols): x0, y0, nx, ny, offsets of t and d in ``every``,
    #: the row length of t (nx + 2) and the column length of d (ny + 3)
    params: np.ndarray

    @property
    def cell_mm(self) -> float:
        return self.heightmap.cell_mm


def _fields(hm: HeightMap) -> np.ndarray:
    """(ny, nx, 3): the known height (0 where unknown), known, filled."""
    known = np.isfinite(hm.height_mm)
    return np.stack([np.where(known, hm.height_mm, 0.0), known.astype(np.float64),
                     hm.filled.astype(np.float64)], axis=-1)


def _padded_row_tables(g: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """(T, S, f), each (ny + 2, nx + 2, 3), padded with a row and column each side: S the
    integral of g along X from the map's left edge to each cell's left edge (the last column
    the row's total), T the integral of S, f = g (zero in the padding)."""
    ny, nx, k = g.shape
    f = np.zeros((ny + 2, nx + 2, k))
    f[1:-1, 1:-1] = g
    s = np.zeros_like(f)
    s[1:-1, 2:] = cell * np.cumsum(g, axis=1)
    t = np.zeros_like(f)
    t[1:-1, 2:] = np.cumsum(cell * s[1:-1, 1:-1] + 0.5 * cell * cell * g, axis=1)
    return t, s, f


def _axis(g: np.ndarray, x0: float, y0: float, cell: float) -> _Axis:
    ny, nx, _ = g.shape
    t, s, f = _padded_row_tables(g, cell)
    table = np.concatenate([t, s, f], axis=-1)  # (ny + 2, nx + 2, 9)
    zero = np.zeros((1, nx + 2, 9))
    padded = np.concatenate([zero, table, zero])  # rows -2..ny+1
    diff = padded[:-1] - padded[1:]  # line j (-1..ny+1): row j-1 minus row j
    diff = diff.transpose(1, 0, 2)  # column-major
    return _Axis(x0, y0, nx, ny, _frozen(table.reshape(-1, 9)), _frozen(diff.reshape(-1, 9)))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def profile_tables(hm: HeightMap) -> ProfileTables:
    """The fast method's tables of ``hm`` (build once per map, use for any number of poses)."""
    g = _fields(hm)
    grid = hm.grid
    cell = grid.cell_mm
    rows = _axis(g, grid.x0_mm, grid.y0_mm, cell)
    cols = _axis(np.ascontiguousarray(g.transpose(1, 0, 2)), grid.y0_mm, grid.x0_mm, cell)
    parts = [rows.t, rows.d, cols.t, cols.d]
    flat = _frozen(np.concatenate(parts))
    base = np.cumsum([0] + [len(a) for a in parts])
    # the four tables become views of the one array (no second copy)
    rows, cols = (replace(ax, t=flat[base[2 * i]:base[2 * i + 1]],
                          d=flat[base[2 * i + 1]:base[2 * i + 2]])
                  for i, ax in enumerate((rows, cols)))
    every = flat.view(np.dtype((np.void, 72))).ravel()
    params = np.array([[ax.x0, ax.y0, ax.nx, ax.ny, base[2 * i], base[2 * i + 1], ax.nx + 2,
                        ax.ny + 3] for i, ax in enumerate((rows, cols))])
    _, s, f = _padded_row_tables(g, cell)
    big = np.zeros_like(s)  # Phi at each padded cell's lower-left corner
    big[1:, :] = np.cumsum(cell * s[:-1], axis=0)
    col = np.zeros_like(f)  # dPhi/dx along the cell's lower edge: the column's sum below
    col[1:, :] = np.cumsum(cell * f[:-1], axis=0)
    phi = np.concatenate([big, col, s, f], axis=-1).reshape(-1, 12)
    return ProfileTables(hm, rows, cols, _frozen(phi), every, _frozen(params))


def _cells(v: np.ndarray, origin: np.ndarray | float, cell: float, top: np.ndarray | int
           ) -> np.ndarray:
    """Cell index of each coordinate ``v`` along one axis, clipped to the padding -1..top."""
    return np.minimum(np.maximum(np.floor((v - origin) / cell), -1), top).astype(np.int64)


def _quad(rows: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(N, 3): T + S d + g d^2 / 2 of the gathered (N, 9) rows at offsets ``d`` (N,) mm."""
    return rows[:, 0:3] + d[:, None] * (rows[:, 3:6] + (0.5 * d)[:, None] * rows[:, 6:9])


def _phi(tab: ProfileTables, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 3) Phi at the points (x, y) mm for the three fields."""
    g = tab.heightmap.grid
    cell = g.cell_mm
    c = _cells(x, g.x0_mm, cell, g.nx)
    r = _cells(y, g.y0_mm, cell, g.ny)
    d = x - (g.x0_mm + c * cell)
    e = y - (g.y0_mm + r * cell)
    v = tab.phi[(r + 1) * (g.nx + 2) + c + 1]
    return v[:, 0:3] + d[:, None] * v[:, 3:6] + e[:, None] * (v[:, 6:9] + d[:, None] * v[:, 9:12])


def _shallow_sums(ax: _Axis, cell: float, xa: np.ndarray, ya: np.ndarray, xb: np.ndarray,
                  yb: np.ndarray) -> np.ndarray:
    """(E, 3) J_x of shallow edges (|yb - ya| <= |xb - xa|) in the orientation ``ax``."""
    dx, dy = xb - xa, yb - ya
    k = np.where(dx != 0, dy / np.where(dx != 0, dx, 1.0), 0.0)
    # coordinates in cells from the grid's lower-left corner
    ua, va = (xa - ax.x0) / cell, (ya - ax.y0) / cell
    ra = np.floor(va).astype(np.int64)
    rb = np.floor((yb - ax.y0) / cell).astype(np.int64)
    w = ax.nx + 2
    ends = np.concatenate([xa, xb])
    r_ends = np.clip(np.concatenate([ra, rb]), -1, ax.ny)
    c_ends = _cells(ends, ax.x0, cell, ax.nx)
    vals = _quad(ax.t[(r_ends + 1) * w + c_ends + 1], ends - (ax.x0 + c_ends * cell))
    n_e = len(xa)
    total = vals[n_e:] - vals[:n_e]
    # the row lines crossed: j in lo+1..hi; only lines 0..ny have a step (rows outside are 0)
    j0 = np.maximum(np.minimum(ra, rb) + 1, 0)
    n = np.maximum(np.minimum(np.maximum(ra, rb), ax.ny) - j0 + 1, 0)
    n_all = int(n.sum())
    if n_all:
        some = n > 0
        first = np.cumsum(n) - n
        j = np.repeat(j0 - first, n) + np.arange(n_all)
        inv = np.where(dy != 0, dx / np.where(dy != 0, dy, 1.0), 0.0)
        u = np.repeat(ua, n) + (j - np.repeat(va, n)) * np.repeat(inv, n)  # X of the crossing
        c = np.clip(np.floor(u), -1, ax.nx)
        d = (u - c) * cell
        idx = (c.astype(np.int64) + 1) * (ax.ny + 3) + j + 1
        steps = _quad(np.take(ax.d_rows, idx).view(np.float64).reshape(n_all, 9), d)
        sums = np.add.reduceat(steps, first[some], axis=0)
        total[some] += np.sign(dy[some])[:, None] * sums
    return k[:, None] * total


def polygon_sums(tab: ProfileTables, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(P, 3) integrals over the polygons with counter-clockwise corners (x, y) (P, V) mm of
    the known height (mm^3), the known area and the filled area (mm^2). A polygon with a
    corner that is not finite gets zeros."""
    bad = ~(np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1))
    x = np.where(bad[:, None], 0.0, x)
    y = np.where(bad[:, None], 0.0, y)
    p, v = x.shape
    out = np.empty((p, FIELDS))
    per = max(1, _CHUNK_EDGES // v)
    for s in range(0, p, per):
        out[s:s + per] = _chunk_sums(tab, x[s:s + per], y[s:s + per])
    out[bad] = 0.0
    return out


def _chunk_sums(tab: ProfileTables, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    p, v = x.shape
    cell = tab.cell_mm
    xa, ya = x.ravel(), y.ravel()
    xb, yb = np.roll(x, -1, axis=1).ravel(), np.roll(y, -1, axis=1).ravel()
    steep = np.abs(yb - ya) > np.abs(xb - xa)
    edge = np.empty((p * v, FIELDS))
    flat = ~steep
    edge[flat] = _shallow_sums(tab.rows, cell, xa[flat], ya[flat], xb[flat], yb[flat])
    if np.any(steep):
        # J_x = Phi(end) - Phi(start) - J_y, J_y from the transposed tables (x and y swapped)
        j_y = _shallow_sums(tab.cols, cell, ya[steep], xa[steep], yb[steep], xb[steep])
        ends = _phi(tab, np.concatenate([xa[steep], xb[steep]]),
                    np.concatenate([ya[steep], yb[steep]]))
        m = int(np.count_nonzero(steep))
        edge[steep] = ends[m:] - ends[:m] - j_y
    return edge.reshape(p, v, FIELDS).sum(axis=1)


def few_polygon_sums(tab: ProfileTables, xs: list[float], ys: list[float],
                     verts: int = 4) -> np.ndarray:
    """:func:`polygon_sums` of a few polygons (a live frame's five regions) with fewer numpy
    calls: all edges in one pass, one gather. ``xs``, ``ys``: the corners, ``verts`` per
    polygon one polygon after the other, counter-clockwise, finite (mm). Returns (R, 3)."""
    n = len(xs)
    nxt = [i + 1 - verts if (i + 1) % verts == 0 else i + 1 for i in range(n)]
    xb, yb = [xs[i] for i in nxt], [ys[i] for i in nxt]
    steep = [abs(yb[i] - ys[i]) > abs(xb[i] - xs[i]) for i in range(n)]
    # every edge as a shallow one: (u, v) = (x, y) on the rows, (y, x) on the columns
    e = np.array([[ys[i], xs[i], yb[i], xb[i]] if steep[i] else [xs[i], ys[i], xb[i], yb[i]]
                  for i in range(n)]).T
    p = tab.params[np.array(steep, dtype=np.intp)].T  # (8, n)
    cell = tab.cell_mm
    uv = (e - p[[0, 1, 0, 1]]) / cell  # in cells from the grid's corner
    fl = np.floor(uv)
    du, dv = uv[2] - uv[0], uv[3] - uv[1]
    k = np.divide(dv, du, out=np.zeros(n), where=du != 0)
    inv = np.divide(du, dv, out=np.zeros(n), where=dv != 0)
    # T at both ends
    r = np.minimum(np.maximum(fl[[1, 3]], -1), p[3])
    c = np.minimum(np.maximum(fl[[0, 2]], -1), p[2])
    idx_t = p[4] + (r + 1) * p[6] + c + 1
    d_t = (uv[[0, 2]] - c) * cell
    # the row lines crossed, padded to the most any edge crosses (the rest read a zero row)
    j0 = np.maximum(np.minimum(fl[1], fl[3]) + 1, 0)
    j1 = np.minimum(np.maximum(fl[1], fl[3]), p[3])
    kmax = max(int((j1 - j0).max()) + 1, 1)
    jj = j0[:, None] + np.arange(kmax)
    u = uv[0][:, None] + (jj - uv[1][:, None]) * inv[:, None]
    cc = np.minimum(np.maximum(np.floor(u), -1), p[2][:, None])
    d_c = (u - cc) * cell
    idx_c = np.where(jj <= j1[:, None], p[5][:, None] + (cc + 1) * p[7][:, None] + jj + 1,
                     p[5][:, None])
    idx = np.concatenate([idx_t.ravel(), idx_c.ravel()]).astype(np.intp)
    vals = _quad(np.take(tab.every, idx).view(np.float64).reshape(-1, 9),
                 np.concatenate([d_t.ravel(), d_c.ravel()]))
    ends = vals[:2 * n].reshape(2, n, FIELDS)
    steps = vals[2 * n:].reshape(n, kmax, FIELDS).sum(axis=1)
    j = k[:, None] * (ends[1] - ends[0] + np.sign(dv)[:, None] * steps)
    # steep edges: J_x = Phi(end) - Phi(start) - J_y
    ph = _phi(tab, np.array(xs), np.array(ys))
    jump = np.where(np.array(steep)[:, None], ph[nxt] - ph, 0.0)
    sign = np.where(np.array(steep), -1.0, 1.0)
    return (jump + sign[:, None] * j).reshape(-1, verts, FIELDS).sum(axis=1)
