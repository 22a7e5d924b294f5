"""The fast method of the profile variables (prefix tables along the regions' edges) against the
exact cell-overlap method and an independent polygon clip (shapely), on the synthetic pile and
on random maps, for arrays of poses and for the one-pose path of a live frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_profile_variables import (
    CELL,
    GEOM,
    NX,
    NY,
    make_map,
    poses_at,
    random_map,
    reference_polygon,
    reference_stats,
)

from dozervision.profile.fast import polygon_sums
from dozervision.profile.variables import (
    REGION_VARIABLES,
    VARIABLES,
    PoseArrays,
    RobotGeometry,
    prepare,
    profile_at,
    profile_variables,
    region_stats,
    regions,
)
from dozervision.synth.scan import make_pile
from dozervision.tracking.tracker import Pose

pytestmark = pytest.mark.slow  # the exact method over 10,000 poses: ~1-2 min on 2 cores


@pytest.fixture(scope="module")
def pile_map():
    """The synthetic pile's true heights at the default grid's cell centres (2 mm cells), 5 %
    of the cells unknown and 3 % filled."""
    x = (np.arange(NX) + 0.5) * CELL
    y = -500 + (np.arange(NY) + 0.5) * CELL
    X, Y = np.meshgrid(x, y)
    h = make_pile(0).height(X, Y).astype(np.float64)
    rng = np.random.default_rng(11)
    h[rng.random(h.shape) < 0.05] = np.nan
    return make_map(h, rng.random(h.shape) < 0.03)


def random_poses(n: int, max_heading: float, seed: int, x=(250, 1000), y=(-400, -100)):
    rng = np.random.default_rng(seed)
    return poses_at(rng.uniform(*x, n), rng.uniform(*y, n),
                    rng.uniform(-max_heading, max_heading, n))


def assert_same(fast, exact, tol_mm: float) -> None:
    assert np.array_equal(fast.flags, exact.flags)
    for name in VARIABLES:
        f, e = fast.values[name], exact.values[name]
        assert np.array_equal(np.isnan(f), np.isnan(e)), name
        assert np.nanmax(np.abs(f - e), initial=0.0) <= tol_mm, name
    for name in REGION_VARIABLES:
        for a, b in ((fast.known_share, exact.known_share),
                     (fast.filled_share, exact.filled_share)):
            assert np.nanmax(np.abs(a[name] - b[name]), initial=0.0) <= 1e-9, name
    assert np.allclose(fast.known_min, exact.known_min, atol=1e-9, equal_nan=True)


def test_fast_within_the_bound_over_10000_poses_on_the_synthetic_pile(pile_map):
    """The bound the fast method must meet (<= 0.02 mm at |heading| <= 30 deg); being exact
    up to rounding, it meets 1e-6 mm."""
    poses = random_poses(10_000, 30.0, seed=1)
    fast = profile_variables(prepare(pile_map), poses, GEOM, method="fast")
    exact = profile_variables(pile_map, poses, GEOM, method="exact")
    assert np.count_nonzero(fast.flags == 127) > 8000  # mostly known: a real comparison
    assert_same(fast, exact, 1e-6)


@pytest.mark.parametrize("form", ["rotated", "thesis"])
def test_fast_equals_exact_at_any_heading_and_off_the_map(pile_map, form):
    # poses over the whole map and past its edges: regions half outside, x_a past the edge
    poses = random_poses(1500, 180.0, seed=2, x=(-100, 1300), y=(-600, 100))
    fast = profile_variables(pile_map, poses, GEOM, form, method="fast")
    exact = profile_variables(pile_map, poses, GEOM, form, method="exact")
    states = {s for n in VARIABLES for s in fast.state(n)}
    assert {"known", "sparse", "past_edge"} <= states
    assert_same(fast, exact, 1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_matches_the_polygon_clip(seed):
    hm = random_map(seed)
    tables = prepare(hm)
    rng = np.random.default_rng(seed + 5)
    for _ in range(20):
        xb, yb, th = rng.uniform(300, 900), rng.uniform(-400, -100), rng.uniform(-180, 180)
        rects = regions(poses_at(xb, yb, th), GEOM)
        for name in REGION_VARIABLES:
            st = region_stats(tables, rects[name], "fast")
            mean, known, filled = reference_stats(hm, reference_polygon(name, xb, yb, th))
            assert abs(st.known_share[0] - known) < 1e-9
            assert abs(st.filled_share[0] - filled) < 1e-9
            if known > 0:
                assert abs(st.mean_mm[0] - mean) < 1e-6


def test_polygon_sums_of_a_tilted_plane_are_its_integral():
    """Over a plane z = a + b x + c y with every cell known, the sum of height over a polygon
    is the plane at the centroid of the cell-averaged field times the area; a square that
    covers whole cells gives the exact cell sum."""
    X, Y = np.meshgrid((np.arange(NX) + 0.5) * CELL, -500 + (np.arange(NY) + 0.5) * CELL)
    h = 3.0 + 0.01 * X - 0.02 * Y
    tables = prepare(make_map(h))
    # an axis-aligned square on cell edges: X 400..440, Y -300..-260 (20 x 20 cells)
    x = np.array([[400.0, 440.0, 440.0, 400.0]])
    y = np.array([[-300.0, -300.0, -260.0, -260.0]])
    s_h, s_k, s_f = polygon_sums(tables, x, y)[0]
    inside = (X > 400) & (X < 440) & (Y > -300) & (Y < -260)
    assert s_k == pytest.approx(1600.0, abs=1e-9)
    assert s_h == pytest.approx(h[inside].sum() * CELL * CELL, rel=1e-12)
    assert s_f == 0.0
    # a polygon with a NaN corner sums to nothing
    assert np.all(polygon_sums(tables, np.array([[0.0, 1.0, np.nan, 0.0]]),
                               np.array([[0.0, 0.0, 1.0, 1.0]])) == 0.0)


def test_one_pose_path_equals_the_arrays(pile_map):
    """profile_at on the tables (a live frame's path) gives the same numbers and bits as the
    arrays of poses, lost poses, poses off the map and past the removal edge included."""
    tables = prepare(pile_map)
    poses = random_poses(200, 180.0, seed=3, x=(-100, 1300), y=(-600, 100))
    edge = RobotGeometry(200, 50, 150, 200, 5, 0.5, removal_edge_x_mm=900.0)
    for geometry in (GEOM, edge):
        for form in ("rotated", "thesis"):
            many = profile_variables(tables, poses, geometry, form)
            for i in range(len(poses)):
                pose = Pose(0.0, i, poses.x_c_mm[i], poses.y_c_mm[i], poses.x_b_mm[i],
                            poses.y_b_mm[i], poses.heading_deg[i], 0.0, 0.0)
                one = profile_at(tables, pose, geometry, form)
                assert int(one.flags[0]) == int(many.flags[i])
                for name in VARIABLES:
                    a, b = float(one.values[name][0]), float(many.values[name][i])
                    assert (math.isnan(a) and math.isnan(b)) or abs(a - b) < 1e-9
                assert abs(one.known_min[0] - many.known_min[i]) < 1e-12
    lost = profile_at(tables, None, GEOM)
    assert int(lost.flags[0]) == 0 and all(np.isnan(lost.values[n][0]) for n in VARIABLES)
    nan_pose = Pose(0.0, 1, math.nan, math.nan, math.nan, math.nan, math.nan, 0.0, 0.0)
    assert int(profile_at(tables, nan_pose, GEOM).flags[0]) == 0


def test_method_names_and_sources():
    hm = make_map(np.full((NY, NX), 7.0))
    p = poses_at(600, -250, 12.0)
    for source in (hm, prepare(hm)):
        for method in ("auto", "exact", "fast"):
            r = profile_variables(source, p, GEOM, method=method)
            assert r.values["h_b_mm"][0] == pytest.approx(7.0, abs=1e-9)
    with pytest.raises(ValueError, match="method"):
        profile_variables(hm, p, GEOM, method="quick")
    with pytest.raises(ValueError, match="regions"):
        profile_at(prepare(hm), Pose(0.0, 0, 480, -250, 600, -250, 0, 0, 0), GEOM, "square")
    assert len(PoseArrays.from_poses([None])) == 1
