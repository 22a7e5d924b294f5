"""`dozervision track --heightmap`: a PROFILE for every POSE over a real pseudo-terminal to the
PC1 emulator, and the profile columns in the pose log."""

from __future__ import annotations

import contextlib
import csv
import json
from pathlib import Path

import numpy as np
from conftest import run_cli
from test_sim_pc1 import Sim

from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import save_npz
from dozervision.link.protocol import ProfileValid
from dozervision.tracking.poselog import COLUMNS, OPTIONAL_COLUMNS, read_pose_log_columns

ALL_KNOWN = 0x7F


def write_map(path: Path, height_mm: float) -> Path:
    x = (np.arange(600) + 0.5) * 2.0
    y = -500 + (np.arange(250) + 0.5) * 2.0
    h = np.full((250, 600), height_mm)
    save_npz(HeightMap(h, x, y, np.ones(h.shape, int), np.zeros(h.shape, bool), 2.0), path)
    return path


def test_every_pose_is_followed_by_its_profile(tmp_path):
    sim = Sim(tmp_path, "--quiet")
    try:
        log, link_log = tmp_path / "poses.csv", tmp_path / "link.jsonl"
        proc = run_cli("track", "--source", "synth", "--max-frames", "24", "--serial",
                       str(sim.link), "--serial-log", str(link_log), "--log", str(log),
                       "--heightmap", str(write_map(tmp_path / "pre.npz", 12.5)))
        assert proc.returncode == 0, proc.stderr
        sim.stop()
        summary = sim.finish()
    finally:
        if sim.proc.poll() is None:
            with contextlib.suppress(Exception):
                sim.proc.kill()
                sim.proc.wait(10)
    assert summary["rx"]["frames"]["PROFILE"] == summary["rx"]["frames"]["POSE"] == 24
    assert summary["rx"]["crc_errors"] == 0 and summary["rx"]["invalid_fields"] == 0
    sent = [json.loads(line) for line in link_log.read_text().splitlines()]
    poses = {m["fields"]["frame"]: m["fields"] for m in sent
             if m.get("dir") == "tx" and m.get("msg") == "POSE"}
    profiles = {m["fields"]["frame"]: m["fields"] for m in sent
                if m.get("dir") == "tx" and m.get("msg") == "PROFILE"}
    assert sorted(profiles) == sorted(poses) == list(range(24))
    for frame, prof in profiles.items():
        assert prof["capture_time_us"] == poses[frame]["capture_time_us"]
        assert prof["valid_mask"] == ALL_KNOWN  # the synthetic robot stays on the map
        assert abs(prof["h_b_mm"] - 12.5) < 1e-4 and abs(prof["h_dr_mm"]) < 1e-4
    results, columns = read_pose_log_columns(log)
    assert len(results) == 24 and tuple(columns) == OPTIONAL_COLUMNS[:9]
    assert all(int(f) == ALL_KNOWN for f in columns["flags"])
    assert all(float(v) == 12.5 for v in columns["h_a_mm"])


def test_without_a_height_map_the_log_is_unchanged_and_a_bad_map_is_one_line(tmp_path):
    log = tmp_path / "poses.csv"
    proc = run_cli("track", "--source", "synth", "--max-frames", "3", "--log", str(log))
    assert proc.returncode == 0, proc.stderr
    with open(log, newline="") as fh:
        assert tuple(next(csv.reader(fh))) == COLUMNS
    bad = tmp_path / "bad.npz"
    bad.write_text("not a map\n")
    proc = run_cli("track", "--source", "synth", "--max-frames", "3", "--log", str(log),
                   "--heightmap", str(bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and str(bad) in proc.stderr


def test_a_robot_off_the_map_publishes_unknown_with_the_reason(tmp_path):
    # a map far from the synthetic robot: every region has no known area
    x = 5000 + (np.arange(50) + 0.5) * 2.0
    y = (np.arange(50) + 0.5) * 2.0
    h = np.full((50, 50), 1.0)
    far = tmp_path / "far.npz"
    save_npz(HeightMap(h, x, y, np.ones(h.shape, int), np.zeros(h.shape, bool), 2.0), far)
    log = tmp_path / "poses.csv"
    proc = run_cli("track", "--source", "synth", "--max-frames", "3", "--log", str(log),
                   "--heightmap", str(far))
    assert proc.returncode == 0, proc.stderr
    _, columns = read_pose_log_columns(log)
    sparse = sum(int(b) << 8 for b in (ProfileValid.H_A, ProfileValid.H_B, ProfileValid.H_C,
                                       ProfileValid.H_R_L, ProfileValid.H_R_R,
                                       ProfileValid.H_R, ProfileValid.H_DR))
    assert all(int(f) == sparse for f in columns["flags"])
    assert all(v == "" for v in columns["h_b_mm"]) and all(
        float(k) == 0 for k in columns["known_min"])
