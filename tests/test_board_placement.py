"""One world frame: the floor board placement recorded by `calibrate-floor --placement` in the
camera file, carried in a height map file, and `track --heightmap` warning in one line when the
map's placement is not the tracking camera's. Older files without it still load."""

from __future__ import annotations

import json

import numpy as np
from conftest import run_cli

from dozervision.camera.files import (
    BoardPlacement,
    load_camera,
    placement_warning,
    read_placement,
    save_camera,
)
from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import load_npz, load_placement, save_npz


def test_calibrate_floor_records_the_placement(tmp_path, calib_set, floor_dir):
    cam = tmp_path / "camera.yaml"
    assert run_cli("calibrate", "--pattern", "9x6", "--square", "30", "-o", str(cam),
                   str(calib_set / "view_*.png")).returncode == 0
    floor = json.loads((floor_dir / "truth.json").read_text())
    images = [str(floor_dir / f) for f in floor["files"]]
    named, plain = tmp_path / "named.yaml", tmp_path / "plain.yaml"
    p = run_cli("calibrate-floor", "--camera", str(cam), "--pattern", "7x5", "--square", "150",
                "--placement", "lab-east", "-o", str(named), *images)
    assert p.returncode == 0, p.stderr
    assert read_placement(named) == BoardPlacement("lab-east", (7, 5), 150.0)
    assert load_camera(named).has_floor_pose
    p = run_cli("calibrate-floor", "--camera", str(cam), "--pattern", "7x5", "--square", "150",
                "-o", str(plain), *images)
    assert p.returncode == 0, p.stderr
    assert read_placement(plain) == BoardPlacement("unnamed", (7, 5), 150.0)
    assert read_placement(cam) is None  # intrinsics only: no floor pose, no placement


def flat_map(path, placement=None):
    x = (np.arange(600) + 0.5) * 2.0
    y = -500 + (np.arange(250) + 0.5) * 2.0
    h = np.full((250, 600), 5.0)
    save_npz(HeightMap(h, x, y, np.ones(h.shape, int), np.zeros(h.shape, bool), 2.0), path,
             placement)
    return path


def test_height_map_files_carry_it_and_old_files_load(tmp_path):
    here = BoardPlacement("lab-east", (7, 5), 150.0)
    with_it, without = flat_map(tmp_path / "a.npz", here), flat_map(tmp_path / "b.npz")
    assert load_placement(with_it) == here and load_placement(without) is None
    assert load_npz(with_it).shape == load_npz(without).shape == (250, 600)
    other = BoardPlacement("lab-west", (7, 5), 150.0)
    line = placement_warning(here, "a.npz", other, "cam.yaml")
    assert line is not None and "\n" not in line and "'lab-east'" in line and "'lab-west'" in line
    assert placement_warning(here, "a", BoardPlacement("lab-east", (7, 5), 150.0), "b") is None
    assert placement_warning(here, "a", BoardPlacement("lab-east", (9, 6), 30.0), "b")
    assert placement_warning(None, "a", other, "b") is None  # an old file: nothing to compare


def test_track_heightmap_warns_when_the_placements_differ(tmp_path):
    from dozervision.synth.rigs import tracking_camera

    cam = tmp_path / "tracking.yaml"
    save_camera(tracking_camera(True), cam, BoardPlacement("lab-east", (7, 5), 150.0))
    runs = {}
    for name, placement in (("same", BoardPlacement("lab-east", (7, 5), 150.0)),
                            ("other", BoardPlacement("lab-west", (7, 5), 150.0)),
                            ("old", None)):
        pre = flat_map(tmp_path / f"{name}.npz", placement)
        runs[name] = run_cli("track", "--source", "synth", "--max-frames", "3", "--camera",
                             str(cam), "--heightmap", str(pre), "--quiet")
        assert runs[name].returncode == 0, runs[name].stderr
    warned = [ln for ln in runs["other"].stderr.splitlines() if "placement" in ln]
    assert len(warned) == 1 and "'lab-west'" in warned[0] and "'lab-east'" in warned[0]
    assert "placement" not in runs["same"].stderr and "placement" not in runs["old"].stderr


def test_pose_log_records_the_placement_and_aux_warns_when_a_map_differs(tmp_path):
    """`track --log` writes the tracking camera's placement before the header; `aux` keeps it
    in aux.csv and warns, one line per map, when a map's placement is another."""
    from dozervision.synth.rigs import tracking_camera
    from dozervision.tracking.poselog import (
        COLUMNS,
        log_placement,
        read_pose_log,
        read_pose_log_meta,
    )

    east = BoardPlacement("lab-east", (7, 5), 150.0)
    cam = tmp_path / "tracking.yaml"
    save_camera(tracking_camera(True), cam, east)
    log = tmp_path / "poses.csv"
    p = run_cli("track", "--source", "synth", "--max-frames", "5", "--camera", str(cam),
                "--log", str(log), "--quiet")
    assert p.returncode == 0, p.stderr
    first, header = log.read_text().splitlines()[:2]
    assert first.startswith("# floor_placement: ") and header.split(",") == list(COLUMNS)
    assert log_placement(read_pose_log_meta(log)) == east
    assert len(read_pose_log(log)) == 5
    same = flat_map(tmp_path / "same.npz", east)
    other = flat_map(tmp_path / "other.npz", BoardPlacement("lab-east", (9, 6), 30.0))
    runs = {}
    for name, post in (("same", same), ("other", other)):
        out = tmp_path / f"aux_{name}.csv"
        runs[name] = run_cli("aux", "--heightmap", str(same), "--post", str(post), "--poses",
                             str(log), "-o", str(out))
        assert runs[name].returncode == 0, runs[name].stderr
        assert log_placement(read_pose_log_meta(out)) == east  # carried into aux.csv
        assert len(read_pose_log(out)) == 5
    assert "placement" not in runs["same"].stderr
    warned = [ln for ln in runs["other"].stderr.splitlines() if "placement" in ln]
    assert len(warned) == 1 and str(other) in warned[0] and "9x6" in warned[0]


def test_pose_log_metadata_lines_read_back_and_bad_ones_are_one_line(tmp_path):
    import pytest

    from dozervision.errors import UserError
    from dozervision.tracking.poselog import PoseLogWriter, read_pose_log, read_pose_log_meta
    from dozervision.tracking.tracker import LOST, FrameResult

    log = tmp_path / "p.csv"
    settings = {"exposure_us": 2000.0, "gain_db": None, "white_balance_k": 4500.0}
    with PoseLogWriter(log, meta={"camera_settings": settings, "floor_placement": None}) as w:
        w.write(FrameResult(0.0, 0, LOST, None))
    assert read_pose_log_meta(log) == {"camera_settings": settings}
    assert [r.status for r in read_pose_log(log)] == [LOST]
    lines = log.read_text().splitlines()
    foreign = tmp_path / "foreign.csv"  # a comment of another tool is skipped, not read
    foreign.write_text("\n".join(["# exported by a spreadsheet", *lines, "0.1,1,bad"]) + "\n")
    with pytest.raises(UserError, match=r"foreign\.csv:5: expected"):  # line numbers count it
        read_pose_log(foreign)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(["# floor_placement: {not json", *lines[1:]]) + "\n")
    with pytest.raises(UserError, match=r"bad\.csv:1: the floor_placement line is not JSON"):
        read_pose_log(bad)


def test_track_camera_settings_are_refused_for_a_recording(tmp_path):
    p = run_cli("track", "--source", "synth", "--max-frames", "2", "--exposure", "2000")
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "--exposure" in p.stderr and "camera" in p.stderr
