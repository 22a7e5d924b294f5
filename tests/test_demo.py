"""``dozervision demo``: its output directory checked before any rendering; the whole rig's run
(live scans over a pty to ``sim-pc1``, the tracked pass, diff, aux) end to end, its figures
against the synthetic truth; the synthetic pass's scene; and the offline demo's laser-scan half
writing the scan camera it uses beside its results (as ``calib/scan_camera.yaml``)."""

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


def test_the_pass_scenario_rises_with_the_scan_pile():
    """The tracking scenario ``pass`` drives along the cut's line and its targets rise by the
    scan pile's own heights under the tracks; the post-pass pile is cut along that line."""
    import numpy as np

    from dozervision.synth.live_camera import pass_cut
    from dozervision.synth.scan import make_pile
    from dozervision.synth.tracking import PASS_LINE_Y_MM, scenario

    _, states = scenario("pass")
    cut = pass_cut()
    assert {round(s.y_c_mm, 6) for s in states} == {PASS_LINE_Y_MM} == {cut.y_b_mm}
    rise = np.array([s.z_c_mm for s in states]) - states[0].z_c_mm
    assert rise.max() > 10.0 and abs(rise[0]) < 1e-9
    pile = make_pile(0)
    ys = pile.y0 + pile.cell * np.arange(pile.heights.shape[0])
    xs = pile.x0 + pile.cell * np.arange(pile.heights.shape[1])
    band = pile.heights[np.abs(ys - PASS_LINE_Y_MM) <= 100].mean(axis=0)
    top = max(states, key=lambda s: s.z_c_mm)
    near = np.abs(xs - top.x_c_mm) <= 150
    assert band[near].max() >= rise.max() * 0.8  # the material under the tracks is that high
    # the cut: the swath is bare floor, the ridges hold the spill; volumes from the fields
    c2 = pile.cell ** 2 / 1000.0
    lost = (pile.heights.astype(float) - cut.field.heights)[cut.swath].sum() * c2
    assert cut.field.heights[cut.swath].max() == 0.0
    assert abs(lost - cut.removed_cm3) < 1e-3 * cut.removed_cm3
    # the whole spill is in the field, the ridges' tails a hair above the floor too
    assert abs(cut.added_cm3 - cut.spill_share * cut.removed_cm3) < 1e-5 * cut.added_cm3
    gained = (cut.field.heights.astype(float) - pile.heights)[cut.ridges].sum() * c2
    assert abs(gained - cut.added_cm3) < 1e-3 * cut.added_cm3


@pytest.mark.slow
def test_the_whole_rig_in_one_run(tmp_path):
    """``dozervision demo``: one pass over a real pty to sim-pc1; the pass directory holds every
    entry and its figures are within bounds of the synthetic truth."""
    import json

    from dozervision.synth.rig_run import PASS_ENTRIES

    out = tmp_path / "demo"
    proc = run_cli("demo", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    pas = out / "pass1"
    assert sorted(p.name for p in pas.iterdir()) == sorted(PASS_ENTRIES)
    fig = json.loads((pas / "truth.json").read_text())
    v, vt = fig["volume"]["measured"], fig["volume"]["truth_compared_cells"]
    assert abs(v["removed_cm3"] - vt["removed_cm3"]) < 0.05 * vt["removed_cm3"]
    assert abs(v["added_cm3"] - vt["added_cm3"]) < 0.08 * vt["added_cm3"]
    # the compared cells cover most of what the blade cut and spilt
    assert vt["removed_cm3"] > 0.85 * fig["pass"]["removed_cm3"]
    assert vt["added_cm3"] > 0.85 * fig["pass"]["added_cm3"]
    for scan in ("pre", "post"):
        e = fig["scans"][scan]
        assert e["known"] > 0.9 and e["mae_all_mm"] < 0.5 and abs(e["bias_mm"]) < 0.3
    t = fig["tracking"]
    assert t["tracked"] == t["frames"] > 200 and t["position_error_p95_mm"] < 0.5
    for cam in fig["cameras"].values():
        assert cam["world_error_mean_mm"] < 0.5
    assert fig["laser"]["axis_offset_mm"] < 5.0 and abs(fig["laser"]["angle0_error_deg"]) < 0.1
    assert fig["aux"]["h_b_mm"]["error_p95_mm"] < 1.0 and fig["aux"]["h_b_mm"]["known"] > 150
    assert fig["aux"]["z_b_mm"]["error_p95_mm"] < 0.5
    pc1 = fig["pc1"]
    assert pc1["profile"]["received"] == t["frames"] == pc1["profile"]["with_known_values"]
    assert pc1["scans"]["started"] == pc1["scans"]["ended"] == 2
    report = (pas / "report.md").read_text()
    assert "| diff: removed |" in report and "| aux: z_b (post) |" in report
    for picture in ("diff/diff.png", "aux.png", "pre/heightmap.png", "post/heightmap.png"):
        assert (pas / picture).is_file() and f"({picture})" in report
