"""The profile variables on scanned maps: a synthetic path of poses over the synthetic scenes'
height maps (the floor, the four beams, the pile; reprocessed as in test_scan_heightmap.py with
the true camera and laser, cached), against the same variables on the scenes' true height
fields."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest

from dozervision.config import default_rig
from dozervision.laser.heightmap import HeightMap, accumulate, bridge_scan_gaps, task_space_grid
from dozervision.laser.heightmap_files import load_npz, save_npz
from dozervision.laser.triangulation import triangulate_scan
from dozervision.profile.variables import (
    REGION_VARIABLES,
    PoseArrays,
    RobotGeometry,
    post_heights,
    prepare,
    profile_variables,
    regions,
)
from dozervision.synth.scan import read_scan_truth, scan_set

pytestmark = pytest.mark.slow

GEOM = RobotGeometry.from_rig(default_rig())
#: a region "lies on one smooth surface" if the true heights within this margin of it (mm) span
#: no more than SMOOTH_SPAN_MM
MARGIN_MM = 6.0
SMOOTH_SPAN_MM = 0.05


def _cache_dir() -> Path:
    d = Path(os.environ.get("DOZERVISION_CACHE", Path.home() / ".cache" / "dozervision"))
    return d / "profile-scan-maps"


def scanned(scene: str) -> tuple[HeightMap, HeightMap]:
    """(the scene's bridged scan map, its true height field as a 0.5 mm map), the scan map
    cached by the scan directory's name."""
    d = scan_set(scene)
    truth = read_scan_truth(d)
    key = hashlib.sha256(str(d.name).encode()).hexdigest()[:12]
    path = _cache_dir() / f"{scene}-{key}.npz"
    if path.exists():
        hm = load_npz(path)
    else:
        pts, _ = triangulate_scan(d, truth.camera, truth.laser)
        rig = default_rig()
        raw = accumulate(pts, task_space_grid(rig)).to_heightmap()
        hm = bridge_scan_gaps(raw, truth.laser, truth.stripes.microsteps,
                              rig.heightmap.bridge_gaps)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_npz(hm, path)
    h = truth.height_mm.astype(np.float64)
    true_map = HeightMap(h, truth.x_mm, truth.y_mm, np.ones(h.shape, int),
                         np.zeros(h.shape, bool), truth.x_mm[1] - truth.x_mm[0])
    return hm, true_map


@pytest.fixture(scope="module")
def maps():
    return {scene: scanned(scene) for scene in ("floor", "beams", "pile")}


def path_poses() -> PoseArrays:
    """The robot's synthetic path: three passes along +X (weaving +-12 deg) at Y -330, -250,
    -170 mm, and passes along +-Y (heading +-90 deg +- 3 deg) at X 300, 500, ... 900 mm with
    the blade point on each beam's centre line and between the beams."""
    xs, ys, hs = [], [], []
    x = np.arange(150.0, 1000.0, 7.5)
    for i, y in enumerate((-330.0, -250.0, -170.0)):
        xs.append(x)
        ys.append(np.full(x.size, y) + 10 * np.sin(x / 90 + i))
        hs.append(12 * np.sin(x / 130 + i))
    for xc in (300.0, 500.0, 700.0, 900.0):
        for yb in (-440.0, -385.0, -330.0, -250.0, -170.0, -115.0, -60.0):
            for sign in (1.0, -1.0):
                xs.append(np.array([xc, xc + 60.0]))
                ys.append(np.array([yb, yb]))
                hs.append(sign * np.array([90.0, 87.0]))
    x_b, y_b, th = (np.concatenate(a) for a in (xs, ys, hs))
    r = np.radians(th)
    return PoseArrays(x_b, y_b, th, x_b - 120 * np.cos(r), y_b - 120 * np.sin(r))


def smooth_regions(true_map: HeightMap, poses: PoseArrays) -> dict[str, np.ndarray]:
    """Per region variable, (P,) bool: the true heights within MARGIN_MM of the region span
    at most SMOOTH_SPAN_MM (the region lies on one smooth surface)."""
    out = {}
    for name, rect in regions(poses, GEOM).items():
        wide = type(rect)(rect.cx, rect.cy, rect.ux, rect.uy, rect.half_along + MARGIN_MM,
                          rect.half_across + MARGIN_MM)
        corners = wide.corners()
        ok = np.zeros(len(poses), bool)
        for i in range(len(poses)):
            c = corners[i]
            x0, x1 = c[:, 0].min(), c[:, 0].max()
            y0, y1 = c[:, 1].min(), c[:, 1].max()
            ix = (true_map.x_mm >= x0) & (true_map.x_mm <= x1)
            iy = (true_map.y_mm >= y0) & (true_map.y_mm <= y1)
            X, Y = np.meshgrid(true_map.x_mm[ix], true_map.y_mm[iy])
            # inside the widened (rotated) rectangle
            dx, dy = X - wide.cx[i], Y - wide.cy[i]
            along = np.abs(dx * wide.ux[i] + dy * wide.uy[i]) <= wide.half_along[i]
            across = np.abs(-dx * wide.uy[i] + dy * wide.ux[i]) <= wide.half_across[i]
            h = true_map.height_mm[np.ix_(iy, ix)][along & across]
            ok[i] = h.size > 0 and float(h.max() - h.min()) <= SMOOTH_SPAN_MM
        out[name] = ok
    return out


def cell_truth(scan: HeightMap, true_map: HeightMap) -> HeightMap:
    """The true field averaged into the scan map's cells (0.5 mm nodes, 4 x 4 to a 2 mm cell),
    unknown where the scan map is unknown: what a map without height errors would hold."""
    k = int(round(scan.cell_mm / true_map.cell_mm))
    ny, nx = scan.shape
    gx0 = int(round((scan.x_mm[0] - scan.cell_mm / 2 - true_map.x_mm[0]) / true_map.cell_mm))
    gy0 = int(round((scan.y_mm[0] - scan.cell_mm / 2 - true_map.y_mm[0]) / true_map.cell_mm))
    # the true field is bilinear between its nodes (0.5 mm apart, on the cells' edges too)
    h = true_map.height_mm
    sub = h[gy0:gy0 + ny * k + 1, gx0:gx0 + nx * k + 1]
    # the mean over a cell of the bilinear field between nodes: trapezoid weights on the nodes
    w = np.full(k + 1, 1.0)
    w[0] = w[-1] = 0.5
    w /= w.sum()
    rows = sum(w[j] * sub[j:j + ny * k:k] for j in range(k + 1))  # (ny, nx*k+1)
    cells = sum(w[i] * rows[:, i:i + nx * k:k] for i in range(k + 1))
    known = np.isfinite(scan.height_mm)
    out = np.where(known, cells, np.nan)
    return HeightMap(out, scan.x_mm, scan.y_mm, known.astype(int), np.zeros(out.shape, bool),
                     scan.cell_mm)


def test_floor_and_beams_within_0p1_mm_of_the_true_field_where_smooth(maps):
    poses = path_poses()
    checked = {}
    for scene in ("floor", "beams"):
        scan, true_map = maps[scene]
        got = profile_variables(prepare(scan), poses, GEOM)
        want = profile_variables(prepare(true_map), poses, GEOM)
        smooth = smooth_regions(true_map, poses)
        for name in REGION_VARIABLES:
            use = smooth[name] & np.isfinite(got.values[name]) & np.isfinite(want.values[name])
            err = np.abs(got.values[name][use] - want.values[name][use])
            checked[scene, name] = int(use.sum())
            assert err.size == 0 or err.max() <= 0.1, (scene, name, float(err.max()))
    assert all(checked["floor", n] > 200 for n in REGION_VARIABLES), checked
    # on the beams some regions lie on a beam's top (heading +-90 deg) or on the floor
    assert sum(checked["beams", n] for n in REGION_VARIABLES) > 150, checked


def test_pile_the_variables_add_at_most_0p05_mm_to_the_maps_error(maps):
    """On the pile: each variable's error against the true field, split into the map's own
    error over the same region (the scan map against the true field averaged into the same
    known cells, weighted the same) and what the variable adds (those true cell means against
    the true field over the region), on the regions the map knows whole (an unknown cell's
    area is left out of the mean: that is the known-share rule's share, reported apart in
    docs/profile-variables.md)."""
    scan, true_map = maps["pile"]
    poses = path_poses()
    got = profile_variables(prepare(scan), poses, GEOM)
    want = profile_variables(prepare(true_map), poses, GEOM)
    cells = profile_variables(prepare(cell_truth(scan, true_map)), poses, GEOM)
    rows = []
    for name in REGION_VARIABLES:
        use = (np.isfinite(got.values[name]) & np.isfinite(want.values[name])
               & (got.known_share[name] >= 0.999))
        total = got.values[name][use] - want.values[name][use]
        map_err = got.values[name][use] - cells.values[name][use]
        added = cells.values[name][use] - want.values[name][use]
        rows.append((name, int(use.sum()), np.abs(total).max(), np.abs(map_err).max(),
                     np.abs(added).max()))
        assert use.sum() > 100, name
        assert np.abs(added).max() <= 0.05, (name, float(np.abs(added).max()))
    print("\nvariable, regions, max |error| mm, max |map error| mm, max |added| mm")
    for r in rows:
        print(f"{r[0]}, {r[1]}, {r[2]:.3f}, {r[3]:.3f}, {r[4]:.4f}")


def test_post_pass_heights_with_the_floor_and_the_pile_as_post_maps(maps):
    poses = path_poses()
    for scene, tol in (("floor", 0.1), ("pile", None)):
        scan, true_map = maps[scene]
        z_b, z_c = post_heights(prepare(scan), poses, GEOM)
        t_b, t_c = post_heights(prepare(true_map), poses, GEOM)
        ok = np.isfinite(z_b) & np.isfinite(t_b)
        assert ok.sum() > 200
        # z_b, z_c are h_b's and h_c's regions: the same numbers as the variables
        prof = profile_variables(prepare(scan), poses, GEOM)
        np.testing.assert_allclose(z_b[ok], prof.values["h_b_mm"][ok], atol=1e-9)
        if tol is not None:
            assert np.nanmax(np.abs(z_b - t_b)) <= tol and np.nanmax(np.abs(z_c - t_c)) <= tol
        else:
            cells = cell_truth(scan, true_map)
            c_b, c_c = post_heights(prepare(cells), poses, GEOM)
            full = ok & (prof.known_share["h_b_mm"] >= 0.999)
            assert np.nanmax(np.abs(c_b[full] - t_b[full])) <= 0.05
