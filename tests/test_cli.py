"""The CLI as a user runs it: real subprocesses, real files, one-line errors with exit code 2."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
from conftest import assert_one_line_error, run_cli

from dozervision.camera.files import camera_from_json, load_camera


def test_calibrate_then_floor_end_to_end(tmp_path, calib_set, calib_truth, floor_dir):
    out = tmp_path / "calib" / "tracking_camera.yaml"
    out.parent.mkdir()  # an output's directory must exist (docs/errors.md)
    ros = tmp_path / "camera_info.yaml"
    proc = run_cli("calibrate", "--pattern", "9x6", "--square", "30", "-o", str(out),
                   "--ros", str(ros), "--json", "--report", str(tmp_path / "report"),
                   str(calib_set / "view_*.png"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    true = camera_from_json(calib_truth["camera"])
    assert abs(summary["fx"] / true.fx - 1) < 0.001
    assert summary["statistic"].startswith("RMS of the 2-D per-point")
    assert len(summary["views"]) == 20 and summary["views_used"] == 20
    assert set(summary["std"]) >= {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    assert (tmp_path / "report" / "calibration_report.png").stat().st_size > 10_000
    assert len(list((tmp_path / "report").glob("*_corners.png"))) == 20
    cam = load_camera(out)
    assert cam.info.views_used == 20 and cam.info.pattern == (9, 6)
    assert load_camera(ros).fx == cam.fx

    floor_truth = json.loads((floor_dir / "truth.json").read_text())
    proc = run_cli("calibrate-floor", "--camera", str(out), "--pattern", "7x5", "--square",
                   "150", "-o", str(out), *(str(floor_dir / f) for f in floor_truth["files"]))
    assert proc.returncode == 0, proc.stderr
    assert "|dX| mean" in proc.stdout and "mm/px" in proc.stdout
    cam = load_camera(out)
    assert cam.has_floor_pose
    err = cam.centre_world_mm - camera_from_json(floor_truth["camera"]).centre_world_mm
    assert np.linalg.norm(err) < 3.0  # mm, camera 2.37 m up


def test_human_output_lists_views_and_skips_missing_boards(tmp_path, calib_set):
    imgs = tmp_path / "imgs"
    shutil.copytree(calib_set, imgs)
    cv2.imwrite(str(imgs / "view_99.png"), np.full((480, 640), 100, np.uint8))  # no board
    proc = run_cli("calibrate", "--pattern", "9x6", "--square", "30", "-o",
                   str(tmp_path / "c.yaml"), str(imgs / "*.png"))
    assert proc.returncode == 0, proc.stderr
    assert "board not found in 1 view(s), skipped" in proc.stdout
    assert "views used 20 of 21" in proc.stdout
    assert "RMS of the 2-D per-point reprojection error" in proc.stdout


def test_bad_inputs_are_one_line_errors(tmp_path, calib_set):
    out = str(tmp_path / "c.yaml")
    base = ["calibrate", "--pattern", "9x6", "--square", "30", "-o", out]
    assert_one_line_error(run_cli(*base, str(tmp_path / "nothing*.png")), "no image matches")
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"not a png")
    assert_one_line_error(run_cli(*base, str(bad)), str(bad), "cannot read image")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    assert_one_line_error(run_cli(*base, str(calib_set / "view_00.png"), str(small)),
                          str(small), "320x240")
    two = [str(calib_set / f"view_0{i}.png") for i in range(2)]
    assert_one_line_error(run_cli(*base, *two), "at least 3")
    wrong = ["calibrate", "--pattern", "10x7", "--square", "30", "-o", out,
             str(calib_set / "view_0*.png")]
    assert_one_line_error(run_cli(*wrong), "check that --pattern counts inner corners")
    assert_one_line_error(run_cli("calibrate-floor", "--camera", str(tmp_path / "none.yaml"),
                                  "--pattern", "7x5", "--square", "150", "-o", out,
                                  str(calib_set / "view_00.png")), "none.yaml", "not found")
    assert not (tmp_path / "c.yaml").exists()  # nothing half-written


def test_floor_with_camera_of_another_size(tmp_path, calib_set):
    from dozervision.camera.files import save_camera
    from dozervision.synth.rigs import tracking_camera

    cam = tracking_camera(False)
    cam_file = tmp_path / "cam.yaml"
    save_camera(cam, cam_file)
    img = tmp_path / "big.png"
    cv2.imwrite(str(img), np.zeros((768, 1024), np.uint8))
    proc = run_cli("calibrate-floor", "--camera", str(cam_file), "--pattern", "7x5", "--square",
                   "150", "-o", str(tmp_path / "o.yaml"), str(img))
    assert_one_line_error(proc, "1024x768", "640x480")


def test_bad_pattern_argument_exit_2():
    proc = run_cli("calibrate", "--pattern", "nine", "--square", "30", "-o", "x.yaml", "a.png")
    assert proc.returncode == 2 and "9x6" in proc.stderr and "Traceback" not in proc.stderr


def test_every_subcommand_is_mapped_to_the_module_registering_it():
    """main() builds a named command's parser from COMMAND_MODULES alone."""
    import argparse

    from dozervision import cli

    def names(modules):
        sub = next(a for a in cli.build_parser(modules)._actions
                   if isinstance(a, argparse._SubParsersAction))
        return set(sub.choices)

    assert names(cli.COMMANDS) == set(cli.COMMAND_MODULES)
    for command, module in cli.COMMAND_MODULES.items():
        assert command in names((module,)), (command, module)
