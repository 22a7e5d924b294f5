"""Height maps of whole synthetic scans against the true height field (the issue's figures).

The stone pile (a ~20 mm pile of 4-10 mm stones) and the bare floor, each the rig's full
schedule of 275 frames (:func:`dozervision.synth.scan.scan_set`), triangulated with the laser
geometry calibrated from a reduced bare-floor scan (starting from the rig's nominal one), so the
error budget includes the calibration's. Cells are the rig's 2 mm task-space grid. Figures are
measured by :func:`dozervision.synth.evaluate.heightmap_errors` over the scanned area (between
the first and last frame's floor stripe, inside the camera's view).

``python tests/test_scan_heightmap.py`` prints them.
"""

from __future__ import annotations

import pytest

from dozervision.camera.files import load_camera
from dozervision.config import default_rig
from dozervision.laser.calibration import calibrate_laser
from dozervision.laser.heightmap import (
    accumulate,
    bridge_scan_gaps,
    task_space_grid,
    volume_change,
)
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.triangulation import triangulate_scan
from dozervision.synth.evaluate import heightmap_errors, scanned_cells, true_volume_cm3
from dozervision.synth.scan import read_scan_truth, scan_set

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def setup():
    floor60 = scan_set("floor", frames=60)
    camera = load_camera(floor60 / "truth" / "scan_camera.yaml")
    laser = calibrate_laser([floor60], camera, LaserGeometry.from_rig()).geometry
    return camera, laser


def scan_maps(scene: str, camera, laser):
    """(measured-only map, bridged map, truth) of the full scan of ``scene``."""
    d = scan_set(scene)
    truth = read_scan_truth(d)
    pts, _ = triangulate_scan(d, camera, laser)
    rig = default_rig()
    hm = accumulate(pts, task_space_grid(rig)).to_heightmap()
    bridged = bridge_scan_gaps(hm, laser, truth.stripes.microsteps, rig.heightmap.bridge_gaps)
    return hm, bridged, truth


@pytest.fixture(scope="module")
def pile(setup):
    return scan_maps("pile", *setup)


@pytest.fixture(scope="module")
def floor(setup):
    return scan_maps("floor", *setup)


def test_pile_accuracy_and_coverage(pile):
    hm, bridged, truth = pile
    e = heightmap_errors(bridged, truth)
    assert e.scanned_cells > 0.9 * hm.count.size
    assert e.mae_smooth_mm <= 0.1, e
    assert e.mae_all_mm <= 0.5, e
    # frames are 3-7 mm apart: about half the 2 mm cells hold a stripe point ...
    assert 0.35 < e.measured < 0.6, e
    # ... and bridging the gaps between neighbouring stripes gives the scanned area a height,
    # flagged filled, about as accurate as the measured cells; laser shadows behind stones
    # stay unknown
    assert e.known >= 0.95, e
    assert e.mae_filled_mm <= 0.5, e
    plain = heightmap_errors(hm, truth)
    assert plain.known == plain.measured == e.measured


def test_bare_floor_is_flat_and_whole(floor):
    _, bridged, truth = floor
    e = heightmap_errors(bridged, truth)
    assert e.known >= 0.99, e
    assert e.mae_all_mm <= 0.1 and abs(e.bias_mm) < 0.02, e
    assert e.mae_filled_mm <= 0.1, e


def test_volume_of_the_pile_from_two_scans(pile, floor):
    """Pile scan -> floor scan: the removed volume against the true volume of the same cells.

    Measured-only cells of two scans rarely coincide (a raised stripe moves along X), so
    without the bridges only about a third of the area is compared, and a volume over the
    compared cells misses two thirds of the pile.
    """
    hm_p, br_p, truth = pile
    hm_f, br_f, _ = floor
    area = scanned_cells(br_p, truth.camera, truth.laser, truth.stripes.microsteps)
    true_cm3 = true_volume_cm3(truth, br_p, area)
    assert true_cm3 > 3000.0  # the pile is there

    vc = volume_change(br_p, br_f, use_filled=True)
    true_compared = true_volume_cm3(truth, br_p, br_p.known & br_f.known)
    # about 2 % high: the valleys between stones are hidden from the camera or the laser, so
    # a pile cell's points (and the bridges between them) favour the stones' tops
    assert vc.removed_cm3 == pytest.approx(true_compared, rel=0.04)
    assert vc.fraction_compared > 0.9
    assert vc.removed_cm3 > 0.93 * true_cm3

    measured_only = volume_change(hm_p, hm_f)
    assert measured_only.fraction_compared < 0.5
    assert measured_only.removed_cm3 < 0.5 * true_cm3


if __name__ == "__main__":
    floor60 = scan_set("floor", frames=60)
    cam = load_camera(floor60 / "truth" / "scan_camera.yaml")
    las = calibrate_laser([floor60], cam, LaserGeometry.from_rig()).geometry
    for scene in ("pile", "floor"):
        m, b, t = scan_maps(scene, cam, las)
        print(scene, "measured only:", heightmap_errors(m, t).as_dict())
        print(scene, "bridged:      ", heightmap_errors(b, t).as_dict())
