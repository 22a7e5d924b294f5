"""Height maps of whole synthetic scans against the true height field (the issue's figures).

The stone pile (a ~20 mm pile of 4-10 mm stones) and the bare floor, each the rig's full
schedule of 275 frames (:func:`dozervision.synth.scan.scan_set`), triangulated as a user does:
with the scan camera calibrated from synthetic chessboard images (not the true camera the scans
are drawn with) and the laser geometry calibrated with it from a reduced bare-floor scan
(starting from the rig's nominal one), so the error budget includes both calibrations'.
Cells are the rig's 2 mm task-space grid. Figures are
measured by :func:`dozervision.synth.evaluate.heightmap_errors` over the scanned area (between
the first and last frame's floor stripe, inside the camera's view).

``python tests/test_scan_heightmap.py`` prints them.
"""

from __future__ import annotations

import numpy as np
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


def calibrated_setup(camera_file) -> tuple:
    """(calibrated camera, laser calibrated with it from the 60-frame floor scan)."""
    camera = load_camera(camera_file)
    laser = calibrate_laser([scan_set("floor", frames=60)], camera,
                            LaserGeometry.from_rig()).geometry
    return camera, laser


@pytest.fixture(scope="module")
def setup(calibrated_scan_camera):
    return calibrated_setup(calibrated_scan_camera)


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


DROPPED = tuple(range(10, 200, 9))  # 22 frames across the pile, one at a time


def _reprocess(scan, out):
    """``reprocess`` of ``scan`` with the true camera and laser, in this process; (summary
    line, report, height map)."""
    from dozervision.laser import scan_pipeline as sp
    from dozervision.laser.heightmap_files import load_npz

    truth = scan_set("pile") / "truth"
    opts = sp.ReprocessOptions(output=out, camera=truth / "scan_camera.yaml",
                               laser=truth / "laser.json", jobs=2, ply=False)
    done = [e for e in sp.reprocess_scans([scan], opts) if isinstance(e, sp.ScanDone)]
    return done[0].line, done[0].report, load_npz(done[0].out / "heightmap.npz")


@pytest.fixture(scope="module")
def pile_reprocessed(tmp_path_factory):
    """The pile reprocessed whole, and with the frames of DROPPED missing (their images
    deleted from a copy: the manifest still lists them)."""
    from dozervision.laser.scandir import read_scan, write_manifest

    src = scan_set("pile")
    scan = read_scan(src)
    work = tmp_path_factory.mktemp("pile")
    damaged = work / "pile_with_gaps"
    damaged.mkdir()
    for name in ["laser_off.png"] + [f.file for f in scan.frames if f.index not in DROPPED]:
        (damaged / name).symlink_to(src / name)
    write_manifest(damaged, scan.frames, scan_id=scan.scan_id, start_time=scan.start_time,
                   rig=scan.rig, image_size=scan.image_size)
    return _reprocess(src, work / "out"), _reprocess(damaged, work / "out"), scan


def test_reprocess_reports_the_coverage_of_the_scanned_area(pile_reprocessed):
    """The same area and fractions as the synthetic evaluation (true laser and camera)."""
    (line, rep, hm), _, _ = pile_reprocessed
    truth = read_scan_truth(scan_set("pile"))
    e = heightmap_errors(hm, truth)
    assert rep["scanned_cells"] == e.scanned_cells
    assert rep["scanned_known_fraction"] == pytest.approx(e.known, abs=1e-12)
    assert rep["scanned_coverage"] == pytest.approx(e.measured, abs=1e-12)
    assert rep["scanned_known_fraction"] > 0.95 and rep["known_fraction"] < e.known
    assert f"{100 * e.known:.1f} % of the scanned area known" in line


def test_no_bridge_across_frames_missing_from_the_scan(pile_reprocessed):
    """A missing frame leaves an unknown gap, named in the summary: the cells only it would
    have measured are not filled from its neighbours (before: 5585 of 5761 filled, up to
    4.06 mm off the truth; now 9, between two frames both present, up to 1.9 mm)."""
    from dozervision.laser import scan_pipeline as sp
    from dozervision.synth.evaluate import true_cell_means

    _, (line, rep, hm), scan = pile_reprocessed
    assert rep["frames_missing"] == [f"frame_{i:04d}.png" for i in DROPPED]
    assert "[22 missing, left as unknown gaps: frame_0010.png, frame_0019.png" in line
    truth = read_scan_truth(scan_set("pile"))
    cam = load_camera(scan_set("pile") / "truth" / "scan_camera.yaml")
    only = sp.process_chunk(scan, list(DROPPED), cam, truth.laser, hm.grid, truth.orientation,
                            "centroid", {"threshold_fraction": 0.15, "max_beam_width_px": 5.0},
                            False).partial
    seen = np.zeros(hm.shape, bool)
    seen.ravel()[only.cells] = True
    seen &= ~hm.measured  # cells only the missing frames would have measured
    assert seen.sum() > 5000
    filled = seen & hm.filled
    assert filled.sum() <= 0.005 * seen.sum(), filled.sum()
    err = np.abs(hm.height_mm - true_cell_means(truth, hm))[filled]
    assert err.size == 0 or err.max() < 2.5, err.max()


if __name__ == "__main__":
    import tempfile
    from pathlib import Path

    from conftest import calibrate_scan_camera

    with tempfile.TemporaryDirectory() as tmp:
        cam, las = calibrated_setup(calibrate_scan_camera(Path(tmp) / "scan_camera.yaml"))
    for scene in ("pile", "floor"):
        m, b, t = scan_maps(scene, cam, las)
        print(scene, "measured only:", heightmap_errors(m, t).as_dict())
        print(scene, "bridged:      ", heightmap_errors(b, t).as_dict())
