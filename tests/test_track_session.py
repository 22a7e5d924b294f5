"""The tracking session in-process: the loop, its outputs, the pose log and the POSE message."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.tracking.poselog import COLUMNS, PoseLogWriter, read_pose_log
from dozervision.tracking.session import Summary, pose_message, run_session
from dozervision.tracking.tracker import LOST, REACQUIRED, TRACKED, FrameResult, Pose


def copy_frames(path_set: Path, folder: Path, n: int) -> list[Path]:
    meta = json.loads((path_set / "truth.json").read_text())
    folder.mkdir()
    return [Path(shutil.copy(path_set / f, folder / f)) for f in meta["files"][:n]]


def pose(t_s: float, frame: int, v_b: float = 12.5) -> Pose:
    return Pose(t_s, frame, 512.25, -250.5, 600.75, -255.0, -1.5, v_b, 750.125)


def test_the_pose_log_gives_back_the_results_it_was_written_from(tmp_path):
    written = [FrameResult(0.0, 0, REACQUIRED, pose(0.0, 0, math.nan), (0, 0, 640, 480)),
               FrameResult(0.0625, 1, TRACKED, pose(0.0625, 1), (10, 20, 300, 200)),
               FrameResult(0.125, 2, LOST, None, (0, 0, 640, 480))]
    with PoseLogWriter(tmp_path / "p.csv") as log:
        for r in written:
            log.write(r)
    back = read_pose_log(tmp_path / "p.csv")
    assert [(r.t_s, r.frame, r.status) for r in back] == [(r.t_s, r.frame, r.status)
                                                           for r in written]
    assert back[2].pose is None
    assert back[1].pose == pose(0.0625, 1)  # the same type, every value to its decimals
    assert math.isnan(back[0].pose.v_b_mm_s) and back[0].pose.x_a_mm == 750.125
    assert back[0].roi is None and back[0].pose.large is None


def test_pose_message_is_the_wire_form_of_a_result():
    tracked = pose_message(FrameResult(1.0, 7, TRACKED, pose(1.0, 7)), 12.3456789)
    assert tracked == p.Pose(12345679, 0, 7, 512.25, -250.5, 600.75, -255.0, -1.5, 12.5, 750.125,
                             p.PoseStatus.TRACKED)
    again = pose_message(FrameResult(1.0, 8, REACQUIRED, pose(1.0, 8)), 1.0)
    assert again.status is p.PoseStatus.REACQUIRED and again.frame == 8
    lost = pose_message(FrameResult(1.0, 9, LOST, None), 2.0)
    assert lost.status is p.PoseStatus.LOST and lost.capture_time_us == 2_000_000
    assert math.isnan(lost.x_c_mm) and lost.frame == 9
    assert p.field_error(tracked) is None and p.field_error(lost) is None  # PC1 takes them


def test_an_unreadable_frame_is_lost_in_its_place_and_the_next_reacquired(
        path_set, true_camera_file, tmp_path):
    files = copy_frames(path_set, tmp_path / "frames", 6)
    files[3].write_bytes(b"not a png")
    log = tmp_path / "poses.csv"
    result = run_session(str(tmp_path / "frames" / "*.png"), camera_path=true_camera_file,
                         log_path=log)
    statuses = [r.status for r in read_pose_log(log)]
    assert statuses == [REACQUIRED, TRACKED, TRACKED, LOST, REACQUIRED, TRACKED]
    s = result.summary
    assert (s.frames, s.read_errors, s.counts[LOST]) == (6, 1, 1)
    assert len(s.times_s) == 6 and s.wall_s > 0
    lines = result.lines()
    assert lines[0] == "frames 6: tracked 3, reacquired 2, lost 1 (1 unreadable)"
    assert lines[-1] == f"pose log: {log}"
    assert not result.interrupted and result.failure is None and result.link_report is None


def test_max_frames_and_the_preview_of_every_frame(path_set, true_camera_file, tmp_path):
    copy_frames(path_set, tmp_path / "frames", 8)
    preview = tmp_path / "preview"
    result = run_session(str(tmp_path / "frames"), camera_path=true_camera_file,
                         preview_path=preview, max_frames=5)
    assert result.summary.frames == 5
    assert len(sorted(preview.glob("preview_*.png"))) == 5
    assert not any("pose log" in line for line in result.lines())


def test_a_frame_of_another_size_stops_the_session_before_any_row(true_camera_file, tmp_path):
    import cv2

    (tmp_path / "small").mkdir()
    for k in range(2):
        cv2.imwrite(str(tmp_path / "small" / f"f_{k}.png"), np.zeros((240, 320), np.uint8))
    log = tmp_path / "poses.csv"
    with pytest.raises(UserError, match="320x240"):
        run_session(str(tmp_path / "small"), camera_path=true_camera_file, log_path=log)
    assert log.read_text().splitlines() == [",".join(COLUMNS)]


def test_summary_counts_and_lines():
    s = Summary()
    for k, status in enumerate([REACQUIRED, TRACKED, TRACKED, LOST]):
        s.add(FrameResult(k / 16, k, status, None), 0.001 * (k + 1))
    s.wall_s = 0.5
    first, second = s.lines()
    assert first == "frames 4: tracked 2, reacquired 1, lost 1"
    assert second == ("processing per frame: median 2.50 ms, 99th percentile 3.97 ms; "
                      "8.0 frames/s overall")
