"""Camera model: exact projections and their inverses; camera files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from dozervision.camera.files import (
    camera_from_json,
    camera_to_json,
    load_camera,
    save_camera,
    save_ros_camera_info,
)
from dozervision.camera.model import CameraModel, distort_normalized, undistort_normalized
from dozervision.errors import UserError
from dozervision.synth.rigs import tracking_camera

DISTORTIONS = {
    "table_a1": [-0.10, 0.67, -0.0020, -0.0010, -0.0047],
    "strong_barrel": [-0.42, 0.22, 0.001, -0.002, -0.05],
    "rational_prism": [-0.3, 0.1, 0.001, 0.002, 0.05, 0.01, 0.02, 0.03, 0.001, 0.002, 0.003,
                       0.004],
}


def grid(w: int, h: int, step: float = 0.5) -> np.ndarray:
    u, v = np.meshgrid(np.arange(-0.5, w, step), np.arange(-0.5, h, step))
    return np.stack([u, v], axis=-1)


@pytest.mark.parametrize("name", list(DISTORTIONS))
def test_distortion_matches_opencv_projectpoints(name):
    dist = np.array(DISTORTIONS[name])
    xy = np.random.default_rng(0).uniform(-0.45, 0.45, (500, 2))
    k = np.array([[800.0, 0, 320], [0, 790, 240], [0, 0, 1]])
    ref, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), k, dist)
    cam = CameraModel((640, 480), k, dist)
    assert np.abs(cam.normalized_to_pixel(xy) - ref.reshape(-1, 2)).max() < 1e-9


@pytest.mark.parametrize("name", list(DISTORTIONS))
def test_undistortion_inverts_distortion_over_whole_image(name):
    cam = CameraModel((640, 480), tracking_camera().camera_matrix, np.array(DISTORTIONS[name]))
    uv = grid(640, 480)
    back = cam.normalized_to_pixel(cam.pixel_to_normalized(uv))
    assert np.isfinite(back).all()
    assert np.abs(back - uv).max() < 1e-6


def test_round_trip_pixel_world_pixel_any_height():
    cam = tracking_camera()
    uv = grid(640, 480, 1.0)
    for z in (0.0, 190.0, -40.0, 1000.0):
        world = cam.pixel_to_world(uv, z)
        assert np.allclose(world[..., 2], z)
        assert np.abs(cam.world_to_pixel(world) - uv).max() < 1e-6


def test_pixel_to_world_agrees_with_thesis_equations_a10_a16():
    """A.10-A.16 written out literally (they need undistorted pixels) against the ray model."""
    cam = tracking_camera()
    r, t = cam.rotation, cam.translation_mm
    uv = grid(640, 480, 40.0).reshape(-1, 2)
    und = cam.undistort_points(uv)
    for z_world in (0.0, 190.0):
        xp = (und[:, 0] - cam.cx) / cam.fx  # A.10
        yp = (und[:, 1] - cam.cy) / cam.fy  # A.11
        z = (z_world + r[0, 2] * t[0] + r[1, 2] * t[1] + r[2, 2] * t[2]) / (
            r[0, 2] * xp + r[1, 2] * yp + r[2, 2])  # A.12
        x, y = xp * z, yp * z  # A.13, A.14
        big_x = r[0, 0] * (x - t[0]) + r[1, 0] * (y - t[1]) + r[2, 0] * (z - t[2])  # A.15
        big_y = r[0, 1] * (x - t[0]) + r[1, 1] * (y - t[1]) + r[2, 1] * (z - t[2])  # A.16
        ours = cam.pixel_to_world(uv, z_world)
        assert np.abs(ours[:, 0] - big_x).max() < 1e-6
        assert np.abs(ours[:, 1] - big_y).max() < 1e-6


def test_rays_pass_through_their_world_points():
    cam = tracking_camera()
    uv = grid(640, 480, 50.0).reshape(-1, 2)
    origin, d = cam.pixel_to_ray(uv)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1.0)
    p = cam.pixel_to_world(uv, 100.0)
    along = (p - origin) / np.linalg.norm(p - origin, axis=-1, keepdims=True)
    assert np.abs(along - d).max() < 1e-12
    assert (d[:, 2] < 0).all()  # an overhead camera looks down (-Z)


def test_undistort_points_matches_opencv_and_image_undistortion():
    cam = tracking_camera()
    uv = grid(640, 480, 20.0).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    k = np.asarray(cam.camera_matrix)
    ref = cv2.undistortPoints(uv, k, np.asarray(cam.dist_coeffs), None, None, k, crit)
    assert np.abs(cam.undistort_points(uv.reshape(-1, 2)) - ref.reshape(-1, 2)).max() < 1e-6
    img = np.zeros((480, 640), np.uint8)
    img[200:280:4, :] = 255
    assert cam.undistort_image(img).shape == img.shape
    with pytest.raises(UserError, match="calibrated for 640x480"):
        cam.undistort_image(np.zeros((240, 320), np.uint8))


def test_non_invertible_points_are_nan_not_wrong():
    # strong pincushion folds over beyond r ~ 0.6: far outside the image, no inverse exists
    dist = np.array([-0.9, 0.0, 0.0, 0.0, 0.0])
    far = np.array([[2.0, 2.0], [0.1, 0.1]])
    xy = undistort_normalized(far, dist)
    assert np.isnan(xy[0]).all()
    assert np.allclose(distort_normalized(xy[1:], dist), far[1:], atol=1e-12)


def test_pose_required_for_world_functions():
    cam = tracking_camera(with_floor_pose=False)
    with pytest.raises(UserError, match="calibrate-floor"):
        cam.pixel_to_world(np.array([10.0, 10.0]))


def test_opencv_yaml_round_trip(tmp_path):
    cam = tracking_camera()
    path = tmp_path / "cam.yaml"
    save_camera(cam, path)
    text = path.read_text()
    assert text.startswith("%YAML:1.0")
    for key in ("image_width", "image_height", "camera_matrix", "distortion_coefficients",
                "rotation_matrix", "translation_vector"):
        assert key in text
    back = load_camera(path, image_size=(640, 480))
    assert np.array_equal(back.camera_matrix, cam.camera_matrix)
    assert np.array_equal(back.dist_coeffs, cam.dist_coeffs)
    assert np.allclose(back.rotation, cam.rotation) and np.allclose(back.translation_mm,
                                                                     cam.translation_mm)


def test_reads_opencv_published_sample_file():
    from conftest import real_set

    cam = load_camera(real_set("opencv_left") / "reference_left_intrinsics.yml")
    assert cam.image_size == (640, 480)
    assert cam.fx == pytest.approx(535.9157, abs=1e-3)
    assert not cam.has_floor_pose


def test_ros_camera_info_round_trip(tmp_path):
    cam = tracking_camera()
    path = tmp_path / "camera_info.yaml"
    save_ros_camera_info(cam, path, name="tracking")
    import yaml

    doc = yaml.safe_load(path.read_text())
    assert doc["distortion_model"] == "plumb_bob"
    assert doc["projection_matrix"]["cols"] == 4
    back = load_camera(path)
    assert np.allclose(back.camera_matrix, cam.camera_matrix)
    assert np.allclose(back.dist_coeffs, cam.dist_coeffs)


BAD_FILES = {
    "missing_key": ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\n", "camera_matrix"),
    "not_yaml": ("\x00\x01 garbage {{{", "cam.yaml"),
    "bad_matrix": (
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 2\n   cols: 2\n   dt: d\n   data: [1., 0., 0., 1.]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
        "   data: [0., 0., 0., 0., 0.]\n", "camera_matrix"),
    "pose_half": (
        "%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 3\n   cols: 3\n   dt: d\n   data: [800., 0., 320., 0., 800., 240., 0., 0., 1.]\n"
        "distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
        "   data: [0., 0., 0., 0., 0.]\nrotation_matrix: !!opencv-matrix\n   rows: 3\n"
        "   cols: 3\n   dt: d\n   data: [1., 0., 0., 0., 1., 0., 0., 0., 1.]\n",
        "translation_vector"),
    "ros_missing": ("image_width: 640\nimage_height: 480\ndistortion_model: plumb_bob\n",
                    "camera_matrix"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_malformed_camera_files_are_one_line_errors(tmp_path, case):
    text, needle = BAD_FILES[case]
    path = tmp_path / "cam.yaml"
    path.write_text(text)
    with pytest.raises(UserError) as exc:
        load_camera(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and needle in msg


def test_camera_file_for_another_image_size(tmp_path):
    path = tmp_path / "cam.yaml"
    save_camera(tracking_camera(), path)
    with pytest.raises(UserError, match="1024x768 px but the camera was calibrated for 640x480"):
        load_camera(path, image_size=(1024, 768))
    with pytest.raises(UserError, match="not found"):
        load_camera(tmp_path / "nope.yaml")


def test_reads_files_written_by_opencvs_calibration_sample():
    from conftest import REPO

    cam = load_camera(REPO / "fixtures" / "opencv_sample_format.yml", image_size=(640, 480))
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (533.0, 533.1, 342.0, 234.0)
    assert cam.dist_coeffs[0] == -0.28 and cam.info.rms_px == 0.19
    assert cam.info.views_used == 12 and cam.info.pattern == (9, 6)


def test_camera_json_entry_round_trip_with_and_without_floor_pose():
    for cam in (tracking_camera(), tracking_camera(with_floor_pose=False)):
        entry = camera_to_json(cam)
        assert json.loads(json.dumps(entry)) == entry  # plain JSON values
        back = camera_from_json(entry)
        np.testing.assert_array_equal(back.camera_matrix, cam.camera_matrix)
        np.testing.assert_array_equal(back.dist_coeffs, cam.dist_coeffs)
        assert back.image_size == cam.image_size and back.has_floor_pose == cam.has_floor_pose
        if cam.has_floor_pose:
            np.testing.assert_array_equal(back.centre_world_mm, cam.centre_world_mm)
    assert "rotation" not in camera_to_json(tracking_camera(with_floor_pose=False))


@pytest.mark.parametrize("change, needle", [
    (lambda e: e.pop("dist_coeffs"), "no key 'dist_coeffs'"),
    (lambda e: e.update(dist_coeffs=[0.1, 0.2]), "malformed camera entry"),
    (lambda e: e.pop("translation_mm"), "malformed camera entry"),
])
def test_malformed_camera_json_entry_names_its_source(change, needle):
    entry = camera_to_json(tracking_camera())
    change(entry)
    with pytest.raises(UserError, match=needle) as info:
        camera_from_json(entry, "set/truth.json")
    assert str(info.value).startswith("set/truth.json: ")
