"""Target detection on the synthetic plates (dozervision.synth.plates, exact truth): tilted
plates, a busy frame of hundreds of blobs, either polarity, automatic levels against a lamp,
a dark hole and a white pillar."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dozervision.config import default_rig
from dozervision.synth.plates import Patch, Plate, plate_centre_px, plate_normal, render_plates
from dozervision.synth.rigs import tracking_camera
from dozervision.tracking.targets import (
    Finder,
    PlaneMapper,
    TargetGeometry,
    agree_tilt,
    find_blobs,
    local_level,
    refine_targets,
    survey,
)
from dozervision.tracking.tracker import LOST, TrackerModel, TrackerState, track_frame

SEP = 177.0


@pytest.fixture(scope="module")
def cam():
    return tracking_camera()


@pytest.fixture(scope="module")
def finder(cam):
    return Finder.create(PlaneMapper(cam, 190.0), TargetGeometry(80.0, 50.0, 190.0))


def robot(x, y, heading_deg, tilt=0.0, azimuth=0.0, grey=220.0, sep=SEP):
    """The two plates of one robot body (same tilt), large at (x, y)."""
    h = math.radians(heading_deg)
    return [Plate(x, y, 190.0, 40.0, grey, tilt, azimuth),
            Plate(x + sep * math.cos(h), y + sep * math.sin(h), 190.0, 25.0, grey, tilt, azimuth)]


def measure(img, finder):
    fits = [f for f in refine_targets(img, (0, 0), find_blobs(img, (0, 0), finder), finder) if f]
    large = [f for f in fits if f.kind == "large"]
    small = [f for f in fits if f.kind == "small"]
    return large, small


# --- tilted plates --------------------------------------------------------------------------
TILTS = (0, 5, 10, 15, 20, 25, 30)
AZIMUTHS = (0, 75, 150, 225, 300)
PLACES = ((530, -330, 0), (300, -200, 60), (750, -450, 200), (420, -520, 120))


def test_tilted_plates_are_accepted_with_exact_centres(cam, finder):
    err, tilt_err, n = [], [], 0
    for tilt in TILTS:
        for az in AZIMUTHS:
            for k, (x, y, hd) in enumerate(PLACES):
                plates = robot(x, y, hd, tilt, az)
                img = render_plates(cam, plates, seed=100 * tilt + az + k)
                large, small = measure(img, finder)
                assert len(large) == 1 and len(small) == 1, (tilt, az, x, y)
                pair = agree_tilt(large[0], small[0])
                for fit, plate in zip(pair, plates, strict=True):
                    n += 1
                    err.append(math.dist(fit.centre_px, plate_centre_px(cam, plate)))
                    if tilt >= 10:
                        cos = float(np.dot(fit.normal, plate_normal(plate)))
                        tilt_err.append(math.degrees(math.acos(min(cos, 1.0))))
    err = np.array(err)
    print(f"{n} targets: centre error median {np.median(err):.4f} px, 95th "
          f"{np.percentile(err, 95):.4f}, max {err.max():.4f}; normal error median "
          f"{np.median(tilt_err):.2f} deg, max {max(tilt_err):.2f}")
    assert n == 2 * len(TILTS) * len(AZIMUTHS) * len(PLACES)
    assert np.percentile(err, 95) <= 0.025
    assert err.max() <= 0.03
    assert np.median(tilt_err) <= 1.0


def test_a_level_fit_matches_the_pair_on_its_outline_plate(cam, finder):
    """Plates tilted 5 deg right under the camera: the small one's fit is level (no ellipse
    shows in 25 mm), the large one's two mirrored plates are equally far from the vertical. The
    pair is matched on the plate the small one's outline allows, which picks the large one's
    true plate: its normal within 5 deg of the truth and its centre within 0.03 px (the
    mirrored plate's is 10 deg and 0.04 px off)."""
    for az in (150, 225):
        plates = robot(530, -330, 0, 5.0, az)
        large, small = measure(render_plates(cam, plates, seed=500 + az), finder)
        assert small[0].tilt_deg == 0.0 and small[0].normal == (0.0, 0.0, 1.0)
        assert small[0].cone_normal is not None and large[0].alternative is not None
        lg, sm = agree_tilt(large[0], small[0])
        assert sm is small[0]  # a level fit is returned as it is
        cos = float(np.dot(lg.normal, plate_normal(plates[0])))
        assert math.degrees(math.acos(min(cos, 1.0))) < 5.0, az
        assert math.dist(lg.centre_px, plate_centre_px(cam, plates[0])) <= 0.03, az


def test_the_horizontal_circle_alone_is_biased_on_a_tilted_plate(cam, finder):
    """What the tilt model buys: the circle on the horizontal plane of a plate tilted 25 deg
    fails the residual limit, or (its edge points mapped on the plate's plane) is off."""
    plates = robot(420, -520, 120, 25.0, 300.0)
    img = render_plates(cam, plates, seed=3)
    flat = Finder.create(finder.mapper, dataclasses.replace(finder.geometry, max_tilt_deg=0.0))
    assert measure(img, flat) == ([], [])
    large, small = measure(img, finder)
    lg, sm = agree_tilt(large[0], small[0])
    assert abs(lg.tilt_deg - 25.0) < 1.0 and abs(sm.tilt_deg - 25.0) < 1.5
    for fit, plate in ((lg, plates[0]), (sm, plates[1])):
        assert math.dist(fit.centre_px, plate_centre_px(cam, plate)) <= 0.03
        assert np.hypot(fit.centre_mm[0] - plate.x_mm, fit.centre_mm[1] - plate.y_mm) < 0.1


def test_a_level_plate_reports_no_tilt(cam, finder):
    large, small = measure(render_plates(cam, robot(600, -250, 30)), finder)
    assert large[0].tilt_deg == 0.0 and small[0].tilt_deg == 0.0
    assert large[0].normal == (0.0, 0.0, 1.0)


def test_the_tracker_follows_a_pitched_robot(cam):
    model = TrackerModel.from_rig(cam, default_rig())
    state = TrackerState()
    for k in range(4):
        plates = robot(450 + 4 * k, -330, 20.0, 18.0, 200.0)
        res, state = track_frame(model, state, render_plates(cam, plates, seed=k), k / 16, k)
        assert res.pose is not None, k
        for fit, plate in ((res.pose.large, plates[0]), (res.pose.small, plates[1])):
            assert math.dist(fit.centre_px, plate_centre_px(cam, plate)) <= 0.03
            assert abs(fit.tilt_deg - 18.0) < 1.5


# --- a busy frame ---------------------------------------------------------------------------
def pebbles(seed: int = 1) -> list[Plate]:
    """Bright discs of about the small target's size every 70 mm over the view (pebbles in
    the sun), a few mm off the grid."""
    rng = np.random.default_rng(seed)
    xs, ys = np.meshgrid(np.arange(-250, 1350, 70.0), np.arange(-950, 300, 70.0))
    xs, ys = xs.ravel() + rng.uniform(-4, 4, xs.size), ys.ravel() + rng.uniform(-4, 4, xs.size)
    rs = rng.choice([25.0, 23.0, 27.0, 20.0], xs.size)
    return [Plate(x, y, 190.0, r, 210.0) for x, y, r in zip(xs, ys, rs, strict=True)]


def test_a_frame_with_hundreds_of_blobs_is_a_frame_not_a_crash(cam, finder):
    img = render_plates(cam, pebbles(), seed=2)
    blobs = find_blobs(img, (0, 0), finder)
    assert len(blobs) > 64  # the old fixed table held 64
    fits = refine_targets(img, (0, 0), blobs, finder)
    assert len(fits) == len(blobs)
    model = TrackerModel.from_rig(cam, default_rig())
    res, _ = track_frame(model, TrackerState(), img, 0.0, 0)
    assert res.status in (LOST, "reacquired")
    assert len(res.candidates) > 64


# --- polarity -------------------------------------------------------------------------------
@pytest.mark.parametrize("polarity", ["bright", "dark"])
def test_either_polarity_from_the_rig(cam, polarity):
    rig = default_rig()
    rig = dataclasses.replace(rig, targets=dataclasses.replace(rig.targets, polarity=polarity))
    model = TrackerModel.from_rig(cam, rig)
    grey, background = (220.0, 40.0) if polarity == "bright" else (35.0, 200.0)
    plates = robot(500, -300, 40.0, grey=grey)
    img = render_plates(cam, plates, background=background)
    res, _ = track_frame(model, TrackerState(), img, 0.0, 0)
    assert res.pose is not None
    for fit, plate in ((res.pose.large, plates[0]), (res.pose.small, plates[1])):
        assert math.dist(fit.centre_px, plate_centre_px(cam, plate)) <= 0.03
        assert fit.level_in == pytest.approx(grey, abs=8)  # the image's own grey levels
        assert fit.level_out == pytest.approx(background, abs=8)
    # the other polarity sees no robot in the same frame
    other = "dark" if polarity == "bright" else "bright"
    rig2 = dataclasses.replace(rig, targets=dataclasses.replace(rig.targets, polarity=other))
    res2, _ = track_frame(TrackerModel.from_rig(cam, rig2), TrackerState(), img, 0.0, 0)
    assert res2.pose is None


def test_a_fixed_threshold_with_dark_targets(cam):
    rig = default_rig()
    rig = dataclasses.replace(
        rig, targets=dataclasses.replace(rig.targets, polarity="dark"),
        tracking_camera=dataclasses.replace(rig.tracking_camera, threshold=120))
    plates = robot(500, -300, -30.0, grey=35.0)
    img = render_plates(cam, plates, background=200.0)
    res, _ = track_frame(TrackerModel.from_rig(cam, rig), TrackerState(), img, 0.0, 0)
    assert res.pose is not None
    assert math.dist(res.pose.large.centre_px, plate_centre_px(cam, plates[0])) <= 0.03


# --- automatic levels against the rest of the frame ----------------------------------------
DISTRACTIONS = {  # each more than a level tile (3x3 tiles of ~2 target diameters) away
    "lamp": (Patch(1250.0, 100.0, 0.0, 120.0, 255.0),),
    "dark hole": (Patch(1300.0, -950.0, 0.0, 250.0, 230.0),  # a hole in a lit pile
                  Patch(1300.0, -950.0, 0.0, 130.0, 0.0)),
    "white pillar": (Patch(-150.0, -750.0, 190.0, 60.0, 250.0, half_width_mm=250.0),),
}


@pytest.mark.parametrize("name", list(DISTRACTIONS))
def test_levels_are_not_defeated_by_the_rest_of_the_frame(cam, finder, name):
    """Dim targets (contrast 50 on a background of 60) and, elsewhere, something of far more
    contrast: the old rule (40 % of the frame's largest contrast) lost the targets."""
    plates = robot(450, -330, 10.0, grey=110.0)
    img = render_plates(cam, plates, background=60.0, patches=DISTRACTIONS[name])
    large, small = measure(img, finder)
    assert len(large) == 1 and len(small) == 1, name
    assert math.dist(large[0].centre_px, plate_centre_px(cam, plates[0])) <= 0.03
    # the same frame under the old rule: the targets' tiles are ignored
    f = 1 << finder.halvings
    from dozervision.tracking.targets import halve

    small_img = halve(img, finder.halvings)
    tile = max(4, int(round(2 * finder.d_max_px / f)))
    old = local_level(small_img, tile, 40.0, 0.4)
    u, v = plate_centre_px(cam, plates[0])
    assert old[int(v / f), int(u / f)] == 255.0  # suppressed
    sizes = (0.6 * finder.d_min_px / f, 1.6 * finder.d_max_px / f + 2)
    assert local_level(small_img, tile, 40.0, 0.4, sizes)[int(v / f), int(u / f)] < 110.0


def test_level_keys_are_settable(cam, finder):
    """A minimum contrast above the targets' own: no candidates at all."""
    plates = robot(450, -330, 10.0, grey=130.0)
    img = render_plates(cam, plates, background=60.0)
    strict = Finder.create(finder.mapper, dataclasses.replace(
        finder.geometry, level_min_contrast=90.0))
    assert find_blobs(img, (0, 0), strict) == []
    assert len(find_blobs(img, (0, 0), finder)) == 2


def test_survey_explains_every_rejection(cam, finder):
    plates = robot(450, -330, 10.0) + [Plate(800, -100, 190, 31.0, 220)]  # 62 mm: no target
    img = render_plates(cam, plates, seed=4)
    found = survey(img, (0, 0), finder)
    reasons = sorted(c.reason for c in found)
    assert reasons == ["", "", "radius"], reasons
    wrong = [c for c in found if c.reason == "radius"][0]
    u, v = plate_centre_px(cam, plates[2])
    assert abs(wrong.ellipse.u_px - u) < 1 and abs(wrong.ellipse.v_px - v) < 1
