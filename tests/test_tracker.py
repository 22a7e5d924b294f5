"""The tracker against the synthetic rig's ground truth (rendered scenes, known geometry)."""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
import pytest
from conftest import REPO

from dozervision.camera.files import load_camera
from dozervision.config import default_rig
from dozervision.synth.evaluate import displacement_errors_pct, track_sequence, tracking_errors
from dozervision.synth.rigs import tracking_camera
from dozervision.tracking.targets import (
    Finder,
    PlaneMapper,
    TargetGeometry,
    find_blobs,
    refine_targets,
)
from dozervision.tracking.tracker import (
    LOST,
    REACQUIRED,
    TRACKED,
    TrackerModel,
    TrackerState,
    track_frame,
)


@lru_cache(maxsize=8)
def tracked(name: str, camera_file: str | None = None):
    """Track a whole cached synthetic sequence: (results, truth).

    With the true camera, or with ``camera_file`` (a calibration of it).
    """
    from dozervision.synth.tracking import tracking_set

    camera = None if camera_file is None else load_camera(camera_file)
    return track_sequence(tracking_set(name), camera)


def errors(results, truth):
    e = tracking_errors(results, truth)
    return e.centre_px, e.world_mm, e.heading_deg


def visible(t) -> bool:
    return t.large_visible and t.small_visible


# --- accuracy ------------------------------------------------------------------------------------
def test_path_accuracy_meets_the_figures():
    results, truth = tracked("path")
    px, mm, hd = errors(results, truth)
    assert len(px) >= 2 * 0.99 * sum(visible(t) for t in truth)
    assert np.median(px) <= 0.04, np.median(px)
    assert np.percentile(px, 95) <= 0.12, np.percentile(px, 95)
    assert np.median(mm) <= 0.2, np.median(mm)
    assert np.median(hd) <= 0.05, np.median(hd)


def test_every_visible_frame_of_the_path_is_tracked_in_the_roi():
    results, truth = tracked("path")
    statuses = [r.status for r in results]
    assert statuses[0] == REACQUIRED
    assert all(s == TRACKED for s in statuses[1:]), {s: statuses.count(s) for s in set(statuses)}
    # the ROI followed the robot: much smaller than the frame, and it contains both targets
    for r in results[1:]:
        u0, v0, u1, v1 = r.roi
        assert (u1 - u0) * (v1 - v0) < 0.15 * 640 * 480
        for t in (r.pose.large, r.pose.small):
            assert u0 <= t.centre_px[0] < u1 and v0 <= t.centre_px[1] < v1


def test_distractors_and_occlusion_never_give_a_false_pose():
    results, truth = tracked("distractors")
    _, mm, _ = errors(results, truth)
    assert mm.max() < 1.0, mm.max()  # every pose reported is right (no pebble, ring or disc)
    for r, t in zip(results, truth, strict=True):
        if t.occluded == "full" or not (t.large_visible or t.small_visible):
            assert r.pose is None, (r.frame, t.occluded)
        if visible(t) and t.occluded == "":
            assert r.pose is not None, r.frame  # clutter never costs a visible frame
    # pose back on the first frame after the occlusion ends
    occ = [k for k, t in enumerate(truth) if t.occluded]
    assert occ, "the scenario has an occlusion"
    first_clear = max(occ) + 1
    assert results[first_clear].status == REACQUIRED
    assert all(results[k].status == LOST for k in occ if truth[k].occluded == "full")


def test_leaving_and_re_entering_the_view():
    results, truth = tracked("leave")
    _, mm, _ = errors(results, truth)
    assert mm.max() < 1.0
    out = [k for k, t in enumerate(truth) if not (t.large_visible or t.small_visible)]
    assert out, "the robot leaves the image"
    assert all(results[k].status == LOST for k in out)
    # back on the first frame both targets are in view with room for their edge profiles
    # (3 px beyond the rim); a target cut by the image border is not measured
    def clear(t) -> bool:
        return visible(t) and all(
            min(u, v, 639 - u, 479 - v) > r_px + 4
            for (u, v), r_px in ((t.large_px, 40 / 2.9), (t.small_px, 25 / 2.9)))

    back = next(k for k in range(max(out), len(truth)) if clear(truth[k]))
    assert results[back].pose is not None
    assert results[back].status == REACQUIRED
    assert all(results[k].pose is not None for k in range(back, len(truth)) if clear(truth[k]))
    # a lost run ends with exactly one reacquired frame, then tracked frames
    for k in range(1, len(results)):
        if results[k].pose is not None and results[k - 1].pose is None:
            assert results[k].status == REACQUIRED


@pytest.mark.parametrize("calibrated", [False, True], ids=["true-camera", "calibrated-camera"])
def test_table_a3_moves_displacement_error_without_sign(calibrated, request):
    # the calibrated camera is calibrated here, from the synthetic rig's chessboard views and
    # floor board (conftest.calibrated_tracking_camera), so this is calibration + tracking end
    # to end: a calibration regression shows here
    camera_file = (str(request.getfixturevalue("calibrated_tracking_camera")) if calibrated
                   else None)
    results, truth = tracked("moves", camera_file)
    rel = np.array(list(displacement_errors_pct(results, truth).values()))
    assert len(rel) >= 14
    print("displacement errors %", np.round(rel, 4))
    assert np.abs(rel).max() <= 0.1, rel
    # no systematic sign: the thesis's system read 2.3 % long on every move
    assert abs(rel.mean()) <= 0.5 * np.abs(rel).max() + 1e-3, rel
    assert (rel > 0).any() and (rel < 0).any()


@pytest.mark.parametrize("name", ["tracking_camera.yaml", "scan_camera.yaml"])
def test_the_committed_camera_files_are_the_synthetic_rig(name):
    """calib/*.yaml (the demo's cameras, used by the examples) against the synthetic truth:
    pixels map to the floor and to the targets' plane within a fraction of a pixel's
    footprint everywhere in the image."""
    from dozervision.synth.rigs import scan_camera

    committed = load_camera(REPO / "calib" / name)
    truth = tracking_camera() if name.startswith("tracking") else scan_camera()
    assert committed.image_size == truth.image_size
    w, h = truth.image_size
    uu, vv = np.meshgrid(np.linspace(0, w - 1, 17), np.linspace(0, h - 1, 13))
    uv = np.stack([uu.ravel(), vv.ravel()], -1)
    for z in (0.0, 190.0):
        err = np.linalg.norm(committed.pixel_to_world(uv, z) - truth.pixel_to_world(uv, z), axis=1)
        mm_px = float(np.median(truth.floor_resolution_mm_per_px(uv, z)))
        assert err.max() < 0.25 * mm_px, (z, err.max(), mm_px)


# --- the parts -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finder():
    cam = tracking_camera()
    return Finder.create(PlaneMapper(cam, 190.0), TargetGeometry(80.0, 50.0, 190.0))


def test_plane_table_agrees_with_the_exact_mapping(finder):
    cam = finder.mapper.camera
    rng = np.random.default_rng(3)
    uv = rng.uniform([0, 0], [639, 479], size=(500, 2))
    exact = cam.pixel_to_world(uv, 190.0)[:, :2]
    fast = finder.mapper.to_plane(uv)
    mm_px = finder.mapper.resolution_mm_per_px(320, 240)
    assert np.abs(fast - exact).max() / mm_px < 1e-3
    back = finder.mapper.to_pixel(fast)
    assert np.abs(back - uv).max() < 2e-3


def disc_image(cam, discs, size=(640, 480), background=40.0, s=4):
    """Anti-aliased bright discs on the plane Z=190 (supersampled), with mild noise."""
    w, h = size
    u = (np.arange(w * s) + 0.5) / s - 0.5
    v = (np.arange(h * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    xy = PlaneMapper(cam, 190.0).to_plane(np.stack([uu.ravel(), vv.ravel()], -1))
    img = np.full(len(xy), background)
    for x, y, r_out, r_in, grey in discs:
        d = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        cov = np.clip(0.5 - (d - r_out) / 0.8, 0, 1)
        if r_in:
            cov *= np.clip(0.5 + (d - r_in) / 0.8, 0, 1)
        img = img * (1 - cov) + grey * cov
    img = img.reshape(h * s, w * s).reshape(h, s, w, s).mean(axis=(1, 3))
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + np.random.default_rng(0).normal(0, 2, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def test_a_ring_of_target_size_is_not_a_target(finder):
    cam = finder.mapper.camera
    img = disc_image(cam, [(400, -300, 40, 0, 220), (650, -300, 40, 27, 220)])
    blobs = find_blobs(img, (0, 0), finder)
    fits = [f for f in refine_targets(img, (0, 0), blobs, finder) if f]
    assert len(fits) == 1
    assert abs(fits[0].centre_mm[0] - 400) < 0.2 and fits[0].kind == "large"


def _fits(img, finder):
    return [f for f in refine_targets(img, (0, 0), find_blobs(img, (0, 0), finder), finder) if f]


def test_a_half_hidden_target_is_rejected_not_biased(finder):
    """Of two whole targets, the one half hidden by a dark board gives no fit at all (not a
    fit pulled towards its visible part); the other, in the same image, is still found."""
    cam = finder.mapper.camera
    img = disc_image(cam, [(400, -300, 40, 0, 220), (750, -300, 40, 0, 220)])
    u, _ = cam.world_to_pixel(np.array([400.0, -300.0, 190.0]))
    u2, _ = cam.world_to_pixel(np.array([750.0, -300.0, 190.0]))
    hidden = img.copy()
    hidden[:, int(u) + 4:int(u2) - 25] = 35  # a dark board over the right third of the first
    assert sorted(round(f.centre_mm[0]) for f in _fits(img, finder)) == [400, 750]
    cut = _fits(hidden, finder)
    assert len(cut) == 1 and abs(cut[0].centre_mm[0] - 750) < 0.2, cut


def test_wrong_size_discs_are_not_targets(finder):
    """62 and 36 mm discs beside an 80 mm target in the same image: only the target fits."""
    cam = finder.mapper.camera
    img = disc_image(cam, [(400, -300, 31, 0, 220), (700, -300, 18, 0, 220),
                           (550, -100, 40, 0, 220)])
    blobs = find_blobs(img, (0, 0), finder)
    assert len(blobs) >= 2  # the 62 mm disc is a candidate that the fit then refuses
    fits = _fits(img, finder)
    assert len(fits) == 1 and fits[0].kind == "large", fits
    assert np.hypot(fits[0].centre_mm[0] - 550, fits[0].centre_mm[1] + 100) < 0.2


def test_uneven_lighting_does_not_need_a_tuned_threshold(finder):
    cam = finder.mapper.camera
    img = disc_image(cam, [(300, -300, 40, 0, 220), (800, -300, 25, 0, 220)]).astype(float)
    img *= np.linspace(0.45, 1.0, 640)[None, :]  # the left target at less than half the light
    img = np.clip(img + 60 * np.linspace(1, 0, 640)[None, :], 0, 255).astype(np.uint8)
    fits = [f for f in refine_targets(img, (0, 0), find_blobs(img, (0, 0), finder), finder) if f]
    assert sorted(f.kind for f in fits) == ["large", "small"]
    for f in fits:
        x_true = 300 if f.kind == "large" else 800
        assert abs(f.centre_mm[0] - x_true) < 0.3 and abs(f.centre_mm[1] + 300) < 0.3


def test_fixed_threshold_from_the_rig(finder):
    cam = finder.mapper.camera
    rig = default_rig()
    import dataclasses

    fixed = dataclasses.replace(rig, tracking_camera=dataclasses.replace(
        rig.tracking_camera, threshold=130))
    model = TrackerModel.from_rig(cam, fixed)
    assert model.fixed_level == 130.0
    img = disc_image(cam, [(400, -300, 40, 0, 220), (577, -300, 25, 0, 220)])
    res, _ = track_frame(model, TrackerState(), img, 0.0, 0)
    assert res.pose is not None
    assert abs(res.pose.x_c_mm - 400) < 0.3 and abs(res.pose.x_b_mm - 577) < 0.3


def two_targets(cam, x_c, y_c, heading_deg, sep=177.0):
    h = math.radians(heading_deg)
    return disc_image(cam, [(x_c, y_c, 40, 0, 220),
                            (x_c + sep * math.cos(h), y_c + sep * math.sin(h), 25, 0, 220)])


def test_pose_heading_velocity_and_x_a():
    cam = tracking_camera()
    model = TrackerModel.from_rig(cam, default_rig())
    r0, s = track_frame(model, TrackerState(), two_targets(cam, 400, -300, 30.0), 1.0, 0)
    r1, s = track_frame(model, s, two_targets(cam, 405, -300, 30.0), 1.0625, 1)
    assert r0.status == REACQUIRED and r1.status == TRACKED
    p0, p1 = r0.pose, r1.pose
    assert math.isnan(p0.v_b_mm_s)  # no backward difference on the first found frame
    assert abs(p1.heading_deg - 30.0) < 0.05  # A.17, degrees from +X towards +Y
    assert p1.v_b_mm_s == pytest.approx((p1.x_b_mm - p0.x_b_mm) / 0.0625)
    assert abs(p1.v_b_mm_s - 80.0) < 8.0
    assert p1.x_a_mm == pytest.approx(p1.x_b_mm + 150.0 * math.cos(math.radians(p1.heading_deg)))
    assert abs(p1.separation_mm - 177.0) < 0.3


def test_a_pair_at_the_wrong_distance_is_no_robot():
    cam = tracking_camera()
    model = TrackerModel.from_rig(cam, default_rig())
    res, st = track_frame(model, TrackerState(), two_targets(cam, 400, -300, 0.0, sep=230.0), 0, 0)
    assert res.status == LOST and res.pose is None and len(res.fits) == 2


def test_roi_follows_then_doubles_back_to_the_full_frame():
    cam = tracking_camera()
    model = TrackerModel.from_rig(cam, default_rig())
    r0, s = track_frame(model, TrackerState(), two_targets(cam, 400, -300, 0.0), 0, 0)
    assert r0.roi == (0, 0, 640, 480) and s.roi is not None
    u0, v0, u1, v1 = s.roi
    mid = np.mean([r0.pose.large.centre_px, r0.pose.small.centre_px], axis=0)
    assert abs((u0 + u1) / 2 - mid[0]) <= 1 and abs((v0 + v1) / 2 - mid[1]) <= 1
    blank = np.full((480, 640), 40, np.uint8)
    areas = []
    for k in range(1, 8):
        r, s = track_frame(model, s, blank, k / 16, k)
        assert r.status == LOST and r.pose is None
        areas.append((r.roi[2] - r.roi[0]) * (r.roi[3] - r.roi[1]))
        if s.roi is None:
            break
    assert s.roi is None, "the window grew back to the full frame"
    assert all(b >= a for a, b in zip(areas, areas[1:], strict=False))
    assert 2 <= len(areas) <= 5


def test_the_plane_circle_centre_beats_the_image_ellipse_centre():
    """The image ellipse's centre is not the image of the circle's centre (perspective and
    distortion); the circle fitted on the target plane is. Far from the image centre the
    difference is several hundredths of a pixel."""
    from dozervision.synth.tracking import TrackingRenderer, make_scene, make_state

    cam = tracking_camera()
    scene = make_scene("corners", seed=5, camera=cam)
    renderer = TrackingRenderer(scene)
    model = TrackerModel.from_rig(cam, default_rig())
    plane_err, ellipse_err, shift = [], [], []
    for k, (x, y, hd) in enumerate([(-180, 40, 20), (1180, 40, 160), (-180, -700, -30),
                                    (1180, -700, -150), (-150, -330, 90), (1150, -330, -90)]):
        st = make_state(scene, k, x, y, hd, t_s=k / 16)
        img = renderer.render(st)
        blobs = find_blobs(img, (0, 0), model.finder)
        fits = [f for f in refine_targets(img, (0, 0), blobs, model.finder, keep_edges=True) if f]
        for f in fits:
            true_px = st.large_px if f.kind == "large" else st.small_px
            (eu, ev), _, _ = cv2.fitEllipse(f.edge_px.astype(np.float32))
            plane_err.append(math.dist(f.centre_px, true_px))
            ellipse_err.append(math.dist((eu, ev), true_px))
            shift.append(math.dist((eu, ev), f.centre_px))
    print(np.round(plane_err, 4), np.round(ellipse_err, 4), np.round(shift, 4))
    assert len(plane_err) >= 8
    assert np.median(plane_err) < 0.5 * np.median(ellipse_err), (plane_err, ellipse_err)
    assert max(shift) > 0.03
