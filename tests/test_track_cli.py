"""`dozervision track` as a real subprocess: pose log, preview, summary, errors, Ctrl-C."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli

from dozervision.camera.files import save_camera
from dozervision.synth.rigs import tracking_camera
from dozervision.tracking.poselog import COLUMNS, read_pose_log


def test_track_a_png_sequence_writes_one_row_per_frame(path_set, true_camera_file, tmp_path):
    from dozervision.synth.tracking import read_truth

    log = tmp_path / "poses.csv"
    preview = tmp_path / "preview"
    proc = run_cli("track", "--source", str(path_set / "frame_*.png"), "--camera",
                   str(true_camera_file), "--log", str(log), "--preview", str(preview),
                   "--max-frames", "40")
    assert proc.returncode == 0, proc.stderr
    assert "frames 40: tracked 39, reacquired 1, lost 0" in proc.stdout
    assert "99th percentile" in proc.stdout
    assert log.read_text().splitlines()[0] == ",".join(COLUMNS)
    rows = read_pose_log(log)
    assert [r.frame for r in rows] == list(range(40))
    truth = read_truth(path_set)
    for r, t in zip(rows, truth, strict=False):
        assert r.t_s == pytest.approx(t.t_s, abs=1e-6)  # 16 Hz, the rig's rate
        p = r.pose
        assert math.hypot(p.x_c_mm - t.x_c_mm, p.y_c_mm - t.y_c_mm) < 0.3
        assert abs(p.heading_deg - t.heading_deg) < 0.1
        assert p.x_a_mm == pytest.approx(p.x_b_mm + 150 * math.cos(math.radians(p.heading_deg)),
                                         abs=2e-3)
    assert math.isnan(rows[0].pose.v_b_mm_s)
    assert all(math.isfinite(r.pose.v_b_mm_s) for r in rows[1:])
    pictures = sorted(preview.glob("preview_*.png"))
    assert len(pictures) == 40
    img = cv2.imread(str(pictures[10]))
    assert img.shape == (480, 640, 3)
    assert (np.abs(img[..., 2].astype(int) - img[..., 1]) > 100).any()  # the red heading arrow


def test_synthetic_source_reports_against_the_truth(tmp_path):
    proc = run_cli("track", "--source", "synth:distractors", "--max-frames", "30",
                   "--no-realtime", "--log", str(tmp_path / "p.csv"))
    assert proc.returncode == 0, proc.stderr
    assert "false poses 0" in proc.stdout
    assert len(read_pose_log(tmp_path / "p.csv")) == 30


def test_camera_without_floor_pose_is_a_clear_error(tmp_path):
    cam = tmp_path / "intrinsics_only.yaml"
    save_camera(tracking_camera(with_floor_pose=False), cam)
    proc = run_cli("track", "--source", "synth", "--camera", str(cam), "--max-frames", "2")
    assert_one_line_error(proc, str(cam), "floor pose", "calibrate-floor")


def test_frame_size_other_than_the_calibration_is_a_clear_error(tmp_path, true_camera_file):
    frames = tmp_path / "small"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"f_{k}.png"), np.zeros((240, 320), np.uint8))
    proc = run_cli("track", "--source", str(frames / "*.png"), "--camera",
                   str(true_camera_file))
    assert_one_line_error(proc, "f_0.png", "320x240", "640x480")


def test_bad_source_and_unwritable_log_are_one_line_errors(tmp_path, true_camera_file):
    proc = run_cli("track", "--source", str(tmp_path / "none_*.png"), "--camera",
                   str(true_camera_file))
    assert_one_line_error(proc, "none_*.png")
    (tmp_path / "adir").mkdir()
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--log", str(tmp_path / "adir"), "--max-frames", "1")
    assert_one_line_error(proc, "adir", "is a directory", "--log")
    proc = run_cli("track", "--source", "synth", "--preview", str(tmp_path / "x.gif"),
                   "--max-frames", "1", "--no-realtime")
    assert_one_line_error(proc, "x.gif")


def test_ctrl_c_keeps_every_row_and_prints_the_summary(tmp_path):
    log = tmp_path / "poses.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "track", "--source", "synth", "--log", str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until some frames are logged (real-time, 16 Hz)
        if log.exists() and len(log.read_text().splitlines()) > 12:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "interrupted" in out
    rows = read_pose_log(log)  # complete rows only: a torn last line would not parse
    n = int(out.split("frames ")[1].split(":")[0])
    assert len(rows) == n >= 10
    assert [r.frame for r in rows] == list(range(n))


def test_track_help_starts_without_the_tracker_opencv_or_serial():
    code = ("import sys\nfrom dozervision import cli\n"
            "try:\n    cli.main(['track', '--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = ('dozervision.tracking', 'cv2', 'serial', 'numpy', 'scipy', 'matplotlib')\n"
            "print(sorted(m for m in sys.modules if m.startswith(heavy)), file=sys.stderr)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert "--source" in proc.stdout
    assert proc.stderr.strip() == "[]", proc.stderr
