"""Safe outputs and honest inputs of `calibrate`, `calibrate-floor` and `track` (issue 11).

Real subprocesses on real file systems: a full tmpfs, a read-only one, a character device made
with mknod (each skipped with the reason where the machine does not allow it), real images
damaged the way a full disk or a killed recorder damages them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import REPO, assert_one_line_error, fill_fs, run_cli

from dozervision.camera.files import load_camera, save_camera
from dozervision.camera.floor import floor_pose_warnings
from dozervision.outputs import TMP_SUFFIX
from dozervision.tracking.poselog import COLUMNS, read_pose_log


def leftovers(directory: Path) -> list[str]:
    """Temporary files a writer left in ``directory``."""
    return sorted(p.name for p in directory.iterdir() if TMP_SUFFIX in p.name)


def views(calib_set: Path, where: Path, n: int = 8) -> list[Path]:
    where.mkdir(parents=True, exist_ok=True)
    return [Path(shutil.copy(f, where)) for f in sorted(calib_set.glob("view_*.png"))[:n]]


def calibrate(out: Path, images, *extra: str) -> subprocess.CompletedProcess:
    return run_cli("calibrate", "--pattern", "9x6", "--square", "30", "-o", str(out), *extra,
                   *(str(i) for i in images))


def floor_image(floor_dir: Path, k: int = 0) -> Path:
    return floor_dir / json.loads((floor_dir / "truth.json").read_text())["files"][k]


@pytest.fixture(scope="module")
def camera_file(tmp_path_factory, calib_set) -> Path:
    """An intrinsic calibration of the synthetic tracking camera (no floor pose)."""
    out = tmp_path_factory.mktemp("camera") / "camera.yaml"
    proc = calibrate(out, [calib_set / "view_*.png"])
    assert proc.returncode == 0, proc.stderr
    return out


def frames(path_set: Path, where: Path, n: int) -> list[Path]:
    where.mkdir(parents=True, exist_ok=True)
    return [Path(shutil.copy(f, where)) for f in sorted(path_set.glob("frame_*.png"))[:n]]


# ---- outputs: full disk, devices, inputs, unwritable places ----------------------------------


def test_in_place_calibrate_floor_on_a_full_disk_keeps_the_old_camera_file(
        small_fs, camera_file, floor_dir):
    cam = Path(shutil.copy(camera_file, small_fs / "tracking_camera.yaml"))
    before = cam.read_bytes()
    fill_fs(small_fs)
    proc = run_cli("calibrate-floor", "--camera", str(cam), "--pattern", "7x5", "--square",
                   "150", str(floor_image(floor_dir)), "-o", str(cam))
    assert_one_line_error(proc, str(cam), "no space left", "old file is untouched")
    assert cam.read_bytes() == before and "wrote" not in proc.stdout
    assert leftovers(small_fs) == []


def test_calibrate_on_a_full_disk_writes_nothing(small_fs, calib_set):
    fill_fs(small_fs)
    imgs = views(calib_set, small_fs.parent / "v", 5)
    out = small_fs / "camera.yaml"
    proc = calibrate(out, imgs)
    assert_one_line_error(proc, str(out), "no space left")
    assert not out.exists() and leftovers(small_fs) == []
    # the ROS file on the full disk: the camera file elsewhere is not written either
    elsewhere = small_fs.parent / "camera.yaml"
    proc = calibrate(elsewhere, imgs, "--ros", str(small_fs / "ros.yaml"))
    assert_one_line_error(proc, "ros.yaml", "no space left")
    assert not elsewhere.exists() and leftovers(small_fs) == []


def test_a_device_node_is_never_replaced(char_device, calib_set, true_camera_file):
    proc = calibrate(char_device, views(calib_set, char_device.parent / "v", 4))
    assert_one_line_error(proc, str(char_device), "not a regular file")
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "2", "--log", str(char_device))
    assert_one_line_error(proc, str(char_device), "not a regular file", "--log")
    assert char_device.is_char_device()


def test_an_output_that_is_an_input_is_refused_before_anything_is_written(
        tmp_path, calib_set, path_set, true_camera_file):
    imgs = views(calib_set, tmp_path / "views", 4)
    before = [p.read_bytes() for p in imgs]
    # `-o views/*.png`: the shell put the first image where the camera file's name should be
    proc = run_cli("calibrate", "--pattern", "9x6", "--square", "30", "-o",
                   *(str(p) for p in imgs))
    assert_one_line_error(proc, str(imgs[0]), ".yaml")
    # an existing file that is not a camera file is not replaced either
    notes = tmp_path / "notes.yaml"
    notes.write_text("my notes\n")
    assert_one_line_error(calibrate(notes, imgs), str(notes), "not a camera file")
    assert notes.read_text() == "my notes\n"
    # `track --log` onto one of the frames, or onto the timestamps beside them
    seq = frames(path_set, tmp_path / "frames", 5)
    (tmp_path / "frames" / "timestamps.csv").write_text(
        "file,t_s\n" + "".join(f"{p.name},{k / 16}\n" for k, p in enumerate(seq)))
    sidecar = (tmp_path / "frames" / "timestamps.csv").read_bytes()
    proc = run_cli("track", "--source", str(tmp_path / "frames"), "--camera",
                   str(true_camera_file), "--log", str(seq[2]))
    assert_one_line_error(proc, str(seq[2]), "--log")
    proc = run_cli("track", "--source", str(tmp_path / "frames"), "--camera",
                   str(true_camera_file), "--log", str(tmp_path / "frames" / "timestamps.csv"))
    assert_one_line_error(proc, "timestamps.csv", "is also an input")
    assert [p.read_bytes() for p in imgs] == before
    assert seq[2].read_bytes() == (path_set / seq[2].name).read_bytes()
    assert (tmp_path / "frames" / "timestamps.csv").read_bytes() == sidecar


def test_unwritable_outputs_are_refused_before_the_work_starts(
        readonly_dir, tmp_path, calib_set, true_camera_file):
    ro, make_readonly = readonly_dir
    make_readonly()
    imgs = views(calib_set, tmp_path / "views", 4)
    out = tmp_path / "camera.yaml"
    (tmp_path / "adir").mkdir()
    cases = [
        (calibrate(tmp_path / "adir", imgs), ["adir", "is a directory"]),
        (calibrate(tmp_path / "none" / "c.yaml", imgs), ["none", "does not exist"]),
        (calibrate(ro / "c.yaml", imgs), [str(ro), "not writable"]),
        # the camera file is not written when a side output cannot be
        (calibrate(out, imgs, "--ros", str(ro / "ros.yaml")), ["ros.yaml", "not writable"]),
        (calibrate(out, imgs, "--report", str(ro / "report")), ["report", "not writable"]),
    ]
    track = ["track", "--source", "synth", "--camera", str(true_camera_file), "--no-realtime",
             "--max-frames", "3"]
    for option, target, needles in (
            ("--log", ro / "p.csv", ["p.csv", "not writable", "--log"]),
            ("--serial-log", ro / "l.jsonl", ["l.jsonl", "not writable", "--serial-log"]),
            ("--preview", ro / "p.mp4", ["p.mp4", "not writable"]),
            ("--preview", ro / "pictures", ["pictures", "not writable"]),
            ("--record", ro / "rec", ["rec", "not writable"])):
        extra = ["--serial", "loop://"] if option == "--serial-log" else []
        cases.append((run_cli(*track, *extra, option, str(target),
                              "--log", str(tmp_path / "poses.csv"))
                      if option != "--log" else run_cli(*track, option, str(target)), needles))
    for proc, needles in cases:
        assert_one_line_error(proc, *needles)
    assert not out.exists() and not (tmp_path / "poses.csv").exists()  # nothing began
    assert sorted(p.name for p in ro.iterdir()) == []


def test_report_and_preview_on_a_full_disk_are_one_line_of_ours(
        small_fs, tmp_path, calib_set, true_camera_file):
    imgs = views(calib_set, tmp_path / "views", 6)
    fill_fs(small_fs, 40_000)  # room for some pictures, not for all
    out = tmp_path / "camera.yaml"
    proc = calibrate(out, imgs, "--report", str(small_fs / "report"))
    assert_one_line_error(proc, "no space left")
    assert "libpng" not in proc.stderr
    assert not out.exists()  # committed together with the report, or not at all
    assert not (small_fs / "report").exists() and leftovers(small_fs) == []
    track = ["track", "--source", "synth", "--camera", str(true_camera_file), "--no-realtime",
             "--max-frames", "60", "--quiet"]
    proc = run_cli(*track, "--preview", str(small_fs / "track.mp4"))
    assert_one_line_error(proc, "track.mp4", "cannot write the preview video", "no space left")
    assert "FFmpeg" not in proc.stderr.split("(", 1)[0] and "WARN" not in proc.stderr
    assert not (small_fs / "track.mp4").exists() and leftovers(small_fs) == []
    proc = run_cli(*track, "--preview", str(small_fs / "pictures"))
    assert_one_line_error(proc, "pictures/preview_", "no space left")
    pictures = sorted((small_fs / "pictures").iterdir())  # a picture is 0.3 MB: none fits
    assert all(cv2.imread(str(p)) is not None for p in pictures)  # none broken
    assert leftovers(small_fs / "pictures") == []


def test_a_pose_log_on_a_full_disk_keeps_whole_rows_and_says_so(small_fs, true_camera_file):
    fill_fs(small_fs, 12_000)
    log = small_fs / "poses.csv"
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "400", "--log", str(log))
    assert_one_line_error(proc, str(log), "cannot write the pose log", "no space left")
    rows = read_pose_log(log)  # a torn last row would not parse
    assert 5 < len(rows) < 400 and [r.frame for r in rows] == list(range(len(rows)))
    n = int(proc.stdout.split("frames ")[1].split(":")[0])
    assert n == len(rows)  # the summary counts the frames logged


def test_a_serial_log_on_a_full_disk_stops_the_run_in_one_line(small_fs, true_camera_file):
    fill_fs(small_fs, 3000)
    log = small_fs / "link.jsonl"
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "100", "--serial", "loop://",
                   "--serial-log", str(log), "--quiet")
    assert_one_line_error(proc, str(log))


def test_a_preview_video_is_checked_and_put_in_place_at_the_end(tmp_path, true_camera_file):
    video = tmp_path / "track.avi"
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "12", "--preview", str(video))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # FFmpeg's notes on the codec are not the user's business
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12 and cap.read()[0]
    cap.release()
    assert leftovers(tmp_path) == []


# ---- argparse, Ctrl-C --------------------------------------------------------------------


@pytest.mark.parametrize("command", ["calibrate", "calibrate-floor", "track", "sim-pc1",
                                     "calibrate-laser", "reprocess", "diff", "demo"])
def test_argparse_errors_are_one_line_with_where_to_read_more(command):
    proc = run_cli(command, "--no-such-option")
    assert_one_line_error(proc, f"dozervision {command}: error:",
                          f"dozervision {command} --help for more")


def test_argparse_errors_of_the_top_level_and_of_bad_values():
    assert_one_line_error(run_cli(), "required: COMMAND", "dozervision --help for more")
    assert_one_line_error(run_cli("calbrate"), "invalid choice: 'calbrate'")
    for bad in (["--jobs", "0"], ["--jobs", "-3"], ["--square", "1e-20"], ["--square", "0"]):
        proc = run_cli("calibrate", "--pattern", "9x6", "--square", "30", *bad, "-o",
                       "c.yaml", "v.png")
        assert_one_line_error(proc, bad[0])


def _interrupt(args: list[str], after_s: float = 0.0, cwd: Path | None = None,
               code: str = "", rows_in: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m dozervision ARGS`` (or ``-c code ARGS``) and send SIGINT after
    ``after_s``, or once the pose log ``rows_in`` holds a few rows (the loop is running)."""
    cmd = [sys.executable, "-c", code, *args] if code else [
        sys.executable, "-m", "dozervision", *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=cwd, preexec_fn=lambda: signal.signal(signal.SIGINT,
                                                                      signal.SIG_DFL))
    time.sleep(after_s)
    deadline = time.monotonic() + 60
    while rows_in is not None and time.monotonic() < deadline and proc.poll() is None:
        if rows_in.exists() and len(rows_in.read_text().splitlines()) > 4:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def test_an_interrupted_calibrate_exits_130_with_nothing_half_written(
        tmp_path, calib_set, camera_file):
    out = Path(shutil.copy(camera_file, tmp_path / "camera.yaml"))
    before = out.read_bytes()
    proc = _interrupt(["calibrate", "--pattern", "9x6", "--square", "30", "-o", str(out),
                       "--ros", str(tmp_path / "ros.yaml"), "--report", str(tmp_path / "rep"),
                       str(calib_set / "view_*.png")], after_s=0.9)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines() == ["dozervision: interrupted"]
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera.yaml"]


def test_ctrl_c_ends_track_normally_only_when_the_user_ran_it(tmp_path, true_camera_file):
    log = tmp_path / "p.csv"
    args = ["track", "--source", "synth", "--camera", str(true_camera_file), "--log", str(log)]
    # the user's own `track`: the summary, exit 0 (tests/test_track_cli.py checks the rows)
    proc = _interrupt(args, rows_in=log)
    assert proc.returncode == 0 and "interrupted" in proc.stdout, proc.stderr
    # `track` run by another command (as `demo` runs it): the interrupt is the outer command's
    nested = ("import sys\nfrom dozervision import cli\n"
              "cli._depth += 1  # as inside `dozervision demo`, which runs commands via main()\n"
              "sys.exit(cli.main(sys.argv[1:]))")
    log.unlink()
    proc = _interrupt(args, code=nested, rows_in=log)
    assert proc.returncode == 130, proc.stderr
    assert proc.stdout == "" and "dozervision: interrupted" in proc.stderr


# ---- native library noise ----------------------------------------------------------------


def test_a_truncated_jpeg_is_not_a_good_view_and_the_decoder_is_not_heard(tmp_path, calib_set):
    jpgs = []
    for f in sorted(calib_set.glob("view_*.png"))[:6]:
        jpg = tmp_path / f"{f.stem}.jpg"
        cv2.imwrite(str(jpg), cv2.imread(str(f)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        jpgs.append(jpg)
    data = jpgs[3].read_bytes()
    jpgs[3].write_bytes(data[: len(data) * 2 // 3])  # cut as by a full disk: no EOI marker
    proc = calibrate(tmp_path / "c.yaml", jpgs)
    assert_one_line_error(proc, str(jpgs[3]), "damaged image", "Premature end of JPEG file")
    assert proc.stderr.startswith("dozervision: error:")  # the decoder's own line is not there
    png = tmp_path / "cut.png"
    png.write_bytes(next(calib_set.glob("view_*.png")).read_bytes()[:20_000])
    proc = calibrate(tmp_path / "c.yaml", [png])
    assert_one_line_error(proc, str(png), "cannot read image")
    assert "libpng" not in proc.stderr.split(":", 2)[1]


def test_a_truncated_jpeg_frame_is_lost_in_its_place_with_our_warning(
        tmp_path, path_set, true_camera_file):
    seq = tmp_path / "frames"
    seq.mkdir()
    for k, f in enumerate(sorted(path_set.glob("frame_*.png"))[:6]):
        cv2.imwrite(str(seq / f"f_{k}.jpg"), cv2.imread(str(f)), [cv2.IMWRITE_JPEG_QUALITY, 98])
    data = (seq / "f_3.jpg").read_bytes()
    (seq / "f_3.jpg").write_bytes(data[: len(data) // 2])
    log = tmp_path / "p.csv"
    proc = run_cli("track", "--source", str(seq), "--camera", str(true_camera_file), "--log",
                   str(log))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: ") and "f_3.jpg" in lines[0]
    assert "Premature end of JPEG file" in lines[0]
    assert [r.status for r in read_pose_log(log)][3] == "lost"


# ---- inputs accepted silently before ------------------------------------------------------


def test_floor_pose_checks_against_the_rig(tmp_path, camera_file, floor_dir, calib_set):
    base = ["calibrate-floor", "--camera", str(camera_file), "--square"]
    good = run_cli(*base, "150", "--pattern", "7x5", "-o", str(tmp_path / "a.yaml"),
                   str(floor_image(floor_dir)))
    assert good.returncode == 0 and good.stderr == "", good.stderr
    # the 7x5 board given as 5x7: the world frame turns by 90 deg, the task space leaves the view
    turned = run_cli(*base, "150", "--pattern", "5x7", "-o", str(tmp_path / "b.yaml"),
                     str(floor_image(floor_dir)))
    assert turned.returncode == 0
    assert "of the task space" in turned.stderr and "--pattern" in turned.stderr
    # a calibration view (a board held up near the camera) used as the floor
    tilted = run_cli(*base, "30", "--pattern", "9x6", "-o", str(tmp_path / "c.yaml"),
                     str(sorted(calib_set.glob("view_*.png"))[3]))
    assert tilted.returncode == 0
    assert "rig file says 2370 mm" in tilted.stderr and "straight down" in tilted.stderr
    # the camera file of another camera (a focal length 25 % off)
    cam = load_camera(camera_file)
    other = tmp_path / "other.yaml"
    k = np.asarray(cam.camera_matrix).copy()
    k[0, 0] *= 0.75
    k[1, 1] *= 0.75
    from dataclasses import replace

    save_camera(replace(cam, camera_matrix=k), other)
    wrong = run_cli("calibrate-floor", "--camera", str(other), "--square", "150", "--pattern",
                    "7x5", "-o", str(tmp_path / "d.yaml"), str(floor_image(floor_dir)))
    assert wrong.returncode == 0 and "this camera's" in wrong.stderr


def test_floor_pose_warning_on_the_reprojection_error(camera_file, floor_dir):
    from dozervision.camera.chessboard import detect_chessboard
    from dozervision.camera.floor import calibrate_floor

    cam = load_camera(camera_file)
    det = detect_chessboard(cv2.imread(str(floor_image(floor_dir)), 0), (7, 5))
    res = calibrate_floor(cam, [det.corners_px], (7, 5), 150.0)
    assert floor_pose_warnings(res, cam.info.rms_px) == []
    # the same corners with 0.8 px of noise: 20x the intrinsic calibration's RMS
    noisy = det.corners_px + np.random.default_rng(1).normal(0, 0.8, det.corners_px.shape)
    bad = calibrate_floor(cam, [noisy], (7, 5), 150.0)
    (warning,) = floor_pose_warnings(bad, cam.info.rms_px)
    assert "reprojection RMS" in warning and "x the intrinsic" in warning


def test_a_moved_board_names_the_image_that_moved(tmp_path, camera_file, floor_dir):
    still = floor_image(floor_dir)
    img = cv2.imread(str(still), cv2.IMREAD_GRAYSCALE)
    moved = tmp_path / "moved.png"
    cv2.imwrite(str(moved), np.roll(img, 6, axis=1))
    copies = [Path(shutil.copy(still, tmp_path / f"still_{k}.png")) for k in range(2)]
    for order in ([copies[0], moved, copies[1]], [moved, copies[0], copies[1]]):
        proc = run_cli("calibrate-floor", "--camera", str(camera_file), "--pattern", "7x5",
                       "--square", "150", "-o", str(tmp_path / "o.yaml"), *map(str, order))
        assert_one_line_error(proc, "moved.png: the floor board is", "px away")
    proc = run_cli("calibrate-floor", "--camera", str(camera_file), "--pattern", "7x5",
                   "--square", "150", "-o", str(tmp_path / "o.yaml"), str(copies[0]),
                   str(moved))
    assert_one_line_error(proc, "moved.png", f"where {copies[0]} shows it")


def test_broken_camera_files_are_one_line_each(tmp_path, camera_file, floor_dir):
    text = camera_file.read_text()
    cut = tmp_path / "cut.yaml"
    cut.write_text(text[: text.index("std_dev_intrinsics") + 40])  # in the middle of a key
    ros = tmp_path / "zero_info.yaml"
    info = (REPO / "calib" / "tracking_camera_info.yaml").read_text()
    import yaml

    doc = yaml.safe_load(info)
    doc["camera_matrix"]["data"] = [0.0] * 9
    ros.write_text(yaml.safe_dump(doc))
    for bad, needle in ((cut, "cut short or damaged"), (ros, "camera_matrix is not a valid")):
        proc = run_cli("calibrate-floor", "--camera", str(bad), "--pattern", "7x5", "--square",
                       "150", "-o", str(tmp_path / "o.yaml"), str(floor_image(floor_dir)))
        assert_one_line_error(proc, str(bad), needle)


def test_track_warns_when_most_frames_are_lost_and_fails_when_all_are(
        tmp_path, path_set, true_camera_file):
    seq = frames(path_set, tmp_path / "most", 4)
    blank = np.full((480, 640), 60, np.uint8)
    for k in range(4, 12):
        cv2.imwrite(str(tmp_path / "most" / f"frame_{k:05d}.png"), blank)
    proc = run_cli("track", "--source", str(tmp_path / "most"), "--camera",
                   str(true_camera_file))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == ("warning: 8 of 12 frames lost (67 %): check the camera file, "
                                   "the rig's target sizes, height and threshold, and the "
                                   "source")
    for f in seq:
        cv2.imwrite(str(f), blank)
    proc = run_cli("track", "--source", str(tmp_path / "most"), "--camera",
                   str(true_camera_file))
    assert proc.returncode == 1
    assert "found in none of the 12 frames" in proc.stderr


def test_track_to_a_port_that_does_not_exist_says_so(tmp_path, true_camera_file):
    port = str(tmp_path / "ttyNONE")
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "5", "--serial", port)
    assert proc.returncode == 0
    warning = proc.stderr.strip().splitlines()
    assert len(warning) == 1 and warning[0].startswith(f"warning: --serial {port}: ")
    assert "No such file" in warning[0] or "no such device" in warning[0]
    assert f"serial link {port}: the port never opened" in proc.stdout.splitlines()[-1]


def test_track_to_a_port_without_pc1_says_the_link_never_came_up(tmp_path, true_camera_file):
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "5", "--serial", "loop://")
    assert proc.returncode == 0 and proc.stderr == ""
    assert "serial link loop://: no heartbeat from PC1 ever arrived" in proc.stdout


def test_default_paths_name_the_option(tmp_path):
    proc = run_cli("track", "--source", "synth", "--max-frames", "1", cwd=tmp_path)
    assert_one_line_error(proc, "calib/tracking_camera.yaml: camera file not found",
                          "--camera", str(tmp_path))
    proc = run_cli("calibrate-floor", "--camera", "calib/tracking_camera.yaml", "--pattern",
                   "7x5", "--square", "150", "-o", "o.yaml", "x.png", cwd=tmp_path)
    assert_one_line_error(proc, "x.png")  # the images are read first: no such file
    (tmp_path / "x.png").write_bytes(b"")
    proc = run_cli("calibrate-floor", "--camera", "nothere.yaml", "--pattern", "7x5",
                   "--square", "150", "-o", "o.yaml", "x.png", cwd=tmp_path)
    assert_one_line_error(proc, "nothere.yaml: camera file not found", "--camera")


# ---- recording a source --------------------------------------------------------------------


def test_a_recording_tracks_exactly_as_the_original(tmp_path, true_camera_file):
    rec, first, again = tmp_path / "rec", tmp_path / "first.csv", tmp_path / "again.csv"
    proc = run_cli("track", "--source", "synth:distractors", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "40", "--log", str(first), "--record",
                   str(rec))
    assert proc.returncode == 0, proc.stderr
    assert f"recording: {rec}" in proc.stdout
    names = sorted(p.name for p in rec.iterdir())
    assert names == [f"frame_{k:06d}.png" for k in range(40)] + ["timestamps.csv"]
    proc = run_cli("track", "--source", str(rec), "--camera", str(true_camera_file), "--log",
                   str(again))
    assert proc.returncode == 0, proc.stderr
    assert again.read_bytes() == first.read_bytes()  # every pose, status and time
    assert read_pose_log(first)[0].t_s == 0.0 and len(read_pose_log(again)) == 40
    # a second recording into the same directory would mix two runs
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "2", "--record", str(rec))
    assert_one_line_error(proc, str(rec), "already holds")


@pytest.fixture
def two_mb_fs(tmp_path: Path):
    """A real 2 MiB tmpfs (room for a few frames of 0.2 MB; needs root and mount)."""
    mnt = tmp_path / "fs2m"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs",
                                            str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("a small tmpfs needs root and mount(8)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_recording_on_a_full_disk_stays_readable(two_mb_fs, true_camera_file, tmp_path):
    fill_fs(two_mb_fs, 1_000_000)
    rec = two_mb_fs / "rec"
    proc = run_cli("track", "--source", "synth", "--camera", str(true_camera_file),
                   "--no-realtime", "--max-frames", "100", "--record", str(rec), "--quiet")
    assert_one_line_error(proc, "rec/frame_", "no space left")
    pictures = sorted(rec.glob("frame_*.png"))
    assert pictures and all(cv2.imread(str(p)) is not None for p in pictures)
    # what was recorded replays: every frame has its time (a time without a frame is noted)
    log = tmp_path / "p.csv"
    proc = run_cli("track", "--source", str(rec), "--camera", str(true_camera_file), "--log",
                   str(log))
    assert proc.returncode == 0, proc.stderr
    assert len(read_pose_log(log)) == len(pictures)
    assert log.read_text().splitlines()[0] == ",".join(COLUMNS)

