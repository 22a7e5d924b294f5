"""Target heights from the image (tracking/target_height.py) against exact geometry.

The truth here is the camera model itself: rims of discs at known heights and pitches are
projected into the image with ``CameraModel.world_to_pixel`` and back onto the fitting plane
with the tracker's own plane mapper, as the tracker sees them (lens distortion included).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dozervision.synth.rigs import tracking_camera
from dozervision.tracking import target_height as th
from dozervision.tracking.targets import PlaneMapper

H0 = 190.0  # the rig's target height: the plane the tracker fits its circles on
L = 177.0  # centre to blade


@pytest.fixture(scope="module")
def rig():
    cam = tracking_camera(with_floor_pose=True)
    mapper = PlaneMapper(cam, H0)
    model = th.HeightModel.create(cam.centre_world_mm, H0, H0, L, 80.0, 50.0, 92.0)
    return cam, mapper, model


def rim_seen(cam, mapper, centre, radius, heading_deg=0.0, pitch_deg=0.0, n=48):
    """The rim of a disc (world mm) on a plate pitched about the robot's lateral axis, as the
    tracker gets it: image pixels (the camera model), mapped back onto Z = H0."""
    hd, p = math.radians(heading_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(p) * math.cos(hd), math.cos(p) * math.sin(hd), math.sin(p)])
    lat = np.array([-math.sin(hd), math.cos(hd), 0.0])
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.asarray(centre) + radius * (np.cos(phi)[:, None] * fwd + np.sin(phi)[:, None] * lat)
    uv = cam.world_to_pixel(pts)
    xy = cam.pixel_to_world(uv, H0)[:, :2]
    return xy[:, 0] + 1j * xy[:, 1]


def robot(x_c, y_c, z_c, heading_deg, pitch_deg):
    """World centres of the large and small target of a rigid robot."""
    hd, p = math.radians(heading_deg), math.radians(pitch_deg)
    sep = L * math.cos(p)
    return ((x_c, y_c, z_c),
            (x_c + sep * math.cos(hd), y_c + sep * math.sin(hd), z_c + L * math.sin(p)))


@pytest.mark.parametrize("x, y", [(530, -330), (-100, 150), (1400, -900), (1200, 100)])
@pytest.mark.parametrize("z", [160.0, 190.0, 225.0])
def test_a_level_circle_maps_to_a_circle_whose_size_gives_its_height(rig, x, y, z):
    """The homothety about the camera centre: exact through the lens model."""
    cam, mapper, model = rig
    rim = th.measure_rim(rim_seen(cam, mapper, (x, y, z), 40.0))
    cz = float(cam.centre_world_mm[2])
    assert rim.radius_mm == pytest.approx(40.0 * (cz - H0) / (cz - z), rel=2e-6)
    assert abs(rim.harmonic) < 1e-4  # a circle, not an ellipse
    assert th.height_from_radius(rim.radius_mm, 40.0, cz, H0) == pytest.approx(z, abs=0.005)
    xy = th.centre_at_height((rim.centre.real, rim.centre.imag), cam.centre_world_mm, H0, z)
    assert math.dist(xy, (x, y)) < 1e-3
    # the plane mapping at the wrong height puts it this far off: ~8 mm at the view's edge
    # for 30 mm (the figure)
    if z == 225.0 and x == 1400:
        assert math.dist((rim.centre.real, rim.centre.imag), (x, y)) > 7.0


def test_effective_radius_is_the_inverse_and_calibration_takes_the_median(rig):
    cam, _, model = rig
    cz = float(cam.centre_world_mm[2])
    r = th.effective_radius(40.5, 215.0, cz, H0)
    assert th.height_from_radius(40.5, r, cz, H0) == pytest.approx(215.0)
    rng = np.random.default_rng(3)
    true_r = 39.96  # an effective radius 0.1 % small (blur), as the synthetic rig's
    radii = true_r + rng.normal(0, 0.01, 15)
    radii[4] = 41.0  # a bad frame does not move a median
    cal = th.calibrate(model, radii, np.full(15, 24.91))
    assert cal.large_radius_mm == pytest.approx(true_r, abs=0.01)
    assert cal.small_radius_mm == pytest.approx(24.91) and cal.frames == 15
    with pytest.raises(ValueError):
        th.calibrate(model, [], [])


@pytest.mark.parametrize("pitch", [-6.0, -2.0, 0.0, 3.0, 6.0])
@pytest.mark.parametrize("x_c, y_c, heading", [(1150, -150, 0.0), (100, -150, 0.0),
                                               (600, 100, 120.0), (1300, -850, -60.0)])
def test_solve_frame_recovers_height_pitch_and_centres_of_a_pitched_robot(
        rig, pitch, x_c, y_c, heading):
    cam, mapper, model = rig
    c_large, c_small = robot(x_c, y_c, 205.0, heading, pitch)
    large = th.measure_rim(rim_seen(cam, mapper, c_large, 40.0, heading, pitch))
    small = th.measure_rim(rim_seen(cam, mapper, c_small, 25.0, heading, pitch))
    cal = th.Calibration(40.0, 25.0, 0)
    d = small.centre - large.centre
    out = th.solve_frame(model, cal, large, small, math.degrees(math.atan2(d.imag, d.real)))
    # the first-order tilt model's own error: < 0.2 mm of height, < 0.03 deg, < 0.05 mm;
    # 930 mm off the axis, where the pitched rim on the plane is 2.5 % elongated, 0.35 mm of
    # height and the 0.2 mm that makes there
    far = math.dist(c_large[:2], cam.centre_world_mm[:2]) > 800.0
    tol, c_tol = (0.35, 0.2) if far else (0.2, 0.05)
    assert out.z_c_mm == pytest.approx(c_large[2], abs=tol)
    assert out.z_b_mm == pytest.approx(c_small[2], abs=tol)
    assert out.pitch_deg == pytest.approx(pitch, abs=0.03)
    assert math.dist(out.centre_c_mm, c_large[:2]) < c_tol
    assert math.dist(out.centre_b_mm, c_small[:2]) < c_tol


def test_the_tilt_biases_a_height_taken_from_the_size_alone(rig):
    """5 deg of pitch 600 mm off the axis: the mean radius alone reads the height >= 10 mm off
    (why solve_frame fits the rims' elongation too); on the axis only the plate's
    foreshortening remains, (C_z - z)(1 - cos(pitch)) / 2 = 4.1 mm."""
    cam, mapper, _ = rig
    cz = float(cam.centre_world_mm[2])
    foot = cam.centre_world_mm[:2]
    errors = {}
    for off in (620.0, 0.0):
        centre = (foot[0] + off, foot[1], 200.0)
        rim = th.measure_rim(rim_seen(cam, mapper, centre, 40.0, 0.0, 5.0))
        errors[off] = float(th.height_from_radius(rim.radius_mm, 40.0, cz, H0)) - 200.0
    assert errors[620.0] >= 10.0, errors
    fore = (cz - 200.0) * (1 - math.cos(math.radians(5.0))) / 2
    assert errors[0.0] == pytest.approx(-fore, abs=0.2), errors


def test_the_first_order_rim_model_against_the_exact_projection(rig):
    cam, _, model = rig
    cz = float(cam.centre_world_mm[2])
    for x, y, z, pitch, hd in ((1160, -150, 205, -6.0, 0.0), (600, -150, 210, 5.0, 30.0),
                               (1400, -900, 220, 6.0, -45.0)):
        level, tilted = th.tilt_effect(model, (x, y, z), 40.0, hd, pitch)
        d = (level.centre - complex(*cam.centre_world_mm[:2])) / (cz - H0)
        a0, h = th.rim_model(40.0, (cz - H0) / (cz - z), math.sin(math.radians(pitch)), d, hd)
        assert abs(a0 - tilted.radius_mm) < 0.003  # 0.15 mm of height
        assert abs(h - tilted.harmonic) < 0.006
        assert abs(tilted.harmonic) > 0.1  # what is modelled is large
        shift = abs(tilted.centre - level.centre)  # the tilted rim's centre shift
        assert shift == pytest.approx(40.0 ** 2 * math.sin(math.radians(abs(pitch))) / (cz - z),
                                      rel=0.1)


def test_pitch_from_heights_is_the_arcsine():
    assert th.pitch_from_heights(190.0, 190.0 + L * math.sin(math.radians(4.0)), L) == \
        pytest.approx(4.0)
    assert th.pitch_from_heights(0.0, 500.0, L) == 90.0  # clipped, never a math error


def test_the_filter_smooths_within_its_bounds_and_skips_outliers():
    limits = th.Limits(max_rate=20.0, max_accel=10.0)
    rng = np.random.default_rng(5)
    t = np.arange(160) / 16.0
    truth = np.where(t < 4, 190.0, 190.0 + 10.0 * (t - 4))  # a 10 mm/s climb from 4 s
    meas = truth + rng.normal(0, 1.0, len(t))
    meas[100] += 30.0  # one glint
    f = th.Track1D.start(meas[0], 1.0, t[0], limits)
    est = [f.value]
    for k in range(1, len(t)):
        f = f.step(meas[k], 1.0, t[k], limits)
        est.append(f.value)
        assert abs(f.rate) <= limits.max_rate
    err, raw = np.array(est) - truth, meas - truth
    assert abs(err[100]) < 3.0  # the outlier was skipped
    assert np.std(err[20:60]) < 0.6 * np.std(raw[20:60])  # standing: the noise cut
    assert abs(np.mean(err[110:160])) < 0.3  # climbing: no lag left
    # a real step (three outliers in a row) restarts the filter on it
    for k in range(3):
        f = f.step(400.0, 1.0, 10.0 + k / 16, limits)
    assert f.value == pytest.approx(400.0)


def test_update_calibrates_on_the_first_frames_then_measures(rig):
    cam, mapper, model = rig
    lg, sm = robot(400, -300, H0, 20.0, 0.0)
    rims = [th.measure_rim(rim_seen(cam, mapper, c, r, 20.0))
            for c, r in ((lg, 39.96), (sm, 24.91))]  # effective radii, not the nominal ones
    state = th.HeightState()
    for k in range(model.calibration_frames):
        out, state = th.update(model, state, rims[0], rims[1], 20.0, k / 16)
        assert out is None
    assert state.calibration.large_radius_mm == pytest.approx(39.96, abs=1e-4)
    lg, sm = robot(420, -300, H0 + 12.0, 20.0, 2.0)
    rims = [th.measure_rim(rim_seen(cam, mapper, c, r, 20.0, 2.0))
            for c, r in ((lg, 39.96), (sm, 24.91))]
    out, state = th.update(model, state, rims[0], rims[1], 20.0, 1.0)
    assert out.z_c_mm == pytest.approx(H0 + 12.0, abs=0.3)
    assert out.pitch_deg == pytest.approx(2.0, abs=0.05)
    assert state.z_track is not None
    after = th.lost(state)
    assert after.calibration == state.calibration and after.z_track is None


def test_the_circle_fit_measures_each_level_rim_as_measure_rims_does(rig):
    """The tracker takes a level target's rim from its circle fit's batch (TargetFit.rim):
    the same numbers as measure_rims (plain means) of the fit's rim points about its centre,
    and a plate raised 20 mm reads 20 mm higher from that radius (effective radius from the
    same plate at 190 mm)."""
    from dozervision.synth.plates import Plate, render_plates
    from dozervision.tracking.targets import Finder, TargetGeometry, find_blobs, refine_targets

    cam, mapper, model = rig
    finder = Finder.create(mapper, TargetGeometry(80.0, 50.0, H0))
    radius = {}
    for z in (H0, H0 + 20.0):
        img = render_plates(cam, [Plate(560.0, -300.0, z, 40.0, 220.0)], seed=7)
        fits = [f for f in refine_targets(img, (0, 0), find_blobs(img, (0, 0), finder), finder,
                                          keep_edges=True) if f]
        assert len(fits) == 1 and fits[0].tilt_deg == 0.0
        f = fits[0]
        ref = th.measure_rims(f.rim_plane[None, :],
                              np.array([complex(f.centre_mm[0], f.centre_mm[1])]),
                              weighted=False)[0]
        assert f.rim[0] == pytest.approx(ref.radius_mm, abs=1e-9)
        assert abs(f.rim[1] - ref.harmonic) < 1e-9
        radius[z] = f.rim[0]
    cz = model.camera_z_mm
    r_eff = th.effective_radius(radius[H0], H0, cz, H0)
    assert th.height_from_radius(radius[H0 + 20.0], r_eff, cz, H0) == pytest.approx(
        H0 + 20.0, abs=1.5)


def test_rim_shares_weigh_unevenly_spread_points_by_their_angle():
    """The profiles are evenly spread round the target's image, not round its rim on the plane:
    the means over the rim's angle (trapezoid weights) match the ellipse's own integral, where
    plain means of the points do not; an ellipse of semi-axes A (1 +- e) has the mean radius
    A (1 - 3 e^2 / 4) over its angle (the rim model's mean)."""
    big_a, e, tilt = 40.0, 0.03, 0.4
    # truth: the polar radius of the ellipse integrated densely over its angle
    theta = np.linspace(0.0, 2 * np.pi, 200_000, endpoint=False)
    a, b = big_a * (1 + e), big_a * (1 - e)
    polar = a * b / np.hypot(b * np.cos(theta - tilt), a * np.sin(theta - tilt))
    truth = polar.mean()
    assert truth == pytest.approx(big_a * (1 - th.ELLIPSE_MEAN * e * e), rel=2e-6)
    # 48 points bunched towards two sides, in order round the rim (either way round)
    t = np.linspace(0.0, 2 * np.pi, 48, endpoint=False)
    t = t + 0.1 * np.sin(2 * t)  # 1.5 : 1 in density (the tracker's: a few per cent)
    pts = 500 - 300j + np.exp(1j * tilt) * (a * np.cos(t - tilt) + 1j * b * np.sin(t - tilt))
    for row in (pts, pts[::-1]):
        w = th.rim_shares(np.exp(1j * np.angle(row - (500 - 300j)))[None, :])[0]
        assert w.sum() == pytest.approx(1.0) and np.all(w > 0)
        weighted = th.measure_rims(row[None, :], np.array([500 - 300j]))[0]
        plain = th.measure_rims(row[None, :], np.array([500 - 300j]), weighted=False)[0]
        assert weighted.radius_mm == pytest.approx(truth, abs=0.001)
        assert abs(plain.radius_mm - truth) > 0.01  # what the weights correct
        assert abs(weighted.harmonic) == pytest.approx(big_a * e, rel=0.02)


def test_the_rim_points_do_not_move_with_the_edges_sub_pixel_place(rig):
    """The heights' rim points (the centroid of each profile's fall, TargetFit.rim_plane)
    against the mid-level crossings the fit uses: one level plate drawn at 16 sub-pixel places
    (0.7 mm steps, a quarter of a pixel's footprint, in X and Y), no noise. The crossings'
    mean radius moves by 0.05 % (1 mm of height) with the place; the rim points' by < 0.02 %,
    and both are the plate's radius within the blur's 0.2 %."""
    from dozervision.synth.plates import Plate, render_plates
    from dozervision.tracking.targets import Finder, TargetGeometry, find_blobs, refine_targets

    cam, mapper, _ = rig
    finder = Finder.create(mapper, TargetGeometry(80.0, 50.0, H0))
    rim, crossing = [], []
    for k in range(16):
        plate = Plate(560.0 + (k % 4) * 0.7, -300.0 + (k // 4) * 0.7, H0, 40.0, 220.0)
        img = render_plates(cam, [plate], noise=0.0, seed=k)
        fits = [f for f in refine_targets(img, (0, 0), find_blobs(img, (0, 0), finder), finder,
                                          keep_edges=True) if f]
        assert len(fits) == 1
        f = fits[0]
        centre = np.array([complex(f.centre_mm[0], f.centre_mm[1])])
        rim.append(f.rim[0])
        crossing.append(th.measure_rims(f.edge_plane[None, :], centre, weighted=False)[0]
                        .radius_mm)
    spread_rim, spread_crossing = np.std(rim) / 40.0, np.std(crossing) / 40.0
    print(f"radius spread: rim points {spread_rim:.5%}, crossings {spread_crossing:.5%}")
    assert spread_rim < 2e-4 and spread_rim < 0.3 * spread_crossing
    assert np.mean(rim) == pytest.approx(40.0, rel=2e-3)
