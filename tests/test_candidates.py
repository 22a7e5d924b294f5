"""The candidates log (`track --candidates`) and the reasons in the preview, through the real
command on frames of synthetic plates with known truth; a busy frame through `track`."""

from __future__ import annotations

import csv
import math

import cv2
import numpy as np
import pytest
from conftest import run_cli

from dozervision.camera.files import save_camera
from dozervision.synth.plates import Plate, plate_centre_px, render_plates
from dozervision.synth.rigs import tracking_camera
from dozervision.tracking.candidates import COLUMNS, TARGET
from dozervision.tracking.targets import REASONS


def robot(x, y, heading_deg, sep=177.0):
    h = math.radians(heading_deg)
    return [Plate(x, y, 190.0, 40.0), Plate(x + sep * math.cos(h), y + sep * math.sin(h),
                                             190.0, 25.0)]


def pebbles() -> list[Plate]:
    xs, ys = np.meshgrid(np.arange(-250, 1350, 70.0), np.arange(-950, 300, 70.0))
    return [Plate(x, y, 190.0, 24.0, 210.0) for x, y in zip(xs.ravel(), ys.ravel(), strict=True)]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Frames: 0 a busy frame (hundreds of pebbles), 1 the robot and a 62 mm disc (a search of
    the whole frame after the lost one), 2 the robot, 3 its small target alone. Tracked with
    --log, --candidates and --preview."""
    d = tmp_path_factory.mktemp("cands")
    cam = tracking_camera()
    save_camera(cam, d / "cam.yaml")
    frames = d / "frames"
    frames.mkdir()
    wrong = Plate(850.0, -100.0, 190.0, 31.0)
    scenes = [pebbles(), robot(450, -330, 20) + [wrong], robot(452, -330, 20),
              robot(452, -330, 20)[1:]]
    for k, plates in enumerate(scenes):
        cv2.imwrite(str(frames / f"frame_{k:03d}.png"), render_plates(cam, plates, seed=k))
    proc = run_cli("track", "--source", str(frames), "--camera", str(d / "cam.yaml"),
                   "--log", str(d / "poses.csv"), "--candidates", str(d / "cands.csv"),
                   "--preview", str(d / "preview"))
    return d, proc, scenes, cam


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_a_busy_frame_is_a_logged_frame_not_a_traceback(run):
    d, proc, _, _ = run
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "Warning" not in proc.stderr, proc.stderr
    poses = rows(d / "poses.csv")
    assert [r["frame"] for r in poses] == ["0", "1", "2", "3"]
    assert poses[0]["status"] == "lost" and poses[0]["x_c_mm"] == ""
    assert poses[1]["status"] == "reacquired" and poses[2]["status"] == "tracked"
    assert poses[3]["status"] == "lost"
    busy = [r for r in rows(d / "cands.csv") if r["frame"] == "0"]
    assert len(busy) > 150  # the pebbles, each with its reason
    assert all(r["reason"] in REASONS for r in busy)


def test_candidates_log_columns_and_reasons(run):
    d, _, scenes, cam = run
    with open(d / "cands.csv", newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS
    by_frame = {}
    for r in rows(d / "cands.csv"):
        by_frame.setdefault(int(r["frame"]), []).append(r)
    # frame 2: the two targets, marked as the pose's, at their true places
    f2 = by_frame[2]
    assert sorted(r["reason"] for r in f2) == [TARGET, TARGET]
    for r, plate in zip(sorted(f2, key=lambda r: r["kind"]), scenes[2], strict=True):
        u, v = plate_centre_px(cam, plate)
        assert abs(float(r["u_px"]) - u) < 0.5 and abs(float(r["v_px"]) - v) < 0.5
        assert float(r["axis_ratio"]) > 0.9 and 0.85 <= float(r["fill"]) <= 1.12
        assert abs(float(r["radius_mm"]) - plate.radius_mm) < 1.0
        assert float(r["tilt_deg"]) == 0.0
    # frame 1: the 62 mm disc is found, and rejected for its radius
    wrong = [r for r in by_frame[1] if r["reason"] != TARGET]
    assert [r["reason"] for r in wrong] == ["radius"]
    assert abs(float(wrong[0]["radius_mm"]) - 31.0) < 1.0
    # frame 3: a target with no partner
    assert [r["reason"] for r in by_frame[3]] == ["unpaired"]


def test_preview_draws_the_reasons(run):
    d, _, scenes, cam = run
    pics = sorted((d / "preview").glob("preview_*.png"))
    assert len(pics) == 4
    u, v = plate_centre_px(cam, scenes[1][2])

    def red_beside_the_disc(pic):
        img = cv2.imread(str(pic))
        red = (img[..., 2] > 150) & (img[..., 1] < 120) & (img[..., 0] < 120)
        return int(red[int(v) - 12:int(v) + 12, int(u) + 10:int(u) + 70].sum())

    assert red_beside_the_disc(pics[1]) > 20  # the reason, in red, beside the rejected disc
    assert red_beside_the_disc(pics[2]) == 0  # the next frame: no disc, no reason
