"""The tracker with the targets' heights measured, against the synthetic rig's truth.

The ``climb`` scene: the robot stands on the bare floor, then drives up onto a 30 mm pile, over
it and down (targets 0-35 mm up, pitch -6..+5 deg, known per frame), seen through the demo's
calibration of the tracking camera (calib/tracking_camera.yaml). And today's flat scene
(``path``), which the height measurement must not make worse. Then the pose log, the POSE
message and the command line with the heights.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pytest
from conftest import REPO, assert_one_line_error, run_cli

from dozervision.camera.files import load_camera
from dozervision.link import protocol
from dozervision.synth.evaluate import FALSE_POSE_MM, track_sequence
from dozervision.tracking.poselog import (
    COLUMNS,
    LEGACY_COLUMNS,
    PoseLogWriter,
    read_pose_log,
)
from dozervision.tracking.session import pose_message

CAMERA = REPO / "calib" / "tracking_camera.yaml"  # `make demo`'s calibration


@lru_cache(maxsize=4)
def tracked(name: str, fixed_height: bool):
    """(results, truth) of a whole cached synthetic scene, through the demo's calibration."""
    from dozervision.synth.tracking import tracking_set

    return track_sequence(tracking_set(name), load_camera(CAMERA), fixed_height=fixed_height)


def errors(results, truth):
    """Per-target world errors (mm), per measured frame height errors (z_c, z_b mm) and pitch
    errors (deg), and the false poses."""
    xy, z, pitch, false = [], [], [], 0
    for r, t in zip(results, truth, strict=True):
        p = r.pose
        if p is None:
            continue
        e = [math.hypot(p.x_c_mm - t.x_c_mm, p.y_c_mm - t.y_c_mm),
             math.hypot(p.x_b_mm - t.x_b_mm, p.y_b_mm - t.y_b_mm)]
        xy += e
        false += max(e) > FALSE_POSE_MM
        if p.height_status == "measured":
            z_c, z_b = (190.0, 190.0) if math.isnan(t.z_c_mm) else (t.z_c_mm, t.z_b_mm)
            z.append((p.z_c_mm - z_c, p.z_b_mm - z_b))
            pitch.append(p.pitch_deg - t.pitch_deg)
    return np.array(xy), np.abs(np.array(z)), np.abs(np.array(pitch)), false


def test_the_climb_scene_truth():
    from dozervision.synth.tracking import scenario

    _, states = scenario("climb")
    rise = np.array([s.z_c_mm - 190.0 for s in states])
    pitch = np.array([s.pitch_deg for s in states])
    assert rise.min() == 0.0 and 25.0 < rise.max() <= 30.0
    assert 4.0 < pitch.max() < 7.0 and -7.0 < pitch.min() < -4.0
    assert all(s.large_visible and s.small_visible for s in states)
    s = max(states, key=lambda s: s.pitch_deg)
    assert s.z_b_mm - s.z_c_mm == pytest.approx(177.0 * math.sin(math.radians(s.pitch_deg)))
    assert math.hypot(s.x_b_mm - s.x_c_mm, s.y_b_mm - s.y_c_mm) == pytest.approx(
        177.0 * math.cos(math.radians(s.pitch_deg)))


def test_on_the_climb_the_fixed_height_is_mm_off_and_the_measured_heights_correct_it():
    fixed, truth = tracked("climb", True)
    xy_fixed, _, _, false_fixed = errors(fixed, truth)
    # the figure: a target 30 mm up at the view's edge is ~8 mm off
    assert np.percentile(xy_fixed, 95) > 5.0 and false_fixed > 50
    results, _ = tracked("climb", False)
    xy, z, pitch, false = errors(results, truth)
    print(f"climb: world error fixed median {np.median(xy_fixed):.3f} p95 "
          f"{np.percentile(xy_fixed, 95):.3f} mm; measured median {np.median(xy):.3f} p95 "
          f"{np.percentile(xy, 95):.3f} mm; z_c median {np.median(z[:, 0]):.2f} p95 "
          f"{np.percentile(z[:, 0], 95):.2f}; z_b median {np.median(z[:, 1]):.2f} p95 "
          f"{np.percentile(z[:, 1], 95):.2f} mm; pitch p95 {np.percentile(pitch, 95):.3f} deg")
    assert all(r.pose is not None for r in results) and false == 0
    # the goal from the image alone: p95 <= 0.5 mm (measured 0.43)
    assert np.median(xy) <= 0.15 and np.percentile(xy, 95) <= 0.5
    assert np.percentile(xy, 95) < 0.1 * np.percentile(xy_fixed, 95)
    assert np.median(z) <= 0.6 and np.percentile(z, 95) <= 1.6
    assert np.percentile(pitch, 95) <= 0.35  # the rig's tilt sensor: 0.5 deg (A.5)


def test_the_first_posed_frames_calibrate_then_every_pose_is_measured():
    results, truth = tracked("climb", False)
    statuses = [r.pose.height_status for r in results]
    assert statuses[:15] == ["assumed"] * 15 and set(statuses[15:]) == {"measured"}
    assert all(r.pose.z_c_mm == 190.0 and r.pose.pitch_deg == 0.0 for r in results[:15])
    fixed, _ = tracked("climb", True)
    assert {r.pose.height_status for r in fixed} == {"assumed"}
    # --fixed-height is today's tracker: the plane's centres, untouched
    for a, b in zip(fixed[:15], results[:15], strict=True):
        assert (a.pose.x_c_mm, a.pose.y_b_mm) == (b.pose.x_c_mm, b.pose.y_b_mm)


def test_on_the_flat_scene_the_measured_heights_keep_the_tracker_figures():
    results, truth = tracked("path", False)
    xy, z, pitch, false = errors(results, truth)
    print(f"path: world error median {np.median(xy):.3f} p95 {np.percentile(xy, 95):.3f} mm; "
          f"heights p95 {np.percentile(z, 95):.2f} mm; pitch p95 "
          f"{np.percentile(pitch, 95):.3f} deg")
    assert false == 0 and all(r.pose is not None for r in results)
    assert np.median(xy) <= 0.2  # the tracker issue's figure
    assert np.percentile(z, 95) <= 1.5 and np.percentile(pitch, 95) <= 0.35


# --- the pose log, POSE and the command ----------------------------------------------------------
def test_the_pose_log_keeps_the_heights_and_reads_logs_without_them(tmp_path):
    results, _ = tracked("climb", False)
    log = tmp_path / "p.csv"
    with PoseLogWriter(log) as w:
        for r in results[:40]:
            w.write(r)
    back = read_pose_log(log)
    assert log.read_text().splitlines()[0] == ",".join(COLUMNS)
    for a, b in zip(results[:40], back, strict=True):
        assert b.pose.height_status == a.pose.height_status
        assert b.pose.z_b_mm == pytest.approx(a.pose.z_b_mm, abs=6e-4)
        assert b.pose.pitch_deg == pytest.approx(a.pose.pitch_deg, abs=6e-5)
    legacy = tmp_path / "old.csv"
    n = len(LEGACY_COLUMNS)
    legacy.write_text("\n".join(",".join(line.split(",")[:n])
                                for line in log.read_text().splitlines()) + "\n")
    old = read_pose_log(legacy)
    assert [r.pose.x_c_mm for r in old] == [r.pose.x_c_mm for r in back]
    assert {r.pose.height_status for r in old} == {"unknown"}
    assert all(math.isnan(r.pose.z_c_mm) for r in old)
    bad = tmp_path / "bad.csv"
    bad.write_text(log.read_text().replace(",measured", ",guessed", 1))
    from dozervision.errors import UserError

    with pytest.raises(UserError, match="height_status"):
        read_pose_log(bad)


def test_pose_carries_the_heights_with_their_status():
    results, _ = tracked("climb", False)
    fixed, _ = tracked("climb", True)
    r = results[150]
    msg = pose_message(r, 12.5)
    assert msg.height_status == protocol.HeightStatus.MEASURED
    assert (msg.z_c_mm, msg.z_b_mm, msg.pitch_deg) == (r.pose.z_c_mm, r.pose.z_b_mm,
                                                       r.pose.pitch_deg)
    assert pose_message(fixed[150], 12.5).height_status == protocol.HeightStatus.ASSUMED
    for m in (msg, pose_message(fixed[150], 12.5)):  # valid on the wire, and back
        back = protocol.decode(protocol.encode(m, 1), validate=True).msg
        assert back.height_status == m.height_status
        assert back.z_b_mm == pytest.approx(m.z_b_mm, abs=1e-4)


def test_track_command_logs_the_heights_and_fixed_height_assumes_them(tmp_path):
    from dozervision.synth.tracking import tracking_set

    source = str(tracking_set("climb"))
    logs = {}
    for name, extra in (("measured", []), ("fixed", ["--fixed-height"])):
        logs[name] = tmp_path / f"{name}.csv"
        proc = run_cli("track", "--source", source, "--camera", str(CAMERA), "--log",
                       str(logs[name]), "--max-frames", "30", "--quiet", *extra)
        assert proc.returncode == 0, proc.stderr
    measured = [r.pose.height_status for r in read_pose_log(logs["measured"])]
    assert measured[:15] == ["assumed"] * 15 and set(measured[15:]) == {"measured"}
    assert {r.pose.height_status for r in read_pose_log(logs["fixed"])} == {"assumed"}
    proc = run_cli("track", "--source", source, "--height-calibration-frames", "-1")
    assert_one_line_error(proc, "--height-calibration-frames", "-1")


# --- with a pre-pass height map ------------------------------------------------------------------
def climb_map(shift_mm: float = 0.0):
    """A pre-pass HeightMap of the climb's pile (2 mm cells over the robot's whole way),
    ``shift_mm`` along X from where the pile is when the robot drives over it."""
    from dozervision.laser.heightmap import HeightMap
    from dozervision.synth.tracking import climb_ground_mm

    x, y = np.arange(-199.0, 1600.0, 2.0), np.arange(-599.0, 200.0, 2.0)
    h = np.tile(climb_ground_mm(x - shift_mm), (len(y), 1))
    return HeightMap(h, x, y, np.ones(h.shape, np.int64), np.zeros(h.shape, bool), 2.0)


@lru_cache(maxsize=4)
def tracked_with_map(shift_mm: float):
    from dozervision.profile.variables import prepare
    from dozervision.synth.tracking import tracking_set

    return track_sequence(tracking_set("climb"), load_camera(CAMERA),
                          height_map=prepare(climb_map(shift_mm)))


def test_the_pre_pass_map_wins_over_smooth_material_it_still_describes():
    results, truth = tracked_with_map(0.0)
    xy, z, pitch, false = errors(results, truth)
    image, _ = tracked("climb", False)
    xy_image = errors(image, truth)[0]
    print(f"climb with the map: world error median {np.median(xy):.3f} p95 "
          f"{np.percentile(xy, 95):.3f} mm; heights p95 {np.percentile(z, 95):.2f} mm; pitch "
          f"p95 {np.percentile(pitch, 95):.3f} deg")
    assert false == 0
    assert np.percentile(xy, 95) <= 0.3  # the goal with the pre-pass map
    assert np.percentile(xy, 95) < 0.5 * np.percentile(xy_image, 95)
    assert np.percentile(z, 95) <= 1.0 and np.percentile(pitch, 95) <= 0.3


def test_the_image_wins_where_the_pile_has_moved_since_the_map():
    """The pile 150 mm further on than the map says (the blade pushed it): the map is out of
    date under the tracks, and the poses are no worse than from the image alone."""
    results, truth = tracked_with_map(150.0)
    xy = errors(results, truth)[0]
    image, _ = tracked("climb", False)
    xy_image = errors(image, truth)[0]
    assert np.percentile(xy, 95) <= np.percentile(xy_image, 95) + 0.05
    assert np.median(xy) <= 0.25


def test_fuse_weighs_agreeing_estimates_and_keeps_the_image_otherwise():
    from dozervision.tracking.target_height import fuse

    (z, sz), (p, sp) = fuse((200.0, 1.5, 201.0, 0.5), (2.0, 0.2, 2.1, 0.2))
    assert z == pytest.approx(200.9) and sz == pytest.approx(1 / math.sqrt(1 / 2.25 + 4))
    assert p == pytest.approx(2.05)
    kept = fuse((200.0, 1.5, 210.0, 0.5), (2.0, 0.2, 2.0, 0.2))  # heights disagree: both kept
    assert kept == [(200.0, 1.5), (2.0, 0.2)]
