"""The synthetic tracking scenes: ground truth, anti-aliased targets, flags, distractors, sets."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from dozervision.camera.files import camera_from_json
from dozervision.camera.model import CameraModel
from dozervision.synth.render import Lighting, SensorModel
from dozervision.synth.rigs import floor_pose
from dozervision.synth.tracking import (
    Occluder,
    TrackingRenderer,
    TrackingScene,
    live_frames,
    make_scene,
    make_state,
    read_truth,
    scenario,
    tracking_set,
)


@pytest.fixture(scope="module")
def path_scene():
    return scenario("path")


@pytest.fixture(scope="module")
def path_renderer(path_scene):
    return TrackingRenderer(path_scene[0])


def test_truth_pixels_are_projections_of_the_circle_centres(path_scene):
    scene, states = path_scene
    h = scene.target_height_mm
    for st in states[::37]:
        th = math.radians(st.heading_deg)
        xb = st.x_c_mm + scene.centre_to_blade_mm * math.cos(th)
        yb = st.y_c_mm + scene.centre_to_blade_mm * math.sin(th)
        assert (st.x_b_mm, st.y_b_mm) == pytest.approx((xb, yb), abs=1e-9)
        np.testing.assert_allclose(
            st.large_px, scene.camera.world_to_pixel(np.array([st.x_c_mm, st.y_c_mm, h])),
            atol=1e-9)
        np.testing.assert_allclose(
            st.small_px, scene.camera.world_to_pixel(np.array([xb, yb, h])), atol=1e-9)
        # and back: the pixel's ray meets the target plane at the world point
        np.testing.assert_allclose(
            scene.camera.pixel_to_world(np.array(st.small_px), h)[:2], [xb, yb], atol=1e-6)


def test_path_stays_in_view_under_the_speed_limit(path_scene):
    scene, states = path_scene
    xy = np.array([[s.x_c_mm, s.y_c_mm] for s in states])
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) * scene.fps
    assert speed.max() <= 92.0 + 1e-6 and speed.max() > 85.0
    assert np.ptp(xy[:, 0]) > 800 and np.ptp(xy[:, 1]) > 300
    headings = np.array([s.heading_deg for s in states])
    assert np.ptp(headings) > 300  # every direction
    assert all(s.large_visible and s.small_visible and s.occluded == "" for s in states)


def _ideal_camera() -> CameraModel:
    """No distortion, image plane parallel to the floor: a disc images as an exact circle."""
    k = np.array([[817.6, 0.0, 323.4], [0.0, 816.2, 236.9], [0.0, 0.0, 1.0]])
    rot, t = floor_pose((530.0, -330.0, 2373.0), (0.0, 0.0), 0.0)
    return CameraModel((640, 480), k, np.zeros(5), rot, t)


def test_anti_aliased_target_centroid_is_the_true_centre():
    scene = make_scene("ideal", camera=_ideal_camera(), lighting=Lighting(falloff_mm=math.inf),
                       sensor=SensorModel(0.0, 0.0, 0.0))
    renderer = TrackingRenderer(scene)
    rng = np.random.default_rng(3)
    vv, uu = np.mgrid[0:480, 0:640]
    errors = []
    for i in range(6):
        st = make_state(scene, i, rng.uniform(100, 1000), rng.uniform(-450, -50),
                        rng.uniform(-180, 180))
        img = renderer.ideal(st)
        for (u, v), r_mm in ((st.large_px, scene.large_radius_mm),
                             (st.small_px, scene.small_radius_mm)):
            r_px = r_mm * scene.camera.fx / (2373.0 - scene.target_height_mm)
            window = (uu - u) ** 2 + (vv - v) ** 2 <= (r_px + 3.0) ** 2  # inside the plate
            wgt = np.clip(img - scene.robot.plate_grey, 0, None) * window
            # the disc's area comes out right too (coverage, not a hard inside test)
            area = wgt.sum() / (scene.robot.target_grey - scene.robot.plate_grey)
            assert area == pytest.approx(math.pi * r_px**2, rel=2e-3)
            errors.append(((wgt * uu).sum() / wgt.sum() - u, (wgt * vv).sum() / wgt.sum() - v))
    assert np.abs(errors).max() < 0.005


def test_visible_flags_off_image_and_occluded(path_scene):
    scene = path_scene[0]
    off = make_state(scene, 0, -280.0, -300.0, 0.0)  # large target beyond the left edge
    assert not off.large_visible and off.small_visible
    assert off.large_px[0] < 0
    edge = make_state(scene, 0, -150.0, -300.0, 0.0)  # centre just inside, edge outside
    assert 0 < edge.large_px[0] < 20 and not edge.large_visible
    st = make_state(scene, 0, 600.0, -250.0, 0.0)
    assert st.large_visible and st.small_visible and st.occluded == ""
    # a board at 600 mm whose shadow on the target plane covers only the small target
    c = scene.camera.centre_world_mm
    k = (c[2] - 600.0) / (c[2] - scene.target_height_mm)
    sx, sy = st.x_b_mm + 40.0, st.y_b_mm
    occ = Occluder(c[0] + (sx - c[0]) * k, c[1] + (sy - c[1]) * k, 600.0, 80 * k, 60 * k, 0.0)
    st = make_state(scene, 0, 600.0, -250.0, 0.0, occluder=occ)
    assert st.large_visible and not st.small_visible
    assert st.small_occluded == 1.0 and st.large_occluded == 0.0 and st.occluded == "partial"


def test_frames_are_deterministic_per_seed_and_frame(path_scene, path_renderer):
    states = path_scene[1]
    a = path_renderer.render(states[10])
    assert a.dtype == np.uint8 and a.shape == (480, 640)
    np.testing.assert_array_equal(a, path_renderer.render(states[10]))
    b = path_renderer.render(replace(states[10], frame=11))
    diff = a.astype(int) - b
    assert 1.5 < diff.std() < 4.0  # same picture, fresh noise (sd 2 per frame)


def test_target_grey_levels_and_dark_plate(path_scene, path_renderer):
    st = path_scene[1][100]
    img = path_renderer.ideal(st)
    u, v = (int(round(x)) for x in st.large_px)
    assert 180 < img[v, u] < 235
    r_px = 40.0 * 817.0 / (2373.0 - 190.0)
    th = math.radians(st.heading_deg)
    # on the plate, just outside the target, on the side away from the small target
    pu, pv = st.large_px[0] - (r_px + 3) * math.cos(th), st.large_px[1] + (r_px + 3) * math.sin(th)
    assert img[int(round(pv)), int(round(pu))] < 50


@pytest.fixture(scope="module")
def distractor_scene():
    scene, states = scenario("distractors")
    return scene, states, TrackingRenderer(scene)


def test_distractors_where_declared(distractor_scene):
    scene, states, renderer = distractor_scene
    cam = scene.camera
    bg = renderer.background
    assert len(scene.rings) == 1 and len(scene.discs) == 1 and scene.pebbles and scene.cables
    ring = scene.rings[0]
    mid = (ring.outer_mm + ring.inner_mm) / 2
    on_ring = cam.world_to_pixel(np.array(
        [[ring.x_mm + mid * math.cos(a), ring.y_mm + mid * math.sin(a), 0.0]
         for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]))
    hole = cam.world_to_pixel(np.array([ring.x_mm, ring.y_mm, 0.0]))
    ring_grey = [bg[int(round(v)), int(round(u))] for u, v in on_ring]
    assert min(ring_grey) > 150
    assert bg[int(round(hole[1])), int(round(hole[0]))] < 150
    # the ring images as big as the large target does at its height
    outer_px = cam.world_to_pixel(np.array([ring.x_mm + ring.outer_mm, ring.y_mm, 0.0]))
    st = make_state(scene, 0, ring.x_mm, ring.y_mm, 0.0)
    large_edge = cam.world_to_pixel(
        np.array([ring.x_mm + scene.large_radius_mm, ring.y_mm, scene.target_height_mm]))
    assert outer_px[0] - hole[0] == pytest.approx(large_edge[0] - st.large_px[0], rel=0.02)
    d = scene.discs[0]
    dp = cam.world_to_pixel(np.array([d.x_mm, d.y_mm, 0.0]))
    assert bg[int(round(dp[1])), int(round(dp[0]))] > 150
    for p in scene.pebbles:
        pp = cam.world_to_pixel(np.array([p.x_mm, p.y_mm, 0.0]))
        lit = scene.lighting.factor(np.array(p.x_mm), np.array(p.y_mm))
        assert bg[int(round(pp[1])), int(round(pp[0]))] > 0.85 * p.grey * lit
    # the clean floor has none of these: no bright ring there
    clean = TrackingRenderer(scenario("path")[0]).background
    assert max(clean[int(round(v)), int(round(u))] for u, v in on_ring) < 175


def test_occlusion_frames(distractor_scene):
    scene, states, renderer = distractor_scene
    kinds = [s.occluded for s in states]
    assert kinds.count("full") == 8 and kinds.count("partial") == 4
    for s in states:
        if s.occluded == "full":
            assert not s.large_visible and not s.small_visible
        if s.occluded == "partial":
            assert 0.4 < max(s.large_occluded, s.small_occluded) <= 1.0
            assert not (s.large_visible and s.small_visible)
    full = next(s for s in states if s.occluded == "full")
    img = renderer.ideal(full)
    u, v = (int(round(x)) for x in full.large_px)
    assert img[v, u] < 50  # the board is dark and in front of the target


def test_robot_body_hides_the_floor(distractor_scene):
    scene, states, renderer = distractor_scene
    # put the robot over the spare floor disc: its bright disc must vanish
    d = scene.discs[0]
    st = make_state(scene, 0, d.x_mm - 60.0, d.y_mm, 90.0)  # disc under the body's side
    img = renderer.ideal(st)
    dp = scene.camera.world_to_pixel(np.array([d.x_mm, d.y_mm, 0.0]))
    assert renderer.background[int(round(dp[1])), int(round(dp[0]))] > 150
    assert img[int(round(dp[1])), int(round(dp[0]))] < 60


def test_scenarios_leave_moves_still():
    scene, states = scenario("leave")
    lv = [s.large_visible for s in states]
    assert lv[0] and lv[-1] and not all(lv)
    assert any(not s.large_visible and not s.small_visible for s in states)
    _, moves = scenario("moves")
    labels = {s.label for s in moves}
    assert "A3-01a" in labels and "A3-01b" in labels and any(x.startswith("R-") for x in labels)
    assert all(s.large_visible and s.small_visible for s in moves)
    a = next(s for s in moves if s.label == "A3-01a")
    b = next(s for s in moves if s.label == "A3-01b")
    assert (a.x_c_mm, a.y_c_mm, b.x_c_mm, b.y_c_mm) == (230.0, -66.0, 786.0, -66.0)
    _, still = scenario("still", n_frames=40)
    assert len(still) == 40 and len({(s.x_c_mm, s.heading_deg) for s in still}) == 1
    with pytest.raises(ValueError):
        scenario("nope")


def test_tracking_set_round_trips(tmp_path, monkeypatch, path_scene, path_renderer):
    monkeypatch.setenv("DOZERVISION_CACHE", str(tmp_path))
    out = tracking_set("path", n_frames=4)
    assert out.parent == tmp_path and (out / "truth.json").exists()
    truth = read_truth(out)
    assert truth == path_scene[1][:4]
    img = cv2.imread(str(out / "frame_00003.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(img, path_renderer.render(truth[3]))
    assert tracking_set("path", n_frames=4) == out  # cached
    meta = json.loads((out / "truth.json").read_text())
    assert meta["n_frames"] == 4 and meta["files"][3] == "frame_00003.png"
    again = TrackingScene.from_json(meta["scene"])
    assert again.to_json() == path_scene[0].to_json()
    assert camera_from_json(meta["camera"]).has_floor_pose


def test_live_frames_match_the_renderer_and_keep_counting(path_renderer):
    frames = live_frames("still", loop=True)
    scene, states = scenario("still")
    first = [next(frames) for _ in range(2)]
    assert first[0][0] == states[0]
    np.testing.assert_array_equal(first[1][1], path_renderer.render(states[1]))
    for _ in range(len(states) - 1):
        st, _img = next(frames)
    assert st.frame == len(states) and st.x_c_mm == states[0].x_c_mm  # looped, still counting
