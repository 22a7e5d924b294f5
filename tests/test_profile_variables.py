"""The material-profile variables: the exact area-weighted method against analytic maps, an
independent polygon clip (shapely), dense point sampling, and the flags at the edges."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from dozervision.config import default_rig, parse_rig
from dozervision.errors import UserError
from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import load_npz, save_npz
from dozervision.link.protocol import Profile, ProfileValid
from dozervision.profile.variables import (
    REGION_VARIABLES,
    VARIABLES,
    PoseArrays,
    RobotGeometry,
    overlap_areas,
    post_heights,
    profile_at,
    profile_message,
    profile_variables,
    regions,
)
from dozervision.tracking.tracker import Pose

GEOM = RobotGeometry.from_rig(default_rig())
CELL = 2.0
NX, NY = 600, 250  # the default grid: X 0..1200, Y -500..0


def make_map(height: np.ndarray, filled: np.ndarray | None = None, cell: float = CELL,
             x0: float = 0.0, y0: float = -500.0) -> HeightMap:
    """A height map of the given cell heights (NaN unknown); ``filled`` cells flagged filled."""
    ny, nx = height.shape
    filled = np.zeros(height.shape, bool) if filled is None else filled & np.isfinite(height)
    count = np.where(np.isfinite(height) & ~filled, 1, 0)
    return HeightMap(height, x0 + (np.arange(nx) + 0.5) * cell, y0 + (np.arange(ny) + 0.5) * cell,
                     count, filled, cell)


def centres(shape: tuple[int, int] = (NY, NX)) -> tuple[np.ndarray, np.ndarray]:
    ny, nx = shape
    return np.meshgrid((np.arange(nx) + 0.5) * CELL, -500 + (np.arange(ny) + 0.5) * CELL)


def poses_at(x_b, y_b, heading_deg, back_mm: float = 120.0) -> PoseArrays:
    """Poses with the robot centre ``back_mm`` behind the blade point along the heading."""
    x_b, y_b, th = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, float))
                                         for a in (x_b, y_b, heading_deg)))
    r = np.radians(th)
    return PoseArrays(x_b, y_b, th, x_b - back_mm * np.cos(r), y_b - back_mm * np.sin(r))


def reference_polygon(name: str, x_b, y_b, heading_deg, back_mm=120.0, form="rotated"):
    """The region of ``name`` built independently of the library: shapely polygon."""
    g = GEOM
    t = math.radians(heading_deg)
    u = np.array([math.cos(t), math.sin(t)])
    left = np.array([-math.sin(t), math.cos(t)])
    b = np.array([x_b, y_b])
    c = b - back_mm * u
    across = {"h_b_mm": (b, g.blade_width_mm), "h_a_mm": (b + g.delta_a_mm * u, g.blade_width_mm),
              "h_c_mm": (c, g.robot_width_mm),
              "h_r_l_mm": (b + (g.blade_width_mm / 2 + g.ridge_width_mm / 2) * left,
                           g.ridge_width_mm),
              "h_r_r_mm": (b - (g.blade_width_mm / 2 + g.ridge_width_mm / 2) * left,
                           g.ridge_width_mm)}
    centre, width = across[name]
    if form == "thesis" and abs(math.cos(t)) < 1e-12:
        width = 0.0  # heading +-90 deg: the thesis's region is empty
    if form == "thesis":
        e1, e2 = centre + width / 2 * left, centre - width / 2 * left
        return shapely.box(centre[0] - g.epsilon_mm, min(e1[1], e2[1]),
                           centre[0] + g.epsilon_mm, max(e1[1], e2[1]))
    pts = [centre + s * g.epsilon_mm * u + r * width / 2 * left
           for s, r in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return shapely.Polygon(pts)


def reference_stats(hm: HeightMap, poly) -> tuple[float, float, float]:
    """(mean, known share, filled share) by clipping the polygon against every cell it meets."""
    x0, y0, x1, y1 = poly.bounds
    ix = np.arange(math.floor(x0 / CELL) - 1, math.ceil(x1 / CELL) + 1)
    iy = np.arange(math.floor((y0 + 500) / CELL) - 1, math.ceil((y1 + 500) / CELL) + 1)
    IX, IY = (a.ravel() for a in np.meshgrid(ix, iy))
    boxes = shapely.box(IX * CELL, -500 + IY * CELL, (IX + 1) * CELL, -500 + (IY + 1) * CELL)
    area = shapely.area(shapely.intersection(poly, boxes))
    inside = (IX >= 0) & (IX < hm.shape[1]) & (IY >= 0) & (IY < hm.shape[0])
    h = np.full(IX.shape, np.nan)
    fl = np.zeros(IX.shape, bool)
    h[inside] = hm.height_mm[IY[inside], IX[inside]]
    fl[inside] = hm.filled[IY[inside], IX[inside]]
    known = np.isfinite(h)
    w = area[known].sum()
    mean = float((area[known] * h[known]).sum() / w) if w > 0 else math.nan
    if poly.area == 0:
        return mean, 0.0, 0.0
    return mean, w / poly.area, area[fl].sum() / poly.area


HEADINGS = np.array([-180, -150, -97.3, -90, -45, -30, -12.5, 0, 7, 30, 45, 60, 90, 123, 180.0])


def random_map(seed: int, unknown: float = 0.15, filled: float = 0.1,
               patch: bool = True) -> HeightMap:
    rng = np.random.default_rng(seed)
    X, Y = centres()
    h = 5 + 0.01 * X - 0.03 * Y + rng.normal(0, 3, X.shape)
    h[rng.random(X.shape) < unknown] = np.nan
    if patch:
        h[150:180, 300:330] = np.nan  # an unknown patch
    return make_map(h, rng.random(X.shape) < filled)


@pytest.mark.parametrize("method", ["exact", "fast"])
@pytest.mark.parametrize("form", ["rotated", "thesis"])
def test_both_methods_match_polygon_clip_on_random_cells(form, method):
    hm = random_map(3)
    rng = np.random.default_rng(4)
    xb = rng.uniform(250, 950, HEADINGS.size)
    yb = rng.uniform(-380, -120, HEADINGS.size)
    xb[3], yb[3] = 1.0 + 300 * CELL, -500 + 165 * CELL  # the patch under the blade
    res = profile_variables(hm, poses_at(xb, yb, HEADINGS), GEOM, form, method)
    checked = 0
    for i, th in enumerate(HEADINGS):
        for name in REGION_VARIABLES:
            mean, share, fshare = reference_stats(
                hm, reference_polygon(name, xb[i], yb[i], th, form=form))
            assert res.known_share[name][i] == pytest.approx(share, abs=1e-9)
            assert res.filled_share[name][i] == pytest.approx(fshare, abs=1e-9)
            if share >= GEOM.min_known_share:
                assert abs(res.values[name][i] - mean) < 1e-6, (name, th)
                checked += 1
            else:
                assert math.isnan(res.values[name][i])
                assert res.state(name)[i] == "sparse"
    assert checked >= 0.7 * HEADINGS.size * 5


def test_areas_are_exact_and_sum_to_the_region():
    rng = np.random.default_rng(5)
    th = rng.uniform(-180, 180, 200)
    rects = regions(poses_at(rng.uniform(300, 900, 200), rng.uniform(-350, -150, 200), th),
                    GEOM)
    grid = make_map(np.zeros((NY, NX))).grid
    for rect in rects.values():
        _, _, area = overlap_areas(grid, rect)
        assert np.all(area > -1e-9) and np.all(area < CELL * CELL + 1e-9)
        np.testing.assert_allclose(area.sum(axis=(1, 2)), rect.area, rtol=1e-12, atol=1e-9)


def test_constant_and_tilted_planes_at_every_heading():
    X, Y = centres()
    const = profile_variables(make_map(np.full((NY, NX), 17.25)),
                              poses_at(600, -250, HEADINGS), GEOM)
    for name in VARIABLES[:6]:
        np.testing.assert_allclose(const.values[name], 17.25, atol=1e-9)
    np.testing.assert_allclose(const.values["h_dr_mm"], 0, atol=1e-9)
    np.testing.assert_allclose(const.known_min, 1.0, atol=1e-12)
    assert np.all(const.flags == 0x7F)
    # a plane sampled at the cell centres: the area-weighted mean of a rectangle is the plane at
    # its centre up to the cell discretisation; compare with the polygon clip exactly instead
    tilted = make_map(2 + 0.02 * X - 0.05 * Y)
    res = profile_variables(tilted, poses_at(600, -250, HEADINGS), GEOM)
    for i, th in enumerate(HEADINGS):
        for name in REGION_VARIABLES:
            mean, _, _ = reference_stats(tilted, reference_polygon(name, 600, -250, th))
            assert abs(res.values[name][i] - mean) < 1e-6
        t = math.radians(th)
        plane_b = 2 + 0.02 * 600 - 0.05 * -250
        assert abs(res.values["h_b_mm"][i] - plane_b) < 0.01  # and it is the plane's height
        assert abs(res.values["h_a_mm"][i] - (plane_b + 150 * (0.02 * math.cos(t)
                                                                - 0.05 * math.sin(t)))) < 0.01


def test_dense_point_sampling_agrees_within_a_micrometre():
    hm = random_map(7, unknown=0.0, filled=0.0, patch=False)
    pts = 4000  # along the across direction; 200 along the heading
    for th in (-180.0, -61.0, 0.0, 33.0, 90.0, 147.5):
        res = profile_variables(hm, poses_at(610.3, -247.1, th), GEOM)
        for name in ("h_b_mm", "h_a_mm", "h_r_l_mm"):
            poly = reference_polygon(name, 610.3, -247.1, th)
            xs = np.asarray(poly.exterior.coords)[:4]
            # midpoint samples in the rectangle's own coordinates (corners 0..3 in order)
            s = (np.arange(pts) + 0.5) / pts
            t = (np.arange(200) + 0.5) / 200
            S, T = np.meshgrid(s, t)
            p = xs[0] + S[..., None] * (xs[3] - xs[0]) + T[..., None] * (xs[1] - xs[0])
            iy, ix = hm.locate(p[..., 0], p[..., 1])
            dense = hm.height_mm[iy, ix].mean()
            assert abs(res.values[name][0] - dense) < 1e-3, (name, th)


def test_edges_sparse_past_edge_and_lost():
    hm = make_map(np.full((NY, NX), 10.0))
    lost = PoseArrays([np.nan], [np.nan], [np.nan], [np.nan], [np.nan])
    r = profile_variables(hm, lost, GEOM)
    assert r.flags[0] == 0 and all(math.isnan(r.values[n][0]) for n in VARIABLES)
    assert math.isnan(r.known_min[0])
    # blade 60 mm from the map's +Y edge: the left ridge (100..150 mm left) lies off the map
    r = profile_variables(hm, poses_at(600, -60, 0), GEOM)
    assert r.state("h_r_l_mm")[0] == "sparse" and r.known_share["h_r_l_mm"][0] == 0
    assert r.state("h_r_mm")[0] == "sparse" and r.state("h_dr_mm")[0] == "sparse"
    assert r.state("h_b_mm")[0] == "known" and r.values["h_b_mm"][0] == pytest.approx(10)
    # x_a past the removal edge (1200 mm): h_a past edge, the rest known
    r = profile_variables(hm, poses_at(1100, -250, 0), GEOM)
    assert r.state("h_a_mm")[0] == "past_edge" and math.isnan(r.values["h_a_mm"][0])
    assert r.flags[0] == (0x7F & ~ProfileValid.H_A) | ProfileValid.H_A_PAST_EDGE
    # an unknown patch under 20 % of the blade strip: known (80 % >= 50 %); sparse at 90 %
    h = np.full((NY, NX), 10.0)
    h[:, 300:305] = 20.0
    h[120:140, 298:303] = np.nan  # rows -260..-220 mm (40 of the blade's 200 mm), X 596..606
    r = profile_variables(make_map(h), poses_at(601, -250, 0), GEOM)
    assert r.known_share["h_b_mm"][0] == pytest.approx(0.8, abs=1e-12)
    assert r.state("h_b_mm")[0] == "known"
    assert r.values["h_b_mm"][0] == pytest.approx((10 * 4 + 20 * 6) / 10)  # X 596..600: 10
    g = RobotGeometry(**{**GEOM.__dict__, "min_known_share": 0.9})
    assert profile_variables(make_map(h), poses_at(601, -250, 0), g).state("h_b_mm")[0] == "sparse"


def test_filled_cells_count_and_are_reported():
    h = np.full((NY, NX), 4.0)
    filled = np.zeros((NY, NX), bool)
    filled[:, 299:301] = True  # X 598..602: 4 of the strip's 10 mm at x_b = 600
    h[filled] = 8.0
    r = profile_variables(make_map(h, filled), poses_at(600, -250, 0), GEOM)
    assert r.filled_share["h_b_mm"][0] == pytest.approx(0.4, abs=1e-12)
    assert r.values["h_b_mm"][0] == pytest.approx(0.6 * 4 + 0.4 * 8, abs=1e-12)


def test_thesis_form_equals_rotated_at_heading_zero_and_narrows_with_heading():
    hm = random_map(11)
    p = poses_at([500, 500], [-250, -250], [0.0, 40.0])
    rot = profile_variables(hm, p, GEOM, "rotated")
    the = profile_variables(hm, p, GEOM, "thesis")
    for name in VARIABLES:
        assert rot.values[name][0] == pytest.approx(the.values[name][0], abs=1e-12, nan_ok=True)
    rects = regions(p, GEOM, "thesis")["h_b_mm"]
    assert rects.area[1] == pytest.approx(10 * 200 * math.cos(math.radians(40)))
    with pytest.raises(ValueError, match="regions"):
        regions(p, GEOM, "diagonal")


def test_post_heights_and_one_pose_and_the_message():
    post = make_map(np.full((NY, NX), 3.5))
    z_b, z_c = post_heights(post, poses_at([600, np.nan], [-250, -250], [10, 10]), GEOM)
    assert z_b[0] == pytest.approx(3.5) and z_c[0] == pytest.approx(3.5)
    assert math.isnan(z_b[1]) and math.isnan(z_c[1])
    hm = make_map(np.full((NY, NX), 10.0))
    pose = Pose(0.5, 7, 980.0, -250.0, 1100.0, -250.0, 0.0, 0.0, 1250.0)
    one = profile_at(hm, pose, GEOM)
    msg = profile_message(one, 0, frame=7, capture_time_us=500_000)
    assert isinstance(msg, Profile) and msg.frame == 7
    assert msg.variable_state("h_a_mm") == "past_edge" and math.isnan(msg.h_a_mm)
    assert msg.variable_state("h_b_mm") == "known" and msg.h_b_mm == pytest.approx(10)
    assert int(msg.valid_mask) == int(one.flags[0])
    lost = profile_message(profile_at(hm, None, GEOM), 0, frame=8, capture_time_us=1)
    assert int(lost.valid_mask) == 0 and all(
        lost.variable_state(n) == "unknown" for n in VARIABLES)


def test_map_through_the_npz_format(tmp_path):
    hm = random_map(13)
    back = load_npz(save_npz(hm, tmp_path / "heightmap.npz"))
    p = poses_at(700, -200, -20)
    a, b = profile_variables(hm, p, GEOM), profile_variables(back, p, GEOM)
    for name in VARIABLES:
        assert a.values[name][0] == pytest.approx(b.values[name][0], abs=0, nan_ok=True)


def test_geometry_rules_and_the_rig_key():
    with pytest.raises(ValueError, match="blade_width_mm"):
        RobotGeometry(0.0, 50, 150, 200, 5)
    with pytest.raises(ValueError, match="min_known_share"):
        RobotGeometry(200, 50, 150, 200, 5, min_known_share=0.0)
    text = (default_rig().source and open(default_rig().source, encoding="utf-8").read())
    assert GEOM.min_known_share == 0.5 and GEOM.removal_edge_x_mm == 1200.0
    for bad in ("0", "1.5", "-0.2"):
        with pytest.raises(UserError, match="min_known_share"):
            parse_rig(text.replace("min_known_share = 0.5", f"min_known_share = {bad}"))
    assert parse_rig(text.replace("min_known_share = 0.5", "min_known_share = 0.8")
                     ).robot.min_known_share == 0.8


def test_arrays_of_poses_agree_with_one_pose_at_a_time():
    # many poses go region by region in groups of similar windows; one pose goes all at once
    hm = random_map(17)
    rng = np.random.default_rng(18)
    n = 60
    p = poses_at(rng.uniform(150, 1100, n), rng.uniform(-480, -20, n), rng.uniform(-180, 180, n))
    many = profile_variables(hm, p, GEOM)
    for i in range(0, n, 7):
        one = profile_variables(hm, PoseArrays(*(getattr(p, f)[i:i + 1] for f in (
            "x_b_mm", "y_b_mm", "heading_deg", "x_c_mm", "y_c_mm"))), GEOM)
        assert one.flags[0] == many.flags[i]
        for name in VARIABLES:
            assert one.values[name][0] == pytest.approx(many.values[name][i], abs=1e-9,
                                                        nan_ok=True)
        for name in REGION_VARIABLES:
            assert one.known_share[name][0] == pytest.approx(many.known_share[name][i],
                                                             abs=1e-12)
    assert len({int(f) for f in many.flags}) > 1  # some poses at the map's edges
