"""Corner detection against the synthetic rig's true corner positions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dozervision.camera.chessboard import detect_chessboard, normalize_corner_order, refine_corners


def _views(calib_set, truth, n=None):
    for v in truth["views"][:n]:
        yield cv2.imread(str(calib_set / v["file"]), cv2.IMREAD_GRAYSCALE), np.array(
            v["corners_px"])


def test_classic_detector_finds_true_corners_in_canonical_order(calib_set, calib_truth):
    errs = []
    for grey, true in _views(calib_set, calib_truth):
        det = detect_chessboard(grey, (9, 6))
        assert det.found and det.order_rule == "colour"
        errs.append(np.linalg.norm(det.corners_px - true, axis=-1))
    e = np.concatenate(errs)
    assert np.sqrt(np.mean(e**2)) < 0.06  # px: the order is right and sub-pixel is accurate
    assert e.max() < 0.2


def test_sb_detector_compared_on_ground_truth(calib_set, calib_truth):
    """findChessboardCornersSB stays an option; on these views it is the less accurate one."""
    classic, sb = [], []
    for grey, true in _views(calib_set, calib_truth, 6):
        a, b = detect_chessboard(grey, (9, 6), "classic"), detect_chessboard(grey, (9, 6), "sb")
        assert a.found and b.found
        classic.append(np.linalg.norm(a.corners_px - true, axis=-1))
        sb.append(np.linalg.norm(b.corners_px - true, axis=-1))
    rms_classic = np.sqrt(np.mean(np.concatenate(classic) ** 2))
    rms_sb = np.sqrt(np.mean(np.concatenate(sb) ** 2))
    assert rms_sb < 0.3  # both in canonical order (a wrong order would be many px off)
    assert rms_classic < rms_sb


@pytest.mark.parametrize("perm", ["identity", "rot180", "flip_rows", "flip_cols"])
def test_order_normalisation_undoes_any_detector_order(calib_set, calib_truth, perm):
    grey, true = next(_views(calib_set, calib_truth))
    g = true.reshape(6, 9, 2)
    scrambled = {"identity": g, "rot180": g[::-1, ::-1], "flip_rows": g[::-1],
                 "flip_cols": g[:, ::-1]}[perm]
    back, rule = normalize_corner_order(scrambled.reshape(-1, 2), (9, 6), grey)
    assert rule == "colour"
    assert np.array_equal(back, true)


def test_symmetric_floor_board_order_follows_image(floor_dir):
    import json

    truth = json.loads((floor_dir / "truth.json").read_text())
    grey = cv2.imread(str(floor_dir / truth["files"][0]), cv2.IMREAD_GRAYSCALE)
    true = np.array(truth["corners_px"])
    g = true.reshape(5, 7, 2)
    for scrambled in (g, g[::-1, ::-1], g[::-1], g[:, ::-1]):
        back, rule = normalize_corner_order(scrambled.reshape(-1, 2), (7, 5), grey)
        assert rule == "image"
        assert np.array_equal(back, true)


def test_window_follows_board_size_and_fixed_large_window_drags_corners(calib_set, calib_truth):
    """A half-window reaching the neighbouring corners biases them; 0.35 x spacing does not."""
    grey, true = next(_views(calib_set, calib_truth))
    grey = cv2.resize(grey, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    true = (true + 0.5) * 0.5 - 0.5
    det = detect_chessboard(grey, (9, 6))
    assert det.found
    assert det.window_px == max(2, round(0.35 * det.spacing_px))
    fixed = refine_corners(grey, det.corners_px, 11)
    err_adaptive = np.linalg.norm(det.corners_px - true, axis=-1).max()
    err_fixed = np.linalg.norm(fixed - true, axis=-1).max()
    assert err_adaptive < 0.25
    assert err_fixed > 2 * err_adaptive


def test_no_board_reports_not_found():
    grey = np.full((480, 640), 128, np.uint8)
    assert not detect_chessboard(grey, (9, 6)).found
