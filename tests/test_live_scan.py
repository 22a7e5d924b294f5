"""The live scan (dozervision.laser.live_scan) against the PC1 emulator over a real pty.

In process: the emulator in a thread, the synthetic scan camera following its motor's true
state, a 16-frame schedule from a rig file. Every frame is checked against the renderer at the
frame's scheduled microstep (a stale or misplaced frame would differ), the height map against
the synthetic beams' true heights. As two processes from the shell: ``sim-pc1`` with injected
faults and ``scan`` killed with SIGKILL at a random frame, then resumed; the 275-frame run is
marked slow.
"""

from __future__ import annotations

import io
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, fill_fs, run_cli, wait_until

from dozervision.camera.files import save_camera
from dozervision.camera.model import CameraModel
from dozervision.config import load_rig
from dozervision.errors import UserError
from dozervision.laser import live_scan as ls
from dozervision.laser.heightmap_files import load_npz
from dozervision.laser.scandir import read_scan
from dozervision.link.pc1_emulator import MotorTruth, Pc1Emulator, PtyPort
from dozervision.link.pc1_model import Pc1Options
from dozervision.link.serial_link import Link
from dozervision.synth.live_camera import LiveScanCamera, noise_key, write_truth_files
from dozervision.synth.scan import scan_renderer

FRAMES, COARSE = 16, 4
APPROACH = 6  # not the rig file's 4: the CLI scans take it from their rig file
RIG_TOML = Path(__file__).resolve().parents[1] / "dozervision" / "data" / "rig.toml"


def rig_file(directory: Path, frames: int, coarse: int) -> Path:
    text = RIG_TOML.read_text()
    text = re.sub(r"^frames = 275", f"frames = {frames}", text, flags=re.M)
    text = re.sub(r"^coarse_frames = 60", f"coarse_frames = {coarse}", text, flags=re.M)
    text = re.sub(r"^approach_microsteps = 4", f"approach_microsteps = {APPROACH}", text,
                  flags=re.M)
    path = directory / f"rig_{frames}.toml"
    path.write_text(text)
    return path


class Setup:
    def __init__(self, d: Path) -> None:
        self.dir = d
        self.renderer = scan_renderer("beams", supersample=1)
        self.rig_path = rig_file(d, FRAMES, COARSE)
        self.rig = load_rig(self.rig_path)
        self.camera_file, self.laser_file = write_truth_files(self.renderer, d / "truth")
        self.positions = ls.frame_positions(self.rig)

    def expected(self, microstep: int, index: int, laser: bool = True) -> np.ndarray:
        """The frame the camera must deliver at ``microstep`` (the truth of a good frame)."""
        key = noise_key(microstep, index)
        r = self.renderer
        return r.sensor(r.ideal(microstep if laser else None, key), key)


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> Setup:
    return Setup(tmp_path_factory.mktemp("live"))


class Emulator:
    """The PC1 emulator in a thread on a pty, publishing its motor's true state."""

    def __init__(self, **opts) -> None:
        self.truth = MotorTruth()
        self.port = PtyPort(None)
        self.out = io.StringIO()
        self.emu = Pc1Emulator(self.port, Pc1Options(**{"move_time_s": 0.02, **opts}),
                               out=self.out, truth=self.truth)
        self.thread = threading.Thread(target=self.emu.run, daemon=True)
        self.thread.start()

    def stop(self) -> dict:
        self.emu.request_stop()
        self.thread.join(5)
        self.port.close()
        return self.emu.model.summary(time.monotonic(), self.port.path)


def scan(setup: Setup, out: Path, emu: Emulator, **kw) -> ls.ScanSummary:
    cam = LiveScanCamera(setup.renderer, emu.truth)
    clock = ls.AckClock()
    opts = ls.LiveScanOptions(**{
        "out": out, "rig": setup.rig, "rig_path": setup.rig_path,
        "camera_file": setup.camera_file, "laser_file": setup.laser_file,
        "port": emu.port.path, "ack_timeout_s": 0.3, "approach_usteps": APPROACH, **kw})
    with Link(emu.port.path, on_message=clock.on_message) as link:
        return ls.run_live_scan(cam, link, clock, opts)


def frames_of(directory: Path) -> list[tuple[str, int, bytes]]:
    s = read_scan(directory)
    return [(f.file, f.microstep, s.load_frame(f).tobytes()) for f in s.frames]


@pytest.fixture(scope="module")
def reference(setup, tmp_path_factory) -> tuple[Path, ls.ScanSummary, dict]:
    """A fault-free in-process scan."""
    emu = Emulator()
    out = tmp_path_factory.mktemp("ref") / "scan"
    try:
        summary = scan(setup, out, emu)
    finally:
        pc1 = emu.stop()
    return out, summary, pc1


def test_complete_scan_in_process_over_a_pty(setup, reference):
    out, summary, pc1 = reference
    s = read_scan(out)
    assert s.complete and not s.missing and not s.extra
    assert [f.microstep for f in s.frames] == list(setup.positions)
    assert (summary.frames, summary.new_frames, summary.retries) == (FRAMES, FRAMES, 0)
    assert summary.stale_dropped > 0  # the camera buffers frames exposed during the moves
    # every frame shows the stripe at its scheduled position (a stale frame would not)
    for i, f in enumerate(s.frames):
        assert np.array_equal(s.load_frame(f), setup.expected(f.microstep, i)), f.file
    off = s.load_laser_off()
    assert np.array_equal(off, setup.expected(setup.positions[0] - APPROACH, -1, laser=False))
    doc = s.manifest
    assert doc["camera_settings"]["exposure_us"] == pytest.approx(4000)
    live = doc["live"]
    assert live["mode"] == "stepped" and len(live["sessions"]) == 1
    assert live["sessions"][0]["ended"] == "complete"
    times = s.times_s
    assert np.all(np.diff(times) > 0.02) and times[0] > s.laser_off_t_s
    # PC1: one approach, the first frame's step and one step per further frame; ended, laser off
    assert pc1["steps"]["ok"] == FRAMES + 1 and pc1["scans"]["ended"] == 1
    assert pc1["last_scan_frame"] == FRAMES and not pc1["laser_on"]
    assert pc1["stepper_position_usteps"] == setup.positions[-1]


def test_height_map_against_the_true_beams(setup, reference):
    out, summary, _ = reference
    assert summary.heightmap == out / "heightmap.npz"
    report = json.loads((out / "reprocess.json").read_text())
    assert "live_scan_last_chunks_s" in report["time_phases_s"]  # extracted during the scan
    assert report["frames_processed"] == FRAMES
    hm = load_npz(summary.heightmap)
    xs, ys = hm.centres()
    fld = setup.renderer.scene.field
    h0 = fld.height(xs, ys)
    flat = np.ones_like(h0, bool)
    for dx, dy in ((-2, -2), (-2, 2), (2, -2), (2, 2)):
        flat &= fld.height(xs + dx, ys + dy) == h0
    measured = hm.measured & flat
    assert measured.sum() > 300
    err = np.abs(hm.height_mm - h0)[measured]
    assert np.mean(err) < 0.2, np.mean(err)


def test_lost_acks_duplicates_and_drops_give_the_same_scan(setup, reference, tmp_path):
    emu = Emulator(drop_rx=0.1, drop_tx=0.1, dup_ack=0.2, seed=5)
    try:
        summary = scan(setup, tmp_path / "scan", emu)
    finally:
        pc1 = emu.stop()
    assert summary.retries > 0 and pc1["rx"]["injected_drops"] + sum(
        pc1["tx"]["injected_drops"].values()) > 0
    assert frames_of(tmp_path / "scan") == frames_of(reference[0])
    a, b = load_npz(reference[0] / "heightmap.npz"), load_npz(tmp_path / "scan" / "heightmap.npz")
    assert np.array_equal(a.height_mm, b.height_mm, equal_nan=True)


def test_a_slipping_motor_shows_in_the_images_not_on_the_wire(setup, tmp_path):
    emu = Emulator(slip=1.0)  # every move ends 1 ustep short; PC1 counts the target
    try:
        scan(setup, tmp_path / "scan", emu, process=False)
    finally:
        pc1 = emu.stop()
    s = read_scan(tmp_path / "scan")
    assert [f.microstep for f in s.frames] == list(setup.positions)  # what PC1 reported
    assert pc1["motor_slips"] == FRAMES + 1
    # the approach and the first step cancel; each further step loses one microstep
    for i in (1, 2, 5):
        true = setup.positions[i] - i
        img = s.load_frame(i)
        assert np.array_equal(img, setup.expected(true, i))
        assert not np.array_equal(img, setup.expected(setup.positions[i], i))


def test_retry_limit_stops_consistently_and_resume_finishes(setup, reference, tmp_path):
    """A link drop longer than the retries: one line, the manifest lists exactly the frames on
    disk; once the link is back, --resume gives the fault-free scan."""
    emu = Emulator(close_after_s=1.2, close_for_s=2.5)
    out = tmp_path / "scan"
    try:
        with pytest.raises(ls.ScanStopped, match="no STEP_DONE from PC1") as err:
            scan(setup, out, emu, max_retries=2)
        assert "\n" not in str(err.value)
        s = read_scan(out)
        assert not s.complete and 0 < len(s.frames) < FRAMES and not s.missing
        listed = {f.file for f in s.frames}
        on_disk = {p.name for p in out.glob("frame_*.png")}
        assert on_disk == listed
        assert s.manifest["live"]["sessions"][0]["ended"].startswith("stopped: no STEP_DONE")
        assert wait_until(lambda: emu.emu.model.port_open, 5.0)
        time.sleep(0.3)
        summary = scan(setup, out, emu, resume=True)
    finally:
        emu.stop()
    assert summary.first_frame == len(s.frames) and summary.frames == FRAMES
    assert frames_of(out) == frames_of(reference[0])
    a, b = load_npz(reference[0] / "heightmap.npz"), load_npz(out / "heightmap.npz")
    assert np.array_equal(a.height_mm, b.height_mm, equal_nan=True)
    sessions = read_scan(out).manifest["live"]["sessions"]
    assert len(sessions) == 2 and sessions[1]["first_frame"] == len(s.frames)


def test_nack_is_a_clear_error(setup, tmp_path):
    emu = Emulator(max_step=2)  # the approach of 4 usteps is refused
    try:
        with pytest.raises(ls.ScanStopped, match="refused STEP_REQ .* OUT_OF_RANGE"):
            scan(setup, tmp_path / "scan", emu)
    finally:
        emu.stop()


def test_hardware_trigger_mode(setup, tmp_path):
    emu = Emulator()
    cam_truth = emu.truth
    out = tmp_path / "scan"
    try:
        cam = LiveScanCamera(setup.renderer, cam_truth, triggered=True)
        clock = ls.AckClock()
        opts = ls.LiveScanOptions(out=out, rig=setup.rig, rig_path=setup.rig_path,
                                  camera_file=setup.camera_file, laser_file=setup.laser_file,
                                  port=emu.port.path, hw_trigger=True, frame_period_ms=40,
                                  process=False)
        with Link(emu.port.path, on_message=clock.on_message) as link:
            summary = ls.run_live_scan(cam, link, clock, opts)
    finally:
        pc1 = emu.stop()
    s = read_scan(out)
    assert s.complete and [f.microstep for f in s.frames] == list(setup.positions)
    assert summary.mode == "hw_trigger" and pc1["frames_triggered"] == FRAMES + 1
    for i in (0, 7, FRAMES - 1):
        assert np.array_equal(s.load_frame(i), setup.expected(setup.positions[i], i))
    assert np.array_equal(s.load_laser_off(),
                          setup.expected(setup.positions[0], -1, laser=False))


def test_pure_bookkeeping(setup):
    assert setup.positions[:6] == (0, 2, 4, 6, 8, 9)
    assert ls.step_index(0) == 1
    rows = [{"microstep": m} for m in setup.positions[:3]]
    assert ls.resume_point(rows, setup.positions, Path("m.json")) == 3
    with pytest.raises(UserError, match="not this rig's schedule"):
        ls.resume_point([{"microstep": 1}], setup.positions, Path("m.json"))
    assert ls.needed_bytes((1024, 768), 10) > 10 * 1024 * 768


# ---- bad input: real subprocesses ----------------------------------------------------------


def motor_state(path: Path) -> Path:
    """A state file as sim-pc1 --motor-state writes it (motor at 0, laser off)."""
    path.write_text(json.dumps({"motions": [], "laser": [[0.0, False]], "triggers": []}))
    return path


def scan_cli(setup: Setup, state: Path, port: str, out: Path, *extra: str):
    return run_cli("scan", "--source", f"synth-scan:beams@{state}", "--serial", port,
                   "--out", str(out), "--rig", str(setup.rig_path), "--camera",
                   str(setup.camera_file), "--laser", str(setup.laser_file),
                   "--pc1-timeout", "1", *extra)


@pytest.fixture
def silent_pty():
    """A pty no PC1 answers on."""
    master, slave = os.openpty()
    yield os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_pc1_absent_is_one_line(setup, tmp_path, silent_pty):
    proc = scan_cli(setup, motor_state(tmp_path / "m.json"), silent_pty, tmp_path / "scan")
    assert_one_line_error(proc, "PC1 absent", silent_pty)
    assert not (tmp_path / "scan").exists()


def test_another_scan_in_the_output_is_refused(setup, reference, tmp_path, silent_pty):
    proc = scan_cli(setup, motor_state(tmp_path / "m.json"), silent_pty, reference[0])
    assert_one_line_error(proc, str(reference[0]), "another scan", "--resume")
    proc = scan_cli(setup, tmp_path / "m.json", silent_pty, reference[0], "--resume")
    assert_one_line_error(proc, "complete", "nothing to resume")
    proc = scan_cli(setup, tmp_path / "m.json", silent_pty, tmp_path / "none", "--resume")
    assert_one_line_error(proc, "no scan to resume")


def test_camera_of_another_size_is_refused(setup, tmp_path, silent_pty):
    cam = setup.renderer.scene.camera
    small = CameraModel((640, 480), cam.camera_matrix, cam.dist_coeffs)
    save_camera(small, tmp_path / "small.yaml")
    proc = run_cli("scan", "--source", f"synth-scan:beams@{motor_state(tmp_path / 'm.json')}",
                   "--serial", silent_pty, "--out", str(tmp_path / "scan"), "--camera",
                   str(tmp_path / "small.yaml"), "--no-process")
    assert_one_line_error(proc, "small.yaml", "640x480", "1024x768")


def test_full_disk_is_refused_before_the_first_step(setup, small_fs, tmp_path, silent_pty):
    fill_fs(small_fs, 64 * 1024)
    proc = scan_cli(setup, motor_state(tmp_path / "m.json"), silent_pty, small_fs / "scan")
    assert_one_line_error(proc, "MB free", "needs about")
    assert not (small_fs / "scan").exists()


# ---- two processes from the shell: faults, SIGKILL, resume ----------------------------------


def kill_and_resume(setup: Setup, rig_path: Path, frames: int, tmp: Path, *, kill_at: int,
                    faults: list[str], sig: int = signal.SIGKILL) -> Path:
    """``sim-pc1`` with ``faults`` and ``scan`` (sent ``sig`` once ``kill_at`` frames are in
    the manifest, then resumed); returns the scan directory."""
    link, state, out = tmp / "pc1", tmp / "motor.json", tmp / "scan"
    sim = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link), "--motor-state",
         str(state), "--quiet", *faults, "--summary", str(tmp / "sim.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_until(lambda: link.exists() and state.exists(), 20)
        cmd = [sys.executable, "-m", "dozervision", "scan", "--source",
               f"synth-scan:beams@{state}", "--serial", str(link), "--out", str(out), "--rig",
               str(rig_path), "--camera", str(setup.camera_file), "--laser",
               str(setup.laser_file), "--ack-timeout", "0.3", "--max-retries", "12"]
        first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def listed() -> int:
            try:
                return len(json.loads((out / "manifest.json").read_text())["frames"])
            except (OSError, ValueError):
                return 0

        assert wait_until(lambda: listed() >= kill_at or first.poll() is not None, 120)
        first.send_signal(sig)
        first.wait(20)
        err = first.stderr.read()
        if sig == signal.SIGKILL:
            assert first.returncode == -signal.SIGKILL, err
        else:  # Ctrl-C: one line, exit 130, the manifest says so
            assert first.returncode == 130 and err.strip() == "dozervision: interrupted", err
            ended = read_scan(out).manifest["live"]["sessions"][-1]["ended"]
            assert ended == "interrupted"
        assert not read_scan(out).complete
        proc = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert f"(resumed at frame {listed_before(out)})" in proc.stdout
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=20)
    return out


def listed_before(out: Path) -> int:
    return read_scan(out).manifest["live"]["sessions"][-1]["first_frame"]


def test_two_processes_faults_kill_and_resume(setup, reference, tmp_path):
    kill_at = random.Random().randint(3, FRAMES - 4)
    out = kill_and_resume(setup, setup.rig_path, FRAMES, tmp_path, kill_at=kill_at, faults=[
        "--drop-rx", "0.05", "--drop-tx", "0.05", "--dup-ack", "0.05", "--close-after", "2.5",
        "--close-for", "2"])
    s = read_scan(out)
    assert s.complete and len(s.manifest["live"]["sessions"]) == 2
    assert s.manifest["live"]["sessions"][1]["first_frame"] >= kill_at
    assert frames_of(out) == frames_of(reference[0])
    a, b = load_npz(reference[0] / "heightmap.npz"), load_npz(out / "heightmap.npz")
    assert np.array_equal(a.height_mm, b.height_mm, equal_nan=True)
    sim = json.loads((tmp_path / "sim.json").read_text())
    assert len(sim["port_closed"]) == 1 and sim["scans"]["started"] >= 2


def test_ctrl_c_then_resume(setup, reference, tmp_path):
    out = kill_and_resume(setup, setup.rig_path, FRAMES, tmp_path, kill_at=5, faults=[],
                          sig=signal.SIGINT)
    assert read_scan(out).manifest["live"]["approach_usteps"] == APPROACH  # the rig file's
    assert frames_of(out) == frames_of(reference[0])
    a, b = load_npz(reference[0] / "heightmap.npz"), load_npz(out / "heightmap.npz")
    assert np.array_equal(a.height_mm, b.height_mm, equal_nan=True)


@pytest.mark.slow
def test_275_frames_under_faults_equal_a_fault_free_scan(setup, tmp_path):
    """The figure of docs/live-scan.md: the rig's whole schedule, 5 % of the frames dropped
    each way, duplicated acknowledgements, a 2 s link drop, SIGKILL at a random frame, resume:
    exactly the frames and height map of a fault-free scan."""
    rig_path = rig_file(tmp_path, 275, 60)  # the packaged schedule, the tests' approach
    rig = load_rig(rig_path)
    emu = Emulator()
    try:
        ref = ls.LiveScanOptions(out=tmp_path / "ref", rig=rig, rig_path=None,
                                 camera_file=setup.camera_file, laser_file=setup.laser_file,
                                 port=emu.port.path, approach_usteps=APPROACH, jobs=1)
        cam = LiveScanCamera(setup.renderer, emu.truth)
        clock = ls.AckClock()
        with Link(emu.port.path, on_message=clock.on_message) as link:
            ls.run_live_scan(cam, link, clock, ref)
    finally:
        emu.stop()
    kill_at = random.Random().randint(30, 240)
    (tmp_path / "f").mkdir()
    out = kill_and_resume(setup, rig_path, 275, tmp_path / "f", kill_at=kill_at, faults=[
        "--drop-rx", "0.05", "--drop-tx", "0.05", "--dup-ack", "0.05", "--close-after", "6",
        "--close-for", "2"])
    s = read_scan(out)
    sim = json.loads((tmp_path / "f" / "sim.json").read_text())
    keys = ("first_frame", "frames", "retries", "duplicates", "stale_dropped")
    sessions = [{k: v.get(k) for k in keys} for v in s.manifest["live"]["sessions"]]
    print(f"\n275-frame scan, killed at frame >= {kill_at}: sessions {sessions}, "
          f"PC1 steps {sim['steps']}, injected drops rx {sim['rx']['injected_drops']} tx "
          f"{sum(sim['tx']['injected_drops'].values())}, port closed {sim['port_closed']}")
    assert s.complete and len(s.frames) == 275
    assert [f.microstep for f in s.frames] == list(ls.frame_positions(rig))
    assert frames_of(out) == frames_of(tmp_path / "ref")
    a, b = load_npz(tmp_path / "ref" / "heightmap.npz"), load_npz(out / "heightmap.npz")
    assert np.array_equal(a.height_mm, b.height_mm, equal_nan=True)


def test_a_camera_without_driver_timestamps_counts_its_frames_as_older(tmp_path):
    """SourceCamera: the driver's buffer time when given, else arrival minus 4 periods."""
    import cv2

    from dozervision.tracking.sources import open_source

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.full((4, 6), i, np.uint8))
    (tmp_path / "timestamps.csv").write_text("file,t_s\nf0.png,10.0\nf1.png,10.5\nf2.png,11\n")
    cam = ls.SourceCamera(open_source(str(tmp_path)), fps=20.0, buffered=4)
    assert cam.size == (6, 4)
    assert cam.grab() == pytest.approx(10.0 - 0.2)
    assert cam.retrieve(0)[0, 0] == 0
    assert cam.grab() == pytest.approx(10.3) and cam.retrieve(1)[0, 0] == 1
    cam.close()


def test_unwritable_output_is_refused_before_the_first_step(setup, readonly_dir, tmp_path,
                                                            silent_pty):
    mnt, make_readonly = readonly_dir
    make_readonly()
    proc = scan_cli(setup, motor_state(tmp_path / "m.json"), silent_pty, mnt / "scan")
    assert_one_line_error(proc, str(mnt / "scan"), "not writable")
    assert not (mnt / "scan").exists()
