"""Promises of the manual (docs/*.md) that no other test held the code to: the pose log's
errors naming file and line, the JSON-lines link log's infinities, the laser calibration file
being valid YAML, the height map's format and version checks, and the camera file's
``std_dev_intrinsics`` and ``floor_world_error_mm`` keys."""

from __future__ import annotations

import io
import json
import math
import zipfile

import cv2
import numpy as np
import pytest
import yaml

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.frame_log import FrameLog
from dozervision.tracking.poselog import read_pose_log

# the documented columns (docs/tracking.md); a log of these reads whatever columns follow them
HEADER = "t_s,frame,x_c_mm,y_c_mm,x_b_mm,y_b_mm,heading_deg,v_b_mm_s,x_a_mm,status"
GOOD_ROW = "0.000000,0,600.000,-250.000,742.000,-144.000,36.6701,,862.313,reacquired"


# --- docs/tracking.md: "a malformed file is a one-line error naming the file and line" ----------
@pytest.mark.parametrize(("bad_row", "needle"), [
    ("0.062500,1,600.1,-249.9,742.1,-144.1,36.67,1.6,862.4,flying", "unknown status 'flying'"),
    ("0.062500,1,600.1,abc,742.1,-144.1,36.67,1.6,862.4,tracked", "not a number"),
    ("0.062500,1,600.1", "expected"),
])
def test_a_malformed_pose_log_names_the_file_and_the_line(tmp_path, bad_row, needle):
    log = tmp_path / "poses.csv"
    log.write_text(HEADER + "\n" + GOOD_ROW + "\n" + bad_row + "\n" + GOOD_ROW + "\n")
    with pytest.raises(UserError) as exc:
        read_pose_log(log)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"{log}:3: ") and needle in msg, msg
    log.write_text(HEADER + "\n" + GOOD_ROW + "\n")
    (row,) = read_pose_log(log)
    assert row.frame == 0 and row.pose is not None and row.pose.x_c_mm == 600.0


# --- docs/serial-link.md: "NaN as null; infinities as "inf"/"-inf"" ------------------------------
def test_the_link_log_writes_nan_as_null_and_infinities_as_strings(tmp_path):
    path = tmp_path / "link.jsonl"
    log = FrameLog(path)
    pose = p.Pose(1, 0, 7, 1.0, 2.0, 3.0, 4.0, 5.0, math.inf, -math.inf, p.PoseStatus.TRACKED)
    log.frame("tx", pose, 3)
    log.close()
    (rec,) = [json.loads(line) for line in path.read_text().splitlines()]
    fields = rec["fields"]
    assert fields["v_b_mm_s"] == "inf" and fields["x_a_mm"] == "-inf"
    assert fields["z_c_mm"] is None and fields["status"] == "TRACKED"  # NaN: null; enum: name
    assert "Infinity" not in path.read_text() and "NaN" not in path.read_text()  # strict JSON


# --- docs/laser.md: "Laser calibration files (JSON, also valid YAML)" -----------------------------
def test_the_laser_calibration_file_is_valid_yaml(tmp_path):
    from dozervision.camera.files import load_camera
    from dozervision.laser.calibration import calibrate_laser
    from dozervision.laser.laser_files import load_laser_geometry, save_laser_calibration
    from dozervision.laser.plane import LaserGeometry
    from dozervision.synth.scan import scan_set

    floor = scan_set("floor", frames=60)
    cal = calibrate_laser([floor], load_camera(floor / "truth" / "scan_camera.yaml"),
                          LaserGeometry.from_rig())
    path = save_laser_calibration(cal, tmp_path / "laser.yaml")
    as_json = json.loads(path.read_text())
    assert yaml.safe_load(path.read_text()) == as_json
    assert as_json["format"] == "dozervision-laser-exact" and as_json["version"] == 1
    assert load_laser_geometry(path) == cal.geometry


# --- docs/laser.md: the height map's `format` and `version` -------------------------------------
def _npz_with(tmp_path, **override) -> str:
    from dozervision.laser.heightmap import HeightMap
    from dozervision.laser.heightmap_files import save_npz

    hm = HeightMap(np.zeros((3, 4)), np.arange(4.0), np.arange(3.0), np.ones((3, 4), np.int64),
                   np.zeros((3, 4), bool), 1.0, 0)
    path = save_npz(hm, tmp_path / "ok.npz")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(override)
    out = tmp_path / "edited.npz"
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    out.write_bytes(buf.getvalue())
    assert zipfile.is_zipfile(out)
    return str(out)


def test_a_height_map_of_another_format_or_a_newer_version_is_refused(tmp_path):
    from dozervision.laser.heightmap_files import VERSION, load_npz

    assert load_npz(_npz_with(tmp_path)).shape == (3, 4)
    with pytest.raises(UserError, match=r"edited\.npz: not a height map \(format 'other'\)"):
        load_npz(_npz_with(tmp_path, format=np.array("other")))
    with pytest.raises(UserError, match=rf"edited\.npz: height map format version {VERSION + 1} "
                                        "is newer"):
        load_npz(_npz_with(tmp_path, version=np.array(VERSION + 1)))


# --- docs/calibration.md: the camera file's std_dev_intrinsics and floor_world_error_mm ----------
def test_the_camera_file_holds_the_intrinsics_sd_and_the_floor_world_error(
        calibrated_tracking_camera, floor_dir):
    from dozervision.camera.files import load_camera
    from dozervision.synth.rigs import tracking_camera

    text = calibrated_tracking_camera.read_text()
    fs = cv2.FileStorage(str(calibrated_tracking_camera), cv2.FILE_STORAGE_READ)
    try:
        sd = fs.getNode("std_dev_intrinsics").mat()
        floor_err = fs.getNode("floor_world_error_mm").mat()
    finally:
        fs.release()
    # sd of fx fy cx cy k1 k2 p1 p2 k3 (order in a comment): a few tenths of a px for f and c
    assert "standard deviations of fx fy cx cy k1 k2 p1 p2 k3" in text
    assert sd.shape == (9, 1) and np.all(sd > 0) and np.all(sd[:4] < 2.0), sd.ravel()
    truth = tracking_camera()
    cam = load_camera(calibrated_tracking_camera)
    assert abs(cam.fx - truth.fx) < 4 * sd[0, 0] + 0.5  # the sd is of the right size
    assert floor_err.shape == (4, 1) and np.all(floor_err >= 0), floor_err.ravel()
    # mean |dX|, |dY| at the floor board's corners against their true world position
    truth_json = json.loads((floor_dir / "truth.json").read_text())
    world = np.array(truth_json["corners_world_mm"])
    back = cam.pixel_to_world(np.array(truth_json["corners_px"]), 0.0)
    assert floor_err[0, 0] < 0.5 and floor_err[2, 0] < 0.5
    assert np.abs(back - world)[:, :2].mean() < 0.5
