"""Calibration accuracy against the synthetic rig's truth, and the checks on bad data sets."""

from __future__ import annotations

import glob
import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
from conftest import real_set

from dozervision.camera.calibration import (
    CalibrationOptions,
    calibrate_intrinsics,
    leave_one_out_errors,
)
from dozervision.camera.calibration_run import (
    calibrate_floor_images,
    calibrate_images,
    calibration_summary,
    detect_views,
    floor_summary,
)
from dozervision.camera.chessboard import board_points, detect_chessboard
from dozervision.camera.files import camera_from_json, load_camera, save_camera
from dozervision.camera.floor import calibrate_floor, floor_world_points
from dozervision.errors import UserError
from dozervision.synth.evaluate import camera_errors
from dozervision.synth.rigs import tracking_camera


def _detect(files, pattern):
    return [detect_chessboard(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), pattern) for f in files]


@pytest.fixture(scope="module")
def synth_result(calib_set):
    files = sorted(calib_set.glob("view_*.png"))
    dets = _detect(files, (9, 6))
    return files, dets, calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0,
                                             (640, 480))


def test_synthetic_calibration_reaches_the_issue_figures(synth_result, calib_truth):
    _files, _dets, res = synth_result
    true = camera_from_json(calib_truth["camera"])
    cam = res.camera
    assert abs(cam.fx / true.fx - 1) < 0.001
    assert abs(cam.fy / true.fy - 1) < 0.001
    assert abs(cam.cx - true.cx) < 1.5 and abs(cam.cy - true.cy) < 1.5
    assert res.rms_px < 0.1
    assert len(res.used) == 20 and not res.warnings
    # the reported uncertainty is honest: the true values lie within 4 sd
    for name, t, e in (("fx", true.fx, cam.fx), ("fy", true.fy, cam.fy),
                       ("cx", true.cx, cam.cx), ("cy", true.cy, cam.cy)):
        assert abs(e - t) < 4 * res.std_intrinsics[name], name


def test_leave_one_out_step_matches_recalibration(synth_result):
    """The one-step held-out errors against really recalibrating without each view."""
    _files, dets, res = synth_result
    obj = board_points((9, 6), 30.0).astype(np.float32)
    img = [d.corners_px.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    k, d = np.asarray(res.camera.camera_matrix), np.asarray(res.camera.dist_coeffs)
    _r, k, d, rvecs, tvecs = cv2.calibrateCamera([obj] * len(img), img, (640, 480), k.copy(),
                                                  d.copy(), flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    approx = leave_one_out_errors(obj, img, k, d.ravel(), rvecs, tvecs, np.ones(9, bool))
    for i in (0, 7, 13):
        rest = img[:i] + img[i + 1:]
        _r, k_i, d_i, *_ = cv2.calibrateCamera([obj] * len(rest), rest, (640, 480), None, None)
        _ok, rv, tv = cv2.solvePnP(obj, img[i], k_i, d_i)
        proj, _ = cv2.projectPoints(obj, rv, tv, k_i, d_i)
        exact = np.sqrt(np.mean(np.sum((proj - img[i]).reshape(-1, 2) ** 2, axis=1)))
        assert approx[i] == pytest.approx(exact, rel=0.05)


def test_outlier_view_is_dropped_and_said_why(synth_result):
    files, dets, _res = synth_result
    bad = dets[3].corners_px.copy()
    bad[::3] += 2.5  # a third of the corners of view 3 are 2.5 px off: a bad detection
    dets = list(dets)
    dets[3] = replace(dets[3], corners_px=bad)
    res = calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0, (640, 480))
    assert not res.views[3].used and "outlier" in res.views[3].dropped
    assert sum(v.used for v in res.views) == 19
    kept = calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0, (640, 480),
                                CalibrationOptions(reject_outliers=False))
    assert kept.rms_px > 3 * res.rms_px


def test_views_only_in_the_image_centre_warn_about_coverage(synth_result):
    files, dets, _res = synth_result
    centre = [d for d in dets if np.all(np.abs(d.corners_px - [320, 240]).max(axis=1) < 250)
              and np.abs(d.corners_px.mean(axis=0) - [320, 240]).max() < 90]
    assert len(centre) >= 3
    res = calibrate_intrinsics([f"v{i}" for i in range(len(centre))], centre, (9, 6), 30.0,
                               (640, 480))
    assert any("never reached the image corner" in w for w in res.warnings)


def test_release_object_option_runs_calibrate_camera_ro(synth_result, calib_truth):
    files, dets, _res = synth_result
    res = calibrate_intrinsics([str(f) for f in files], dets, (9, 6), 30.0, (640, 480),
                               CalibrationOptions(release_object=True))
    true = camera_from_json(calib_truth["camera"])
    assert abs(res.camera.fx / true.fx - 1) < 0.002
    assert res.camera.info.flags == "release_object"


def test_floor_pose_world_error(synth_result, floor_dir):
    truth = json.loads((floor_dir / "truth.json").read_text())
    true = camera_from_json(truth["camera"])
    dets = _detect([floor_dir / f for f in truth["files"]], (7, 5))
    res = calibrate_floor(synth_result[2].camera, [d.corners_px for d in dets], (7, 5), 150.0)
    mx, _sx, my, _sy = res.error_mm
    assert mx < 0.3 and my < 0.3  # the thesis: 1.6 and 0.93 mm
    assert res.images_used == 2
    # against the truth, not only self-consistency: floor points and target-height points
    uv = np.stack(np.meshgrid(np.linspace(10, 629, 15), np.linspace(10, 469, 11)), -1)
    for z in (0.0, 190.0):
        err = np.linalg.norm(res.camera.pixel_to_world(uv, z) - true.pixel_to_world(uv, z), axis=-1)
        assert err.mean() < 0.3, z
    assert np.allclose(res.camera.world_to_pixel(floor_world_points((7, 5), 150.0)),
                       np.array(truth["corners_px"]), atol=0.2)
    assert res.resolution_mm_per_px == pytest.approx(2.9, abs=0.15)


def test_floor_board_moved_between_images_is_an_error(synth_result, floor_dir):
    truth = json.loads((floor_dir / "truth.json").read_text())
    c = np.array(truth["corners_px"])
    with pytest.raises(UserError, match="board is .* px away"):
        calibrate_floor(tracking_camera(False), [c, c + 5.0], (7, 5), 150.0, ["a.png", "b.png"])


# --- real images (skipped when ../shared/data is absent) -------------------------------------


def test_opencv_sample_set_beats_published_result():
    files = sorted(glob.glob(str(real_set("opencv_left") / "left*.jpg")))
    dets = _detect(files, (9, 6))
    res = calibrate_intrinsics(files, dets, (9, 6), 25.0, (640, 480))
    cam = res.camera
    assert len(res.used) == 13
    assert res.rms_px <= 0.21  # OpenCV publishes 0.393 px (fixed 11 px window)
    assert 532.0 <= cam.fx <= 534.5 and 532.0 <= cam.fy <= 534.5
    assert 341.5 <= cam.cx <= 343.5 and 233.0 <= cam.cy <= 235.5
    assert not any("over-fitted" in w or "poorly" in w or "undetermined" in w
                   for w in res.warnings)


@pytest.mark.parametrize("side", ["left", "right"])
def test_bad_low_resolution_set_warns(side):
    files = sorted(glob.glob(str(real_set("dreameer_320x240") / side / "*.jpg")))
    dets = _detect(files, (7, 5))
    res = calibrate_intrinsics(files, dets, (7, 5), 25.0, (320, 240))
    assert res.rms_px < 0.3  # the fit looks fine ...
    assert any("undetermined" in w for w in res.warnings)  # ... the parameters are not
    assert any("fx and fy differ" in w for w in res.warnings)


# --- runs over image files (the engines of `calibrate` and `calibrate-floor`) ---------------


def test_detect_views_reads_in_order_and_checks_sizes(tmp_path, calib_set, calib_truth):
    files = sorted(calib_set.glob("view_0*.png"))
    dets, size = detect_views(files, (9, 6), jobs=3)
    assert size == (640, 480) and len(dets) == len(files) == 10
    for det, view in zip(dets, calib_truth["views"], strict=False):  # order kept across threads
        assert np.abs(det.corners_px - np.array(view["corners_px"])).max() < 0.2
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint8))
    with pytest.raises(UserError, match="small.png: image is 320x240 px"):
        detect_views([files[0], small], (9, 6))


def test_calibrate_images_writes_the_camera_files_and_summary(tmp_path, calib_set, calib_truth):
    out, ros = tmp_path / "c.yaml", tmp_path / "ros.yaml"
    res = calibrate_images([str(calib_set / "view_0*.png")], (9, 6), 30.0, out, ros=ros)
    true = camera_from_json(calib_truth["camera"])
    assert abs(res.camera.fx / true.fx - 1) < 0.002 and len(res.used) == 10
    assert load_camera(out).fx == res.camera.fx and load_camera(ros).fx == res.camera.fx
    summary = calibration_summary(res, out)
    assert json.loads(json.dumps(summary)) == summary
    assert summary["output"] == str(out) and summary["views_used"] == 10
    assert [v["file"] for v in summary["views"]] == [
        str(f) for f in sorted(calib_set.glob("view_0*.png"))]
    with pytest.raises(UserError, match="no 10x7 chessboard found in any of the 10 image"):
        calibrate_images([str(calib_set / "view_0*.png")], (10, 7), 30.0, tmp_path / "x.yaml")
    assert not (tmp_path / "x.yaml").exists()


def test_calibrate_floor_images_skips_boardless_images_and_says_so(
        tmp_path, synth_result, floor_dir):
    cam_file = tmp_path / "cam.yaml"
    save_camera(synth_result[2].camera, cam_file)
    truth = json.loads((floor_dir / "truth.json").read_text())
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640), 90, np.uint8))
    warned = []
    out = tmp_path / "floor.yaml"
    res = calibrate_floor_images([str(floor_dir / truth["files"][0]), str(blank)], cam_file,
                                 (7, 5), 150.0, out, warn=warned.append)
    assert warned == [f"board not found in {blank}; skipped"]
    assert res.images_used == 1 and load_camera(out).has_floor_pose
    true = camera_from_json(truth["camera"])
    assert np.linalg.norm(res.camera.centre_world_mm - true.centre_world_mm) < 3.0
    summary = floor_summary(res, out)
    assert summary["images_used"] == 1 and summary["output"] == str(out)
    assert summary["world_error_mm"]["mean_abs_dx"] == res.error_mm[0]
    np.testing.assert_allclose(summary["rotation_matrix"], res.camera.rotation)
    with pytest.raises(UserError, match="no 7x5 chessboard found in any of the 1 image"):
        calibrate_floor_images([str(blank)], cam_file, (7, 5), 150.0, out)


def test_camera_errors_of_a_shifted_camera():
    true = tracking_camera()
    shift = np.array([10.0, -4.0, 0.0])  # camera centre moved, orientation kept
    moved = true.with_floor_pose(true.rotation, true.translation_mm - true.rotation @ shift)
    err = camera_errors(moved, true)
    np.testing.assert_allclose(err.centre_mm, shift, atol=1e-9)
    assert set(err.world_mm) == {0.0, 190.0}
    for z in (0.0, 190.0):  # a pure shift moves every pixel's world point by the shift
        assert err.world_mm[z].shape == (108,)
        np.testing.assert_allclose(err.world_mm[z], np.linalg.norm(shift), rtol=1e-9)
    assert [n for n, _t, _e in err.intrinsics] == ["fx (px)", "fy (px)", "cx (px)", "cy (px)"]
    assert all(t == e for _n, t, e in err.intrinsics + err.distortion)
    assert camera_errors(true, true).world_mm[0.0].max() == 0.0
