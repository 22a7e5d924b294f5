"""``dozervision demo``: its output directory checked before any rendering, and its laser-scan
half writing the scan camera it uses beside its results (as ``calib/scan_camera.yaml``)."""

from __future__ import annotations

import pytest
from conftest import REPO, assert_one_line_error, run_cli

from dozervision.synth.scan import scan_set


def test_a_read_only_output_directory_is_refused_before_rendering(readonly_dir):
    mnt, make_readonly = readonly_dir
    (mnt / "demo").mkdir()
    make_readonly()
    proc = run_cli("demo", "--out", str(mnt / "demo"))
    assert_one_line_error(proc, str(mnt / "demo" / "tracking_camera.yaml"), "not writable")
    assert proc.stdout == ""
    proc = run_cli("demo", "--out", str(mnt / "new"))
    assert_one_line_error(proc, str(mnt / "new"), "cannot create the output directory",
                          "read-only file system")


def test_an_output_directory_under_a_file_is_one_line(tmp_path):
    (tmp_path / "out").write_text("a file")
    proc = run_cli("demo", "--out", str(tmp_path / "out" / "demo"))
    assert_one_line_error(proc, str(tmp_path / "out" / "demo"), "cannot create")


def test_calib_scan_camera_is_the_synthetic_scan_camera(tmp_path):
    """The docs' examples use calib/scan_camera.yaml: the synthetic scan camera's calibration
    (its truth), as calib/tracking_camera.yaml is a calibration of the tracking camera."""
    from dozervision.camera.files import load_camera, save_camera
    from dozervision.synth.rigs import scan_camera

    calib = REPO / "calib" / "scan_camera.yaml"
    cam = load_camera(calib)
    assert cam.has_floor_pose and tuple(cam.image_size) == (1024, 768)
    assert calib.read_bytes() == (scan_set("floor", frames=60) / "truth"
                                  / "scan_camera.yaml").read_bytes()
    again = tmp_path / "scan_camera.yaml"
    save_camera(scan_camera(), again)
    assert again.read_bytes() == calib.read_bytes()


@pytest.mark.slow
def test_the_scan_half_writes_its_scan_camera_beside_the_results(tmp_path, capsys):
    from dozervision.laser.heightmap_files import load_npz
    from dozervision.synth.demo import scan_demo

    out = tmp_path / "demo"
    assert scan_demo(out) == 0
    text = capsys.readouterr().out
    assert f"scan camera (its true calibration): {out / 'scan_camera.yaml'}" in text
    assert (out / "scan_camera.yaml").read_bytes() == (REPO / "calib"
                                                       / "scan_camera.yaml").read_bytes()
    assert (out / "laser.yaml").is_file()
    pile = out / "scans" / scan_set("pile").name / "heightmap.npz"
    assert load_npz(pile).known_fraction > 0.9
    assert (out / "scans" / "diff.png").is_file()
