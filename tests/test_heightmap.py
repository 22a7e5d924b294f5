"""Height maps against known height fields: gridding, merge, hole fill, volumes, files."""

from __future__ import annotations

import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from scipy.special import erf

from dozervision.config import default_rig
from dozervision.errors import UserError
from dozervision.laser.heightmap import (
    GridMismatchError,
    GridSpec,
    HeightMap,
    PartialGrid,
    accumulate,
    bridge_sweep_gaps,
    fill_small_holes,
    grid_points,
    mean_height_along_x,
    merge,
    sweep_gap_limits_mm,
    task_space_grid,
    volume_change,
)
from dozervision.laser.heightmap_files import (
    UNKNOWN_COLOUR,
    load_npz,
    plot_mean_height_along_x,
    save_difference_png,
    save_npz,
    save_ply,
    save_png,
    write_ply_numpy,
)

X_RANGE = (0.0, 1200.0)  # the reference rig's task space, mm
Y_RANGE = (-500.0, 0.0)


def sample(field, n: int, x_range=X_RANGE, y_range=Y_RANGE, noise_mm=0.0, seed=0) -> np.ndarray:
    """n points uniformly over the ranges, Z = field(X, Y) + Gaussian noise (mm)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(*x_range, n)
    y = rng.uniform(*y_range, n)
    return np.column_stack([x, y, field(x, y) + rng.normal(0.0, noise_mm, n)])


def slow_grid(points, cell, x0, y0, nx, ny):
    """Reference gridding, one point at a time."""
    s = np.zeros((ny, nx))
    c = np.zeros((ny, nx), int)
    for x, y, z in points:
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            continue
        ix, iy = math.floor((x - x0) / cell), math.floor((y - y0) / cell)
        if 0 <= ix < nx and 0 <= iy < ny:
            s[iy, ix] += z
            c[iy, ix] += 1
    with np.errstate(invalid="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan), c


def known_map(height: np.ndarray, cell: float = 2.0, x0: float = 0.0, y0: float = -500.0):
    """A HeightMap of given heights (NaN unknown), one point per known cell."""
    ny, nx = height.shape
    count = np.isfinite(height).astype(np.int64)
    return HeightMap(height, x0 + (np.arange(nx) + 0.5) * cell, y0 + (np.arange(ny) + 0.5) * cell,
                     count, np.zeros(height.shape, bool), cell)


# -- grid geometry ---------------------------------------------------------------------------


def test_task_space_grid_of_the_reference_rig():
    g = task_space_grid(default_rig())
    assert (g.x0_mm, g.y0_mm, g.nx, g.ny, g.cell_mm) == (0.0, -500.0, 600, 250, 2.0)
    assert g.extent == (0.0, 1200.0, -500.0, 0.0)
    assert g.x_mm[0] == 1.0 and g.x_mm[-1] == 1199.0 and g.y_mm[0] == -499.0
    assert GridSpec.from_ranges(2.0, (1200, 0), (0, -500)) == g  # either order
    assert GridSpec.from_ranges(3.0, (0, 10), (0, 3)).nx == 4  # last cell reaches past 10


def test_locate_is_half_open_and_marks_outside():
    g = GridSpec(0.0, -500.0, 600, 250, 2.0)
    iy, ix = g.locate(np.array([0.0, 1.999, 2.0, 1199.9, 1200.0, -0.1, np.nan]),
                      np.array([-500.0, -498.0, -0.001, -1.0, -1.0, -1.0, -1.0]))
    assert ix.tolist() == [0, 0, 1, 599, -1, -1, -1]
    assert iy.tolist() == [0, 1, 249, 249, -1, -1, -1]


# -- gridding against known fields -----------------------------------------------------------


@pytest.mark.parametrize("name", ["plane", "ramp", "mound"])
def test_grid_means_match_the_true_field(name):
    cell, sd = 4.0, 0.3
    x_range, y_range = (100.0, 500.0), (-300.0, -100.0)
    if name == "plane":
        def field(x, y):
            return 5.0 + 0.01 * x - 0.02 * y

        def cell_mean(xc, yc):  # a linear field's mean over a cell is its centre value
            return field(xc, yc)
    elif name == "ramp":  # 0 up to x = 200, rising 0.1 mm/mm to 20 mm at x = 400, then flat
        def field(x, y):
            return np.clip((x - 200.0) * 0.1, 0.0, 20.0) + 0 * y

        def cell_mean(xc, yc):  # kinks fall on cell edges (200, 400 are multiples of 4)
            return field(xc, yc)
    else:  # Gaussian mound, 20 mm high, sd 40 mm: its cell mean is a product of erf terms
        s, cx, cy = 40.0, 300.0, -200.0

        def field(x, y):
            return 20.0 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))

        def avg(c, u0):
            a = (c - cell / 2 - u0) / (s * math.sqrt(2))
            b = (c + cell / 2 - u0) / (s * math.sqrt(2))
            return s * math.sqrt(math.pi / 2) * (erf(b) - erf(a)) / cell

        def cell_mean(xc, yc):
            return 20.0 * avg(xc, cx) * avg(yc, cy)

    pts = sample(field, 1_000_000, x_range, y_range, noise_mm=sd, seed=3)
    hm = grid_points(pts, cell, x_range, y_range)
    assert hm.shape == (50, 100) and hm.coverage == 1.0 and hm.points_outside == 0
    xs, ys = hm.centres()
    err = hm.height_mm - cell_mean(xs, ys)
    # ~200 points per cell: the noise of a mean is 0.3/sqrt(200) = 0.02 mm; sampling scatter
    # of the points inside a cell adds slope x cell / sqrt(12 n): at most 0.03 mm here
    n = hm.count
    assert n.min() > 120
    assert np.sqrt(np.mean(err**2)) < 0.04, name
    assert np.abs(err).max() < 0.2, name


def test_cells_without_points_stay_unknown():
    # points only in a disc of radius 100 mm and a band: nothing elsewhere is invented
    rng = np.random.default_rng(1)
    r = 100 * np.sqrt(rng.uniform(0, 1, 50_000))
    a = rng.uniform(0, 2 * np.pi, 50_000)
    disc = np.column_stack([600 + r * np.cos(a), -250 + r * np.sin(a), np.full(r.size, 7.0)])
    hm = grid_points(disc, 2.0, X_RANGE, Y_RANGE)
    assert np.all(np.isnan(hm.height_mm[hm.count == 0]))
    assert np.all(hm.height_mm[hm.count > 0] == 7.0)
    assert not hm.filled.any()
    xs, ys = hm.centres()
    far = np.hypot(xs - 600, ys + 250) > 102
    assert np.all(hm.count[far] == 0)
    assert 0.04 < hm.coverage < 0.06 and hm.known_fraction == hm.coverage
    assert hm.n_points == 50_000


def test_bincount_matches_slow_reference_including_edges_outside_and_nan():
    rng = np.random.default_rng(7)
    pts = np.column_stack([rng.uniform(-5, 35, 400), rng.uniform(-25, 5, 400),
                           rng.normal(3, 2, 400)])
    pts[:40, 0] = rng.integers(0, 11, 40) * 3.0  # exactly on cell edges, incl. both ends
    pts[40:60, 1] = rng.integers(-7, 1, 20) * 3.0
    pts[60, 0] = np.nan
    pts[61, 2] = np.inf
    pts[62, 1] = -np.inf
    grid = GridSpec(0.0, -21.0, 10, 7, 3.0)
    ref_h, ref_c = slow_grid(pts, 3.0, 0.0, -21.0, 10, 7)
    hm = accumulate(pts, grid).to_heightmap()
    np.testing.assert_array_equal(hm.count, ref_c)
    np.testing.assert_allclose(hm.height_mm, ref_h, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert hm.points_outside == len(pts) - ref_c.sum()
    # float32 points are binned exactly like float64 ones
    f32 = pts.astype(np.float32)
    np.testing.assert_array_equal(accumulate(f32, grid).count,
                                  accumulate(f32.astype(np.float64), grid).count)


def test_points_outside_are_ignored_and_counted():
    pts = np.array([[1.0, -1.0, 5.0], [-1.0, -1.0, 9.0], [1200.0, -1.0, 9.0],
                    [1.0, 0.0, 9.0], [1.0, -500.1, 9.0], [1.0, -1.0, np.nan]])
    hm = grid_points(pts, 2.0, X_RANGE, Y_RANGE)
    assert hm.points_outside == 5 and hm.n_points == 1
    assert hm.height_mm[249, 0] == 5.0


def test_merge_of_partial_grids_equals_one_pass():
    pts = sample(lambda x, y: 0.01 * x + np.sin(y / 30), 200_000, noise_mm=0.5, seed=5)
    pts = np.vstack([pts, [[-10.0, -1.0, 1.0]]])
    grid = task_space_grid(default_rig())
    whole = accumulate(pts, grid)
    parts = [accumulate(chunk, grid) for chunk in np.array_split(pts, 7)]
    merged = merge(parts)
    np.testing.assert_array_equal(merged.count, whole.count)
    np.testing.assert_allclose(merged.sum_mm, whole.sum_mm, rtol=1e-12, atol=1e-9)
    assert merged.outside == whole.outside == 1
    # frame-by-frame in place
    inplace = PartialGrid.empty(grid)
    for chunk in np.array_split(pts, 13):
        inplace.add(chunk)
    np.testing.assert_array_equal(inplace.count, whole.count)
    # the parts are untouched
    assert sum(int(p.count.sum()) for p in parts) == whole.count.sum()
    with pytest.raises(GridMismatchError, match="cell 2 mm vs 3 mm"):
        merge([whole, PartialGrid.empty(GridSpec(0.0, -500.0, 600, 250, 3.0))])
    with pytest.raises(ValueError):
        accumulate(np.zeros((5, 2)), grid)
    assert accumulate(np.zeros((0, 3)), grid).count.sum() == 0


def test_heightmap_keeps_its_invariants():
    hm = grid_points(np.array([[1.0, -1.0, 2.0]]), 2.0, X_RANGE, Y_RANGE)
    with pytest.raises(ValueError):
        hm.height_mm[0, 0] = 1.0  # read-only
    h = hm.height_mm.copy()
    h[0, 0] = 1.0  # a value without a point and not flagged filled: invented
    with pytest.raises(ValueError, match="without points"):
        HeightMap(h, hm.x_mm, hm.y_mm, hm.count, hm.filled, 2.0)
    with pytest.raises(ValueError, match="regular"):
        HeightMap(hm.height_mm, hm.x_mm * 1.01, hm.y_mm, hm.count, hm.filled, 2.0)
    with pytest.raises(ValueError, match="expected"):
        HeightMap(hm.height_mm[:, 1:], hm.x_mm, hm.y_mm, hm.count, hm.filled, 2.0)


# -- hole fill -------------------------------------------------------------------------------


def test_small_holes_are_filled_and_flagged_large_ones_stay_unknown():
    ny, nx = 40, 60
    xs, ys = np.meshgrid(np.arange(nx) * 2 + 1.0, np.arange(ny) * 2 - 499.0)
    plane = 3.0 + 0.05 * xs - 0.02 * ys
    h = plane.copy()
    h[5, 5] = np.nan  # 1 cell
    h[10, 10:13] = np.nan  # 3 cells
    h[20:22, 30:32] = np.nan  # 4 cells
    h[25:35, 40:50] = np.nan  # 100 cells: too large
    h[15:17, 20:23] = np.nan  # 6 cells: over the limit of 4
    h[0, 20] = np.nan  # 1 cell at the border: not enclosed
    hm = known_map(h)
    out = fill_small_holes(hm, max_hole_cells=4)
    filled = np.zeros(h.shape, bool)
    filled[5, 5] = filled[10, 10:13] = filled[20:22, 30:32] = True
    np.testing.assert_array_equal(out.filled, filled)
    np.testing.assert_allclose(out.height_mm[filled], plane[filled], atol=1e-9)  # harmonic
    assert np.all(np.isnan(out.height_mm[25:35, 40:50]))
    assert np.all(np.isnan(out.height_mm[15:17, 20:23]))
    assert np.isnan(out.height_mm[0, 20])
    assert np.all(out.count[filled] == 0)
    assert out.coverage == hm.coverage and out.known_fraction > hm.known_fraction
    assert np.isnan(hm.height_mm[5, 5]) and not hm.filled.any()  # the input is untouched
    assert fill_small_holes(hm, max_hole_cells=0) is hm
    bigger = fill_small_holes(hm, max_hole_cells=6)
    assert bigger.filled[15:17, 20:23].all() and not bigger.filled[25:35, 40:50].any()


def _striped(spacing_mm: float, cell: float = 2.0, nx: int = 200, ny: int = 30):
    """Points of a ramp Z = 4 + 0.02 X + 0.01 Y measured only on stripes ``spacing_mm`` apart
    along X (one every 0.5 mm along Y), as a sweep leaves them; and the ramp."""
    def ramp(x, y):
        return 4.0 + 0.02 * x + 0.01 * y
    xs = np.arange(1.3, nx * cell, spacing_mm)
    ys = np.arange(-500.0 + 0.25, -500.0 + ny * cell, 0.5)
    x, y = (a.ravel() for a in np.meshgrid(xs, ys))
    pts = np.column_stack([x, y, ramp(x, y)])
    return accumulate(pts, GridSpec(0.0, -500.0, nx, ny, cell)).to_heightmap(), xs, ramp


def test_sweep_gaps_are_bridged_between_stripes_and_flagged():
    hm, xs, ramp = _striped(4.4)
    assert 0.4 < hm.coverage < 0.6  # every other column of cells has no stripe
    out = bridge_sweep_gaps(hm, sweep_gap_limits_mm(xs, hm.x_mm, hm.cell_mm))
    cx, cy = hm.centres()
    inner = (cx > xs[0]) & (cx < xs[-1])
    assert out.known[inner].all()
    assert not out.known[cx < xs[0] - hm.cell_mm].any()  # open ends stay unknown
    new = out.filled
    assert new.any() and not (new & hm.measured).any() and np.all(out.count == hm.count)
    # a linear ramp is reproduced exactly up to the offset of each stripe inside its cell
    np.testing.assert_allclose(out.height_mm[new], ramp(cx, cy)[new], atol=0.02 * 1.0 + 1e-9)
    np.testing.assert_array_equal(out.height_mm[hm.measured], hm.height_mm[hm.measured])
    assert out.coverage == hm.coverage and out.known_fraction > 0.95
    # too tight a limit bridges nothing; zero-length work returns the map itself
    assert bridge_sweep_gaps(hm, 1.0) is hm


def test_sweep_gaps_beyond_the_limit_stay_unknown():
    hm, xs, _ = _striped(4.4)
    h = hm.height_mm.copy()
    count = hm.count.copy()
    h[:, 60:75] = np.nan  # a 30 mm laser shadow across the map
    count[:, 60:75] = 0
    hm = HeightMap(h, hm.x_mm, hm.y_mm, count, hm.filled, hm.cell_mm)
    limit = sweep_gap_limits_mm(xs, hm.x_mm, hm.cell_mm, factor=1.5)
    assert np.allclose(limit[10:-10], 1.5 * 4.4 + 2.0)
    out = bridge_sweep_gaps(hm, limit)
    assert not out.known[:, 60:75].any()
    assert out.known[:, 10:55].all()
    # along Y instead: the same map transposed gives the transposed answer
    t = HeightMap(h.T, hm.y_mm + 500.0, hm.x_mm - 500.0, count.T, hm.filled.T, hm.cell_mm)
    out_t = bridge_sweep_gaps(t, limit, axis="y")
    np.testing.assert_array_equal(out_t.filled, out.filled.T)
    with pytest.raises(ValueError, match="axis"):
        bridge_sweep_gaps(hm, limit, axis="z")


def _striped_frames(spacing_mm: float, missing: set[int], cell: float = 2.0):
    """:func:`_striped`'s ramp, stripe k measured by frame k unless k is in ``missing``: the
    gridded partial grid (tracking frames), the stripes' X and the missing flags."""
    xs = np.arange(1.3, 200 * cell, spacing_mm)
    ys = np.arange(-500.0 + 0.25, -500.0 + 30 * cell, 0.5)
    x, y = (a.ravel() for a in np.meshgrid(xs, ys))
    frame = np.broadcast_to(np.arange(xs.size), (ys.size, xs.size)).ravel()
    keep = ~np.isin(frame, sorted(missing))
    pts = np.column_stack([x, y, 4.0 + 0.02 * x + 0.01 * y])[keep]
    part = accumulate(pts, GridSpec(0.0, -500.0, 200, 30, cell), frame[keep])
    return part, xs, np.isin(np.arange(xs.size), sorted(missing))


def test_cells_keep_the_frames_that_measured_them():
    part, xs, _ = _striped_frames(4.4, set())
    frames = part.frames()
    col = np.floor(xs / 2.0).astype(int)
    np.testing.assert_array_equal(frames.first[0, col], np.arange(xs.size))
    assert (frames.first[part.count == 0] == np.iinfo(np.int32).max).all()
    assert (frames.last[part.count == 0] == -1).all()
    # split into two sparse halves and merged back: the same sums, counts and frames
    pts_all = part  # the whole, cut into two halves by X
    a = PartialGrid.empty(part.grid, True)
    for half in (slice(0, 100), slice(100, 200)):
        sub = PartialGrid(part.grid, np.zeros(part.grid.shape), np.zeros(part.grid.shape, int),
                          0, np.full(part.grid.shape, np.iinfo(np.int32).max, np.int32),
                          np.full(part.grid.shape, -1, np.int32))
        sub.sum_mm[:, half] = pts_all.sum_mm[:, half]
        sub.count[:, half] = pts_all.count[:, half]
        sub.frame_first[:, half] = pts_all.frame_first[:, half]
        sub.frame_last[:, half] = pts_all.frame_last[:, half]
        a.add_sparse(sub.sparse())
    np.testing.assert_array_equal(a.count, part.count)
    np.testing.assert_array_equal(a.frame_first, part.frame_first)
    np.testing.assert_array_equal(a.frame_last, part.frame_last)
    np.testing.assert_allclose(a.sum_mm, part.sum_mm)
    m = merge([part, a])
    assert m.tracks_frames and int(m.count.sum()) == 2 * int(part.count.sum())
    assert not merge([part, accumulate(np.zeros((0, 3)), part.grid)]).tracks_frames
    with pytest.raises(ValueError, match="frames"):
        part.add(np.zeros((1, 3)))


def test_no_bridge_spans_a_missing_frame():
    """Frames 20 and 21 missing: the gap from stripe 19 to stripe 22 stays unknown, though
    the limit (two spacings plus a cell, from the listed frames) would bridge one lost stripe
    elsewhere; every other gap is bridged."""
    part, xs, missing = _striped_frames(4.4, {20, 21, 50})
    hm = part.to_heightmap()
    limit = sweep_gap_limits_mm(xs, hm.x_mm, hm.cell_mm)
    plain = bridge_sweep_gaps(hm, limit)
    out = bridge_sweep_gaps(hm, limit, frames=part.frames(), missing=missing)
    cx, _ = hm.centres()
    gap_50 = (cx > xs[49] + 1.0) & (cx < xs[51] - 1.0)
    gap_20 = (cx > xs[19] + 1.0) & (cx < xs[22] - 1.0)
    assert plain.known[gap_50].all() and not out.known[gap_50].any()
    assert not out.known[gap_20].any()
    rest = (cx > xs[0]) & (cx < xs[-1]) & ~gap_50 & ~gap_20
    assert out.known[rest].all()
    np.testing.assert_array_equal(out.filled & ~gap_50, plain.filled & ~gap_50)
    # along Y (the transposed map) the same
    t = HeightMap(hm.height_mm.T, hm.y_mm + 500.0, hm.x_mm - 500.0, hm.count.T, hm.filled.T,
                  hm.cell_mm)
    out_t = bridge_sweep_gaps(t, limit, axis="y", frames=part.frames().transposed(),
                              missing=missing)
    np.testing.assert_array_equal(out_t.filled, out.filled.T)


def test_bridges_do_not_start_from_filled_cells():
    h = np.full((3, 12), np.nan)
    h[:, 0] = 1.0
    h[:, 8] = 5.0
    hm = known_map(h)
    filled = np.zeros(h.shape, bool)
    h2 = h.copy()
    h2[:, 4] = 9.0  # pretend an earlier fill put a value here
    filled[:, 4] = True
    hm2 = HeightMap(h2, hm.x_mm, hm.y_mm, hm.count, filled, hm.cell_mm)
    out = bridge_sweep_gaps(hm2, 16.0)
    # cells 1-3 and 5-7 lie between measured cells 0 and 8; cell 4 keeps its earlier value
    np.testing.assert_allclose(out.height_mm[0, 1:4], [1.5, 2.0, 2.5])
    assert out.height_mm[0, 4] == 9.0
    assert np.isnan(out.height_mm[0, 9:]).all()


# -- mean heights and volumes ----------------------------------------------------------------


def test_mean_height_along_x_excludes_unknown_cells():
    h = np.full((4, 3), np.nan)
    h[:, 0] = [1.0, 2.0, 3.0, 4.0]
    h[:2, 1] = [10.0, 20.0]
    hm = known_map(h, cell=1.0, x0=0.0, y0=0.0)
    x, mean, frac = mean_height_along_x(hm)
    np.testing.assert_array_equal(x, [0.5, 1.5, 2.5])
    np.testing.assert_allclose(mean[:2], [2.5, 15.0])
    assert np.isnan(mean[2])
    np.testing.assert_allclose(frac, [1.0, 0.5, 0.0])


def pile_field(height_mm, x_lo, x_hi, y_lo, y_hi):
    """A flat-topped box pile of given height over a rectangle (mm)."""
    def field(x, y):
        return np.where((x >= x_lo) & (x < x_hi) & (y >= y_lo) & (y < y_hi), height_mm, 0.0)
    return field


def test_volume_of_a_pile_lowered_from_20_to_15_mm():
    # a 20 mm pile over 300 x 100 mm is lowered to 15 mm: 5 mm x 300 cm^2 = 150 cm^3 removed;
    # a new 8 mm ridge over 200 x 50 mm beside it: 8 mm x 100 cm^2 = 80 cm^3 added
    pre_f = pile_field(20.0, 200, 500, -300, -200)

    def post_f(x, y):
        return pile_field(15.0, 200, 500, -300, -200)(x, y) + pile_field(8.0, 600, 800, -150,
                                                                         -100)(x, y)

    g = task_space_grid(default_rig())
    xs, ys = np.meshgrid(g.x_mm, g.y_mm)
    exact = volume_change(known_map(pre_f(xs, ys)), known_map(post_f(xs, ys)))
    assert exact.removed_cm3 == pytest.approx(150.0, rel=1e-12)
    assert exact.added_cm3 == pytest.approx(80.0, rel=1e-12)
    assert exact.net_cm3 == pytest.approx(-70.0, rel=1e-12)
    assert exact.cells_lowered == 150 * 50 and exact.cells_raised == 100 * 25
    assert exact.max_lowering_mm == pytest.approx(5.0) and exact.max_raise_mm == pytest.approx(8)

    # the same from noisy points of two scans: mean noise cancels in net, the threshold keeps it
    # out of removed/added
    pre = grid_points(sample(pre_f, 1_500_000, noise_mm=0.3, seed=1), 2.0, X_RANGE, Y_RANGE)
    post = grid_points(sample(post_f, 1_500_000, noise_mm=0.3, seed=2), 2.0, X_RANGE, Y_RANGE)
    vc = volume_change(pre, post, threshold_mm=1.0)
    # ~10 points per cell: a few cells of either scan got none (Poisson, e^-10) and are skipped
    assert 0.999 * vc.cells_total < vc.cells_compared < vc.cells_total
    assert vc.cells_compared == np.count_nonzero(pre.measured & post.measured)
    assert vc.removed_cm3 == pytest.approx(150.0, rel=0.01)
    assert vc.added_cm3 == pytest.approx(80.0, rel=0.01)
    raw = volume_change(pre, post)
    assert raw.net_cm3 == pytest.approx(-70.0, abs=1.0)
    assert raw.removed_cm3 > vc.removed_cm3  # the noise bias the threshold removes


def test_volume_counts_only_cells_known_in_both():
    g = GridSpec(0.0, 0.0, 10, 10, 2.0)
    pre = np.full(g.shape, 10.0)
    post = np.full(g.shape, 7.0)
    pre[:, :3] = np.nan  # 30 cells unknown before
    post[8:, :] = np.nan  # 20 unknown after, 6 of them also before
    vc = volume_change(known_map(pre, 2.0, 0, 0), known_map(post, 2.0, 0, 0))
    assert vc.cells_compared == 100 - 30 - 20 + 6
    assert vc.removed_cm3 == pytest.approx(56 * 3.0 * 4.0 / 1000)  # mm x mm^2 -> cm^3
    assert vc.added_cm3 == 0.0 and vc.fraction_compared == 0.56
    # filled cells are not compared unless asked
    hole = pre.copy()
    hole[5, 5] = np.nan
    pre_filled = fill_small_holes(known_map(hole, 2.0, 0, 0))
    assert pre_filled.filled[5, 5]
    post_map = known_map(post, 2.0, 0, 0)
    assert volume_change(pre_filled, post_map).cells_compared == 55
    assert volume_change(pre_filled, post_map, use_filled=True).cells_compared == 56


def test_volume_change_needs_the_same_grid():
    a = known_map(np.zeros((10, 10)), 2.0, 0, 0)
    for other, text in ((known_map(np.zeros((10, 10)), 3.0, 0, 0), "cell"),
                        (known_map(np.zeros((10, 11)), 2.0, 0, 0), "cells"),
                        (known_map(np.zeros((10, 10)), 2.0, 1.0, 0), "origin")):
        with pytest.raises(GridMismatchError, match=text):
            volume_change(a, other)


# -- files -----------------------------------------------------------------------------------


def _scene() -> HeightMap:
    pts = sample(lambda x, y: 15 * np.exp(-((x - 600) ** 2 + (y + 250) ** 2) / 2e4), 150_000,
                 noise_mm=0.2, seed=9)
    hm = grid_points(pts[(pts[:, 0] < 900) | (pts[:, 1] > -200)], 2.0, X_RANGE, Y_RANGE)
    return fill_small_holes(hm)


def test_npz_round_trip_is_exact(tmp_path):
    hm = _scene()
    assert hm.filled.any() and np.isnan(hm.height_mm).any()
    path = save_npz(hm, tmp_path / "sub" / "heightmap.npz")
    back = load_npz(path)
    for key in ("height_mm", "x_mm", "y_mm", "count", "filled"):
        a, b = getattr(hm, key), getattr(back, key)
        assert a.dtype == b.dtype, key
        np.testing.assert_array_equal(a, b)  # NaN positions included
    assert back.cell_mm == hm.cell_mm and back.points_outside == hm.points_outside
    with np.load(path) as data:
        assert {"height_mm", "x_mm", "y_mm", "count", "filled", "cell_mm"} <= set(data.files)


def test_load_npz_errors_name_the_file(tmp_path):
    hm = _scene()
    cases = {}
    cases["missing.npz"] = None
    (tmp_path / "text.npz").write_text("not a zip\n")
    cases["text.npz"] = "not a height map"
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    cases["other.npz"] = "missing height_mm"
    np.save(tmp_path / "bare.npy", np.zeros(3))
    cases["bare.npy"] = "bare .npy"
    np.savez(tmp_path / "shape.npz", height_mm=hm.height_mm[:, :-1], x_mm=hm.x_mm, y_mm=hm.y_mm,
             count=hm.count, filled=hm.filled, cell_mm=hm.cell_mm)
    cases["shape.npz"] = "height_mm is"
    np.savez(tmp_path / "grid.npz", height_mm=hm.height_mm, x_mm=hm.x_mm ** 1.01, y_mm=hm.y_mm,
             count=hm.count, filled=hm.filled, cell_mm=hm.cell_mm)
    cases["grid.npz"] = "regular"
    np.savez(tmp_path / "obj.npz", height_mm=np.array([None]), x_mm=hm.x_mm, y_mm=hm.y_mm,
             count=hm.count, filled=hm.filled, cell_mm=hm.cell_mm)
    cases["obj.npz"] = "not a height map"
    data = (tmp_path / "good.npz")
    save_npz(hm, data)
    (tmp_path / "cut.npz").write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    cases["cut.npz"] = "not a height map"
    for name, text in cases.items():
        with pytest.raises(UserError) as info:
            load_npz(tmp_path / name)
        msg = str(info.value)
        assert str(tmp_path / name) in msg and "\n" not in msg, msg
        if text:
            assert text in msg, msg
    with pytest.raises(UserError, match="not found"):
        load_npz(tmp_path / "missing.npz")


def test_png_is_written_with_unknown_cells_grey(tmp_path):
    hm = _scene()
    path = save_png(hm, tmp_path / "heightmap.png", title="scene")
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 800
    grey = np.array([round(255 * c) for c in UNKNOWN_COLOUR[::-1]])  # BGR
    n_grey = np.count_nonzero(np.all(np.abs(img.astype(int) - grey) <= 1, axis=2))
    assert n_grey > 5000  # the unmeasured quarter of the task space
    d = save_difference_png(hm, hm, tmp_path / "diff.png")
    assert cv2.imread(str(d)) is not None
    p = plot_mean_height_along_x([hm, hm], tmp_path / "mean_height.png", labels=["a", "b"])
    assert cv2.imread(str(p)) is not None


def _open3d():
    try:
        import open3d
    except ModuleNotFoundError as exc:  # a missing system library is a failure, not a skip
        if os.environ.get("CI"):
            raise
        pytest.skip(f"open3d not installed: {exc}")
    return open3d


def test_ply_of_a_height_map_and_of_points(tmp_path):
    o3d = _open3d()
    hm = _scene()
    path = save_ply(hm, tmp_path / "cloud.ply")
    pcd = o3d.io.read_point_cloud(str(path))
    assert len(pcd.points) == np.count_nonzero(hm.known)
    pts = np.asarray(pcd.points)
    known = hm.height_mm[hm.known]
    assert pts[:, 2].min() == pytest.approx(known.min()) and pts[:, 2].max() == pytest.approx(
        known.max())
    col = np.asarray(pcd.colors)
    assert col.shape == (len(pts), 3) and col.min() >= 0.0 and col.max() <= 1.0
    # coloured by height: the highest points are yellow (viridis's top), the floor purple
    assert col[np.argmax(pts[:, 2]), 1] > 0.8 and col[np.argmin(pts[:, 2]), 1] < 0.2
    raw = sample(lambda x, y: 0.01 * x, 10_000, seed=4)
    raw[0, 2] = np.nan
    pcd2 = o3d.io.read_point_cloud(str(save_ply(raw, tmp_path / "points.ply")))
    assert len(pcd2.points) == 9_999


def test_numpy_ply_writer_is_read_by_open3d(tmp_path):
    o3d = _open3d()
    pts = np.array([[0.0, -1.0, 2.0], [3.5, -4.0, 5.25]])
    rgb = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 1.0]])
    pcd = o3d.io.read_point_cloud(str(write_ply_numpy(pts, rgb, tmp_path / "n.ply")))
    np.testing.assert_array_equal(np.asarray(pcd.points), pts)
    np.testing.assert_allclose(np.asarray(pcd.colors), rgb, atol=1 / 255)


def test_importing_the_height_map_modules_loads_neither_open3d_nor_matplotlib():
    code = ("import sys, dozervision.laser.heightmap, dozervision.laser.heightmap_files, "
            "dozervision.commands.diff; "
            "print(sorted(m for m in ('open3d', 'matplotlib', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
