"""Target detection on real photos of dot grids (../shared/data/targets_real, not made for this
project): dark dots on white paper lying on a desk at tilts of about 0-37 deg.

Each view's camera and board pose are calibrated here with OpenCV's circle-grid functions
(the set's README); the board is then the target plane (Z = 0) and every dot a "dark" target.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA

from dozervision.camera.model import CameraModel
from dozervision.tracking.targets import (
    Finder,
    PlaneMapper,
    TargetGeometry,
    find_blobs,
    refine_targets,
)

GRIDS = SHARED_DATA / "targets_real"
PATTERN = (4, 11)
SPACING_MM = 20.0  # any spacing: the grid's print size is unknown, and only ratios matter
DOT_DIAMETER_MM = 0.78 * SPACING_MM  # measured on the photos (the set's README)

pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not (GRIDS / "grid_01.png").is_file(), reason=f"{GRIDS} is absent"),
]


def grid_points() -> np.ndarray:
    """OpenCV's asymmetric grid order: ((2 j + i % 2) s, i s, 0), j fastest over 4 columns."""
    pts = [((2 * j + i % 2) * SPACING_MM, i * SPACING_MM, 0.0)
           for i in range(PATTERN[1]) for j in range(PATTERN[0])]
    return np.array(pts, dtype=np.float32)


@lru_cache(maxsize=1)
def calibrated() -> list[tuple[np.ndarray, CameraModel, np.ndarray]]:
    """Every view: (grey image, its camera with the board as the floor, dot centres found by
    findCirclesGrid px)."""
    images, found = [], []
    for path in sorted(GRIDS.glob("grid_*.png")):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        ok, centres = cv2.findCirclesGrid(grey, PATTERN, flags=cv2.CALIB_CB_ASYMMETRIC_GRID)
        assert ok, path
        images.append(grey)
        found.append(centres.reshape(-1, 2))
    h, w = images[0].shape
    obj = grid_points()
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(
        [obj] * len(found), [c.astype(np.float32) for c in found], (w, h), None, None)
    assert rms < 0.6, rms
    flip = np.diag([1.0, -1.0, -1.0])  # board frame (z away from the camera) -> Z up
    views = []
    for grey, centres, rv, tv in zip(images, found, rvecs, tvecs, strict=True):
        rot = cv2.Rodrigues(rv)[0] @ flip
        cam = CameraModel((w, h), k, dist.ravel()[:5], rot, tv.ravel())
        views.append((grey, cam, centres))
    return views


def expected_axis_ratio(cam: CameraModel, xy_mm: np.ndarray) -> np.ndarray:
    """Each dot's image axis ratio, from its rim projected with the calibrated pose."""
    phi = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    out = []
    for x, y in xy_mm:
        rim = np.stack([x + DOT_DIAMETER_MM / 2 * np.cos(phi), y + DOT_DIAMETER_MM / 2
                        * np.sin(phi), np.zeros_like(phi)], -1)
        (_, _), (a, b), _ = cv2.fitEllipse(cam.world_to_pixel(rim).astype(np.float32))
        out.append(min(a, b) / max(a, b))
    return np.array(out)


def finder_for(cam: CameraModel) -> Finder:
    geometry = TargetGeometry(DOT_DIAMETER_MM, DOT_DIAMETER_MM, 0.0, height_variation_mm=0.0,
                              radius_tolerance=0.15, polarity="dark",
                              max_residual_mm=0.6 * DOT_DIAMETER_MM / 80.0)
    return Finder.create(PlaneMapper(cam, 0.0), geometry)


def test_grid_dots_found_on_every_view_none_false():
    obj = grid_points()
    eligible = found = false = 0
    for grey, cam, ref in calibrated():
        world = obj[:, :2] * [1, -1]  # board (x, y) -> world (X, Y = -y)
        ratio = expected_axis_ratio(cam, world)
        finder = finder_for(cam)
        fits = [f for f in refine_targets(grey, (0, 0), find_blobs(grey, (0, 0), finder),
                                          finder) if f]
        got = np.array([f.centre_px for f in fits]).reshape(-1, 2)
        d = np.linalg.norm(got[:, None, :] - ref[None, :, :], axis=-1) if len(got) else None
        hit = d.min(axis=0) < 1.0 if d is not None else np.zeros(len(ref), bool)
        eligible += int((ratio >= 0.75).sum())
        found += int((hit & (ratio >= 0.75)).sum())
        false += 0 if d is None else int((d.min(axis=1) >= 1.5).sum())
        print(f"ratio>=0.75: {(ratio >= 0.75).sum()}, found {(hit & (ratio >= 0.75)).sum()}, "
              f"all found {hit.sum()}, false {0 if d is None else (d.min(axis=1) >= 1.5).sum()}")
    print(eligible, found, false)
    assert found >= 0.95 * eligible, (found, eligible)  # 384 of 400 measured
    assert false == 0
