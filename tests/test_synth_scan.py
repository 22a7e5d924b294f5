"""Synthetic laser scans: geometry of the truth, the rendered stripe, shadows, the scan set."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dozervision.config import default_rig
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.scandir import read_scan
from dozervision.synth.render import SensorModel
from dozervision.synth.rigs import scan_camera
from dozervision.synth.scan import (
    BEAM_HEIGHTS_MM,
    FloorTexture,
    make_beams,
    make_pile,
    read_scan_truth,
    scan_renderer,
    scan_set,
    true_laser_geometry,
)

CLEAN = SensorModel(blur_sigma_px=0.6, vignetting=0.2, noise_sd=0.0)
MID = 200  # a microstep in the fine part of the schedule, stripe near X ~ 690 mm


@pytest.fixture(scope="module")
def beams():
    return scan_renderer("beams", seed=0)


@pytest.fixture(scope="module")
def beams_truth(beams):
    return beams.truth([0, 100, MID, 300, 334])


def test_scene_geometry() -> None:
    cam = scan_camera()
    laser = true_laser_geometry()
    # the task space's corners are in view, with a margin
    corners = np.array([[0, 0, 0], [1200, 0, 0], [0, -500, 0], [1200, -500, 0.0]])
    uv = cam.world_to_pixel(corners)
    assert np.all(uv > 20) and np.all(uv[:, 0] < 1004) and np.all(uv[:, 1] < 748)
    # the true laser sweeps the task space with the rig's schedule, not exactly the nominal
    ms = np.array(default_rig().laser.frame_microsteps())
    x = laser.floor_x(ms, -250.0)
    assert -10 < x[0] < 10 and 1190 < x[-1] < 1240
    assert laser != LaserGeometry.from_rig()


def test_truth_lies_on_the_plane_and_the_surface_and_projects_to_its_pixel(
    beams, beams_truth
) -> None:
    tr = beams_truth
    assert tr.orientation == "rows"
    cam, laser, fld = beams.scene.camera, beams.scene.laser, beams.scene.field
    ok = np.isfinite(tr.pos_px)
    assert ok.mean() > 0.97
    k, v = np.nonzero(ok)
    xyz = tr.xyz_mm[k, v]
    np.testing.assert_allclose(laser.signed_distance(xyz, tr.microsteps[k]), 0.0, atol=1e-5)
    uv = cam.world_to_pixel(xyz)
    np.testing.assert_allclose(uv[:, 0], tr.pos_px[k, v], atol=1e-5)
    np.testing.assert_allclose(uv[:, 1], v, atol=1e-5)
    # and without the classes the renderer uses: cv2.projectPoints with the camera's pose, and
    # each plane built with cv2.Rodrigues (the fan's ray: the vertical across the axis turned
    # by the plane angle about the axis, towards down x axis)
    rvec = cv2.Rodrigues(np.asarray(cam.rotation))[0]
    uv_cv = cv2.projectPoints(xyz.reshape(-1, 1, 3), rvec, np.asarray(cam.translation_mm),
                              np.asarray(cam.camera_matrix), np.asarray(cam.dist_coeffs))[0]
    np.testing.assert_allclose(uv_cv.reshape(-1, 2), np.stack([tr.pos_px[k, v], v], -1),
                               atol=1e-4)
    a = np.asarray(laser.axis_dir)
    down = np.array([0.0, 0.0, -1.0]) + a[2] * a
    down /= np.linalg.norm(down)
    for m in np.unique(tr.microsteps[k]):
        th = np.radians(laser.angle0_deg + m * laser.deg_per_microstep)
        fan = cv2.Rodrigues(-th * a)[0] @ down
        normal = np.cross(a, fan)
        sel = tr.microsteps[k] == m
        np.testing.assert_allclose((xyz[sel] - np.asarray(laser.axis_point_mm)) @ normal, 0.0,
                                   atol=1e-5)
    # on the surface: Z is the floor or a bar's top, or on a bar's wall (between them)
    h = fld.height(xyz[:, 0], xyz[:, 1])
    on_top = np.abs(xyz[:, 2] - h) < 1e-6
    assert on_top.mean() > 0.99
    wx, wy = xyz[~on_top, 0], xyz[~on_top, 1]
    step_x = fld.height(wx - 0.01, wy) != fld.height(wx + 0.01, wy)
    step_y = fld.height(wx, wy - 0.01) != fld.height(wx, wy + 0.01)
    assert np.all(step_x | step_y)  # the others are on a wall


def test_floor_truth_is_the_plane_floor_line() -> None:
    r = scan_renderer("floor", seed=0, supersample=1)
    tr = r.truth([0, 167, 334])
    cam, laser = r.scene.camera, r.scene.laser
    assert np.all(tr.n_lit == 1) and np.all(tr.n_shadowed == 0)
    # independent: the ray of each truth pixel meets the floor on the laser plane
    for k, m in enumerate(tr.microsteps):
        uv = tr.image_points(k)
        floor = cam.pixel_to_world(uv, 0.0)
        np.testing.assert_allclose(laser.signed_distance(floor, m), 0.0, atol=1e-6)
        np.testing.assert_allclose(tr.xyz_mm[k], floor, atol=1e-6)


def test_brightest_pixel_per_row_is_within_a_pixel_of_the_truth(beams, beams_truth) -> None:
    tr = beams_truth
    for k, m in enumerate(tr.microsteps):
        img = beams.frame(int(m), k, sensor=CLEAN).astype(np.int16)
        diff = img - beams.laser_off(sensor=CLEAN).astype(np.int16)
        rows = np.flatnonzero(tr.clean[k])
        assert rows.size > 0.9 * np.count_nonzero(tr.n_lit[k])
        pos = tr.pos_px[k, rows]
        u0 = np.clip(np.rint(pos).astype(int) - 6, 0, 1023 - 13)
        win = diff[rows[:, None], u0[:, None] + np.arange(13)]
        best = u0 + np.argmax(win, axis=1)
        err = np.abs(best - pos)
        assert np.mean(err <= 1.0) > 0.995, (m, np.max(err))
        assert np.max(err) <= 1.5


def test_laser_off_image_has_no_stripe(beams, beams_truth) -> None:
    off = beams.laser_off(sensor=CLEAN).astype(np.int16)
    k = 2
    frame = beams.frame(MID, k, sensor=CLEAN).astype(np.int16)
    uv = beams_truth.image_points(k)
    good = beams_truth.clean[k]
    rows = np.flatnonzero(good)
    cols = np.rint(uv[good, 0]).astype(int)
    on = frame[rows, cols] - off[rows, cols]
    assert np.median(on) > 60  # the stripe is there with the laser on ...
    # ... and nowhere without it: the laser-off image along the stripe is just the background
    assert np.all(off[rows, cols] < 60)
    # far (> 10 px) from every crossing of this line and of the three lines on either side
    far = np.ones((768, 1024), bool)
    u_all = np.arange(1024)
    mine = beams_truth.all_frame == k
    for line, pos in zip(beams_truth.all_line[mine], beams_truth.all_pos_px[mine], strict=True):
        lo, hi = max(line - 3, 0), line + 4
        far[lo:hi] &= np.abs(u_all - pos) > 10
    far &= good[:, None]
    assert np.all(frame[far] == off[far])  # no noise here: identical away from the stripe
    # the noisy laser-off image is the same background plus noise
    noisy = beams.laser_off().astype(np.int16)
    assert 0.5 < np.std(noisy - off) < 3.0


def test_beams_are_steps_in_the_truth(beams, beams_truth) -> None:
    tr = beams_truth
    fld = beams.scene.field
    assert sorted(b.top_mm for b in fld.boxes) == list(BEAM_HEIGHTS_MM)
    for k in range(len(tr.microsteps)):
        xyz = tr.xyz_mm[k]
        ok = np.isfinite(xyz[:, 0])
        x_floor = xyz[ok & (np.abs(xyz[:, 2]) < 1e-9), 0]
        for b in fld.boxes:
            inside = ok & (xyz[:, 1] > b.y0 + 0.5) & (xyz[:, 1] < b.y1 - 0.5)
            on_bar = inside & (xyz[:, 0] > b.x0 + 1) & (xyz[:, 0] < b.x1 - 1)
            if not on_bar.any():
                continue
            # a plateau at exactly the bar's height ...
            np.testing.assert_allclose(xyz[on_bar, 2], b.top_mm, atol=1e-6)
            # ... seen closer to the laser (smaller u) than the floor stripe beside it
            assert np.median(tr.pos_px[k, on_bar]) < np.median(tr.pos_px[k][ok]) - 2
            assert np.median(xyz[on_bar, 0]) < np.median(x_floor) - b.top_mm * 0.9
        # all four bars are crossed in the middle of the sweep
    xyz = tr.xyz_mm[2]
    tops = {round(float(z), 2) for z in xyz[np.isfinite(xyz[:, 2]), 2]}
    assert {0.0, *BEAM_HEIGHTS_MM} <= tops


def test_shadow_beside_a_bar_leaves_rows_without_stripe(beams, beams_truth) -> None:
    tr = beams_truth
    k = 2
    shadow_rows = np.flatnonzero((tr.n_lit[k] == 0) & (tr.n_shadowed[k] > 0))
    assert shadow_rows.size >= 3  # the tallest bar's shadow, away from the laser in Y
    img = beams.frame(MID, k, sensor=CLEAN).astype(np.int16)
    diff = img - beams.laser_off(sensor=CLEAN).astype(np.int16)
    peak = np.median(np.max(diff[tr.n_lit[k] == 1], axis=1))
    sel = np.isin(tr.all_line, shadow_rows) & (tr.all_frame == k) & ~tr.all_lit
    # a shadow is where the laser cannot see: those crossings are on the floor beside a bar
    assert np.all(np.abs(tr.all_xyz_mm[sel, 2]) < 1e-6)
    # where a shadow is wider than the blur, an image row shows no stripe above the 15 %
    # threshold at all (rows at its border mix lit floor into their pixels)
    u = np.rint(tr.all_pos_px[sel]).astype(int)
    v = tr.all_line[sel]
    win = diff[v[:, None], u[:, None] + np.arange(-8, 9)]
    dark = np.max(win, axis=1) < 0.15 * peak
    assert dark.sum() >= 1
    assert not np.any(tr.clean[k, v])


def test_pile_is_deterministic_per_seed_and_the_right_size() -> None:
    a = make_pile(0)
    b = make_pile(0)
    c = make_pile(1)
    np.testing.assert_array_equal(a.heights, b.heights)
    np.testing.assert_array_equal(a.albedos, b.albedos)
    assert not np.array_equal(a.heights, c.heights)
    xs, ys, h = a.truth_grid(1.0)
    xx, yy = np.meshgrid(xs, ys)
    core = (xx > 200) & (xx < 700) & (yy > -380) & (yy < -120)
    assert 17.0 < np.mean(h[core]) < 23.0  # a ~20 mm pile
    assert np.max(h) < 32.0
    bare = (xx > 900) & (yy < -20) & (yy > -480)
    assert np.mean(h[bare] == 0) > 0.95  # bare floor beyond the pile, a few loose stones
    assert np.mean(h[bare] > 0) > 0.002
    np.testing.assert_array_equal(FloorTexture(3).grid, FloorTexture(3).grid)
    assert make_beams().params() == make_beams().params()


def test_frames_are_deterministic(beams) -> None:
    f1 = beams.frame(150, 7)
    f2 = beams.frame(150, 7)
    f3 = beams.frame(150, 8)  # another frame number: other noise and speckle change
    np.testing.assert_array_equal(f1, f2)
    assert not np.array_equal(f1, f3)
    assert np.abs(f1.astype(int) - f3).mean() < 3


def test_saturated_variant_clips() -> None:
    r = scan_renderer("floor", seed=0, supersample=1, saturated=True)
    img = r.frame(0, 0)
    assert np.count_nonzero(img == 255) > 500


def test_scan_set_round_trips_through_read_scan() -> None:
    d = scan_set("beams", seed=0, frames=5)
    assert scan_set("beams", seed=0, frames=5) == d  # cached
    scan = read_scan(d)
    assert scan.complete and scan.missing == () and scan.extra == ()
    assert scan.image_size == (1024, 768)
    schedule = np.array(default_rig().laser.frame_microsteps())
    np.testing.assert_array_equal(scan.microsteps, schedule[[0, 68, 137, 206, 274]])
    assert np.all(np.diff(scan.times_s) > 0)
    img = scan.load_frame(2)
    off = scan.load_laser_off()
    assert img.shape == (768, 1024) and off.shape == (768, 1024)
    assert scan.rig["laser"]["microsteps_per_rev"] == 6400
    assert Path(scan.rig["path"]).is_absolute() and Path(scan.rig["path"]).is_file()
    assert scan.camera_path is None  # synthetic: the true camera is in truth/ only
    truth = read_scan_truth(d)
    assert truth.orientation == "rows" and truth.scene == "beams"
    np.testing.assert_array_equal(truth.stripes.microsteps, scan.microsteps)
    assert truth.laser == true_laser_geometry()
    np.testing.assert_allclose(truth.camera.camera_matrix, scan_camera().camera_matrix)
    assert truth.height_mm.shape == (truth.y_mm.size, truth.x_mm.size)
    assert float(truth.height_at(np.array(600.0), np.array(-60.0))) == pytest.approx(25.4)
    assert float(truth.height_at(np.array(600.0), np.array(-250.0))) == 0.0
    meta = json.loads((d / "truth.json").read_text())
    assert sorted(b["top_mm"] for b in meta["field"]["boxes"]) == list(BEAM_HEIGHTS_MM)
    from dozervision.camera.files import load_camera

    cam = load_camera(d / "truth" / "scan_camera.yaml", (1024, 768))
    np.testing.assert_allclose(cam.rotation, scan_camera().rotation, atol=1e-12)
    # the stripe is in the image where the truth says
    diff = img.astype(int) - off
    uv = truth.stripes.image_points(2)
    good = np.flatnonzero((truth.stripes.n_lit[2] == 1) & (truth.stripes.n_shadowed[2] == 0))
    cols = np.rint(uv[good, 0]).astype(int)
    assert np.median(diff[good, cols]) > 40


def test_pile_truth_and_stripe() -> None:
    r = scan_renderer("pile", seed=0, supersample=1)
    fld, laser, cam = r.scene.field, r.scene.laser, r.scene.camera
    ms = [60, 150, 240]  # stripe over the pile (X ~ 180, 420, 660 mm)
    tr = r.truth(ms)
    ok = np.isfinite(tr.pos_px)
    k, v = np.nonzero(ok)
    xyz = tr.xyz_mm[k, v]
    np.testing.assert_allclose(laser.signed_distance(xyz, tr.microsteps[k]), 0.0, atol=1e-5)
    np.testing.assert_allclose(xyz[:, 2], fld.height(xyz[:, 0], xyz[:, 1]), atol=1e-6)
    np.testing.assert_allclose(cam.world_to_pixel(xyz)[:, 0], tr.pos_px[k, v], atol=1e-5)
    on_pile = (xyz[:, 1] > -400) & (xyz[:, 1] < -100)
    assert 15.0 < np.median(xyz[on_pile, 2]) < 25.0
    # stones shadow each other and hide parts of the stripe from the camera: some lines have
    # no lit crossing, but most lines over the pile do, and many are clean
    pile_rows = np.unique(v[on_pile])
    for kk in range(len(ms)):
        lit_rows = np.isfinite(tr.pos_px[kk, pile_rows])
        assert lit_rows.mean() > 0.8
        assert tr.clean[kk, pile_rows].mean() > 0.3
    assert np.any(tr.n_shadowed[:, pile_rows] > 0)
    clean = SensorModel(blur_sigma_px=0.6, vignetting=0.2, noise_sd=0.0)
    off = r.laser_off(sensor=clean).astype(np.int16)
    for kk, m in enumerate(ms):
        diff = r.frame(m, kk, sensor=clean).astype(np.int16) - off
        rows = np.flatnonzero(tr.clean[kk])
        pos = tr.pos_px[kk, rows]
        u0 = np.rint(pos).astype(int) - 5
        best = u0 + np.argmax(diff[rows[:, None], u0[:, None] + np.arange(11)], axis=1)
        assert np.mean(np.abs(best - pos) <= 1.0) > 0.98


def test_truth_per_column_when_the_camera_is_turned() -> None:
    from dozervision.synth.rigs import floor_pose
    from dozervision.synth.scan import ScanRenderer, make_scan_scene

    cam = scan_camera()
    rot, t = floor_pose((600.0, -250.0, 1900.0), (0.5, -0.7), 90.0)
    turned = cam.with_floor_pose(rot, t)
    r = ScanRenderer(make_scan_scene("floor", supersample=1, camera=turned))
    tr = r.truth([100])
    assert tr.orientation == "columns" and tr.pos_px.shape == (1, 1024)
    ok = np.isfinite(tr.pos_px[0])
    assert ok.sum() > 600
    uv = tr.image_points(0)[ok]
    np.testing.assert_array_equal(uv[:, 0], np.flatnonzero(ok))
    floor = turned.pixel_to_world(uv, 0.0)
    np.testing.assert_allclose(r.scene.laser.signed_distance(floor, 100), 0.0, atol=1e-6)
    img = r.frame(100, 0).astype(int) - r.laser_off()
    cols = np.flatnonzero(tr.clean[0])
    rows = np.rint(tr.pos_px[0, cols]).astype(int)
    assert np.median(img[rows, cols]) > 40
