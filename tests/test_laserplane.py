"""The exact laser-plane model: plane of every microstep, the rig's nominal geometry, ray-plane."""

from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest

from dozervision.config import default_rig
from dozervision.errors import UserError
from dozervision.laser.plane import LaserGeometry, nominal_start_angle_deg, stripe_orientation


def _tilted() -> LaserGeometry:
    """A geometry with the axis off world Y in both directions, to catch axis-aligned shortcuts."""
    axis = (-math.sin(0.02), math.cos(0.02) * math.cos(0.01), math.sin(0.01))
    return LaserGeometry((-1140.0, -240.0, 1083.0), axis, 46.5, 360.0 / 6400.0)


@pytest.mark.parametrize("geom", [LaserGeometry.from_rig(), _tilted()])
def test_plane_contains_the_axis(geom: LaserGeometry) -> None:
    ms = np.arange(-10, 400, 7)
    n, d = geom.plane(ms)
    assert n.shape == (ms.size, 3) and d.shape == (ms.size,)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    a = np.array(geom.axis_dir)
    for s in (-800.0, 0.0, 350.0):
        p = geom.point + s * a
        np.testing.assert_allclose(n @ p - d, 0.0, atol=1e-9)
    np.testing.assert_allclose(n @ a, 0.0, atol=1e-12)


@pytest.mark.parametrize("geom", [LaserGeometry.from_rig(), _tilted()])
def test_consecutive_microsteps_differ_by_one_microstep_angle(geom: LaserGeometry) -> None:
    n, _ = geom.plane(np.arange(0, 335))
    ang = np.degrees(np.arccos(np.clip(np.sum(n[1:] * n[:-1], axis=1), -1, 1)))
    np.testing.assert_allclose(ang, 360.0 / 6400.0, rtol=1e-6)
    # and the angle grows with the microstep, towards +X for the nominal axis
    assert geom.floor_x(1, -250.0) > geom.floor_x(0, -250.0)


def test_plane_angle_convention() -> None:
    geom = LaserGeometry((0.0, 0.0, 1000.0), (0.0, 1.0, 0.0), 0.0)
    n, d = geom.plane(0)
    np.testing.assert_allclose(n, [1.0, 0.0, 0.0], atol=1e-15)  # vertical plane X = 0
    assert d == pytest.approx(0.0)
    g45 = LaserGeometry((0.0, 0.0, 1000.0), (0.0, 1.0, 0.0), 45.0)
    assert float(g45.floor_x(0, 123.0)) == pytest.approx(1000.0)  # tan 45 * h
    # polar: a point on the plane of angle theta has phi = theta and zero distance
    p = np.array([1000.0, 5.0, 0.0])
    r, phi = g45.polar(p)
    assert float(phi) == pytest.approx(math.pi / 4)
    assert float(r) == pytest.approx(1000.0 * math.sqrt(2))
    assert float(g45.signed_distance(p, 0)) == pytest.approx(0.0, abs=1e-9)
    assert float(g45.signed_distance(p + [1.0, 0, 0], 0)) > 0  # beyond the stripe: positive


def test_default_schedule_covers_the_task_space() -> None:
    rig = default_rig()
    geom = LaserGeometry.from_rig(rig)
    ms = np.array(rig.laser.frame_microsteps())
    assert ms.size == 275 and ms[-1] == 334
    for y in (0.0, -250.0, -500.0):
        x = geom.floor_x(ms, y)
        assert x[0] == pytest.approx(0.0, abs=1e-6)
        assert x[-1] == pytest.approx(1200.0, abs=1e-6)
        step = np.diff(x)
        assert np.all(step > 0)
        assert step.max() < 7.0  # A.6.2: < 7 mm per frame at the far end
        assert step[-1] == step.max()
        assert 1200.0 / 274 == pytest.approx(np.mean(step))  # 4.4 mm/frame on average
    assert geom.axis_point_mm[2] == pytest.approx(1080.0)
    assert geom.angle0_deg == pytest.approx(46.372, abs=1e-3)
    assert geom.axis_point_mm[0] == pytest.approx(-1080.0 * math.tan(math.radians(46.372)),
                                                  abs=0.1)


def _rig_with(**laser: str):
    """The packaged rig with some [laser] keys replaced (values as TOML strings)."""
    from dozervision.config import DEFAULT_RIG_PATH, parse_rig

    text = DEFAULT_RIG_PATH.read_text()
    for key, value in laser.items():
        text, n = re.subn(rf'(?m)^{key} = "[^"]*"', f'{key} = "{value}"', text)
        assert n == 1, key
    return parse_rig(text, "edited.toml")


@pytest.mark.parametrize(("keys", "axis_x", "angle"), [
    ({"axis_x": "-1000 mm", "start_angle": "40 deg", "start_stripe_x": "auto"}, -1000.0, 40.0),
    ({"axis_x": "-1000 mm", "start_stripe_x": "-93.7 mm"}, -1000.0,
     math.degrees(math.atan2(906.3, 1080.0))),
    ({"start_angle": "40 deg", "start_stripe_x": "-93.7 mm"},
     -93.7 - 1080.0 * math.tan(math.radians(40.0)), 40.0),
    ({"axis_x": "-1150 mm", "start_stripe_x": "auto"}, -1150.0, 46.37201110703012),
])
def test_from_rig_follows_what_the_rig_file_says(keys, axis_x, angle) -> None:
    """Two of axis X, the angle at microstep 0 and its floor stripe's X (a tape's figures),
    or a position alone with the angle whose sweep covers scanned_length."""
    geom = LaserGeometry.from_rig(_rig_with(**keys))
    assert geom.axis_point_mm[0] == pytest.approx(axis_x, abs=1e-9)
    assert geom.angle0_deg == pytest.approx(angle, abs=1e-9)
    assert geom.axis_point_mm[2] == 1080.0
    stripe = float(geom.floor_x(0.0, -250.0))
    assert stripe == pytest.approx(axis_x + 1080.0 * math.tan(math.radians(angle)), abs=1e-9)
    assert f"axis X {axis_x:.1f} mm" in geom.describe()


def test_from_rig_with_another_start_angle_and_axis_y() -> None:
    g50 = LaserGeometry.from_rig(default_rig(), start_angle_deg=50.0, axis_y_mm=-100.0)
    assert g50.angle0_deg == 50.0 and g50.axis_point_mm[1] == -100.0
    assert float(g50.floor_x(0.0, -100.0)) == pytest.approx(0.0, abs=1e-9)  # the rig's stripe


def test_nominal_start_angle() -> None:
    th = nominal_start_angle_deg(1080.0, 334 * 0.05625, 1200.0)
    sw = math.radians(334 * 0.05625)
    t = math.radians(th)
    assert 1080.0 * (math.tan(t + sw) - math.tan(t)) == pytest.approx(1200.0, abs=1e-6)


@pytest.mark.parametrize("geom", [LaserGeometry.from_rig(), _tilted()])
def test_ray_plane_returns_the_point_it_aims_at(geom: LaserGeometry) -> None:
    rng = np.random.default_rng(3)
    ms = rng.integers(0, 335, 200)
    # points on each microstep's plane: the axis point plus in-plane offsets
    b = geom.direction_in_plane(ms)
    a = np.array(geom.axis_dir)
    pts = geom.point + rng.uniform(1100, 2600, (200, 1)) * b + rng.uniform(-300, 300, (200, 1)) * a
    np.testing.assert_allclose(geom.signed_distance(pts, ms), 0.0, atol=1e-9)
    cam = np.array([600.0, -250.0, 2350.0])
    dirs = (pts - cam) * rng.uniform(0.2, 3.0, (200, 1))  # any length
    got = geom.ray_plane(cam, dirs, ms)
    np.testing.assert_allclose(got, pts, atol=1e-8)
    # per-ray origins broadcast too
    got2 = geom.ray_plane(np.broadcast_to(cam, pts.shape), dirs, ms)
    np.testing.assert_allclose(got2, pts, atol=1e-8)


def _closed_form(yaw_rad: float, tilt_rad: float, theta_deg: np.ndarray):
    """The laser planes built independently of :class:`LaserGeometry`: the nominal scanner
    (axis along world +Y, plane X = 0 at angle 0, normal +X) turned by ``theta`` about -Y
    (towards +X), then the whole scanner tilted about world X and yawed about world Z, each a
    ``cv2.Rodrigues`` rotation. Returns (axis, normals (k, 3), fan directions (k, 3))."""
    mount = (cv2.Rodrigues(np.array([0.0, 0.0, yaw_rad]))[0]
             @ cv2.Rodrigues(np.array([tilt_rad, 0.0, 0.0]))[0])
    normals, fans = [], []
    for th in np.radians(np.atleast_1d(theta_deg)):
        turn = cv2.Rodrigues(np.array([0.0, -th, 0.0]))[0]
        normals.append(mount @ turn @ [1.0, 0.0, 0.0])
        fans.append(mount @ turn @ [0.0, 0.0, -1.0])
    return mount @ [0.0, 1.0, 0.0], np.array(normals), np.array(fans)


@pytest.mark.parametrize(("yaw", "tilt"), [(0.0, 0.0), (0.02, 0.01), (-0.05, 0.03),
                                           (0.3, -0.08)])
def test_planes_of_a_yawed_and_tilted_axis_against_a_closed_form(yaw: float, tilt: float) -> None:
    """The plane of every microstep, its fan ray and the floor stripe against planes built
    with cv2.Rodrigues (not through the module's basis)."""
    point = np.array([-1140.0, -240.0, 1083.0])
    axis, _, _ = _closed_form(yaw, tilt, np.array([0.0]))
    geom = LaserGeometry(tuple(point), tuple(axis), 46.5, 360.0 / 6400.0)
    ms = np.arange(-20, 400, 11)
    _, n_want, fan_want = _closed_form(yaw, tilt, 46.5 + ms * 360.0 / 6400.0)
    n, d = geom.plane(ms)
    np.testing.assert_allclose(n, n_want, atol=1e-12)
    np.testing.assert_allclose(d, n_want @ point, atol=1e-9)
    np.testing.assert_allclose(geom.direction_in_plane(ms), fan_want, atol=1e-12)
    # a point r along the fan ray and s along the axis is on the plane; eps along n is at eps
    rng = np.random.default_rng(7)
    r, s_ax, eps = (rng.uniform(800, 2600, ms.size), rng.uniform(-400, 400, ms.size),
                    rng.uniform(-5, 5, ms.size))
    pts = point + r[:, None] * fan_want + s_ax[:, None] * axis + eps[:, None] * n_want
    np.testing.assert_allclose(geom.signed_distance(pts, ms), eps, atol=1e-9)
    # the floor stripe: where the fan ray from the apex (at s = 0 on the axis) meets Z = 0
    floor = point + (-point[2] / fan_want[:, 2])[:, None] * fan_want
    np.testing.assert_allclose(geom.floor_x(ms, floor[:, 1]), floor[:, 0], atol=1e-8)
    hit = geom.ray_plane(np.array([600.0, -250.0, 2350.0]), floor - [600.0, -250.0, 2350.0], ms)
    np.testing.assert_allclose(hit, floor, atol=1e-8)


def test_ray_plane_behind_or_parallel_is_nan() -> None:
    geom = LaserGeometry((0.0, 0.0, 1000.0), (0.0, 1.0, 0.0), 0.0)  # the plane X = 0
    o = np.array([100.0, 0.0, 500.0])
    out = geom.ray_plane(o, np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]]), 0)
    assert np.all(np.isnan(out[:2]))
    np.testing.assert_allclose(out[2], [0.0, 0.0, 500.0])


def test_json_round_trip_and_errors() -> None:
    geom = _tilted()
    back = LaserGeometry.from_json(geom.to_json())
    assert back == geom
    with pytest.raises(UserError, match="laser.json: laser geometry lacks angle0_deg"):
        LaserGeometry.from_json({"axis_point_mm": [0, 0, 1], "axis_dir": [0, 1, 0],
                                 "deg_per_microstep": 0.05}, "laser.json")
    with pytest.raises(UserError, match="bad laser geometry"):
        LaserGeometry.from_json({"axis_point_mm": [0, 0], "axis_dir": [0, 1, 0],
                                 "angle0_deg": 1.0, "deg_per_microstep": 0.05}, "x.json")
    with pytest.raises(ValueError, match="vertical"):
        LaserGeometry((0.0, 0.0, 1000.0), (0.0, 0.0, 1.0), 10.0)


def test_stripe_orientation_follows_the_camera_mounting() -> None:
    from dozervision.synth.rigs import floor_pose, scan_camera

    geom = LaserGeometry.from_rig()
    cam = scan_camera()
    assert stripe_orientation(geom, cam) == "rows"  # u along X: the stripe runs down the rows
    rot, t = floor_pose((600.0, -250.0, 2350.0), (0.0, 0.0), 90.0)  # turned a quarter
    turned = cam.with_floor_pose(rot, t)
    assert stripe_orientation(geom, turned, np.arange(0, 335)) == "columns"
