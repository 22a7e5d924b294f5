"""The PC1 emulator talking to a Link over a pty: in process (dozervision.link.pc1_emulator in a
thread), and as ``dozervision sim-pc1``, a real subprocess on a pty it creates."""

from __future__ import annotations

import io
import json
import os
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import assert_one_line_error, fill_fs, run_cli, wait_until

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.pc1_emulator import Pc1Emulator, PtyPort, run_pc1_emulator
from dozervision.link.pc1_model import Pc1Options
from dozervision.link.serial_link import FrameLog, Link, StepRefused, monotonic_us


class Sim:
    """A running ``python -m dozervision sim-pc1 --pty LINK ...``."""

    def __init__(self, tmp: Path, *args: str) -> None:
        self.link = tmp / "pc1"
        self.summary_path = tmp / "summary.json"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(self.link),
             "--summary", str(self.summary_path), *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        r, _, _ = select.select([self.proc.stdout], [], [], 20)
        assert r, "sim-pc1 did not start"
        self.ready_line = self.proc.stdout.readline()
        assert "PC1 emulator on" in self.ready_line and str(self.link) in self.ready_line, (
            self.ready_line, self.proc.stderr.read() if self.proc.poll() is not None else "")
        assert self.link.is_symlink()

    def stop(self) -> None:
        """End the run now (SIGTERM: the emulator writes its summary and exits)."""
        self.proc.terminate()
        self.proc.wait(10)

    def finish(self, timeout_s: float = 20) -> dict:
        out, err = self.proc.communicate(timeout=timeout_s)
        assert self.proc.returncode == 0, err
        assert "Traceback" not in err, err
        self.stdout = self.ready_line + out
        assert "sim-pc1 summary" in out
        assert not self.link.exists()  # the symlink is removed at exit
        return json.loads(self.summary_path.read_text())


def pose(frame: int) -> p.Pose:
    return p.Pose(monotonic_us(), 0, frame, 500.0, 250.0, 600.0, 255.0, 1.5, -35.25, 750.0,
                  p.PoseStatus.TRACKED)


def publish_for(link: Link, seconds: float, rate_hz: float = 100.0, first: int = 0) -> tuple[
        int, float]:
    """Publish poses at ``rate_hz`` for ``seconds``; (frames published, slowest call s)."""
    t0 = time.monotonic()
    k = slowest = 0
    while True:
        t_next = t0 + k / rate_hz
        now = time.monotonic()
        if t_next - t0 >= seconds:
            return k, slowest
        if t_next > now:
            time.sleep(t_next - now)
        a = time.perf_counter()
        link.publish_pose(pose(first + k), arrival_s=time.monotonic())
        slowest = max(slowest, time.perf_counter() - a)
        k += 1


def test_emulator_loop_in_process_against_a_link_over_a_pty(tmp_path):
    port = PtyPort(tmp_path / "pc1")
    out = io.StringIO()
    log = FrameLog(tmp_path / "sim.jsonl")
    emu = Pc1Emulator(port, Pc1Options(move_time_s=0.01, duration_s=30), log=log, out=out)
    result: dict = {}
    th = threading.Thread(target=lambda: result.update(emu.run()))
    th.start()
    try:
        with Link(str(tmp_path / "pc1")) as link:
            assert link.wait_for_pc1(3.0) is not None
            link.scan_ctrl(9, p.ScanCommand.START)
            done = link.request_step(9, 0, 12)
            assert (done.status, done.actual_position_usteps) == (p.StepStatus.OK, 12)
            again = link.request_step(9, 0, 12)
            assert (again.status, again.actual_position_usteps) == (p.StepStatus.DUPLICATE, 12)
            n, _ = publish_for(link, 0.3)
            assert link.flush()
            time.sleep(0.1)
            hb = link.pc1
        # the link is closed: nothing more is sent; PC1 reads what is still in flight
        st = link.stats()
        time.sleep(0.2)
        emu.request_stop()
        th.join(5)
    finally:
        emu.request_stop()
        th.join(5)
        port.close()
        log.close()
    assert not th.is_alive() and not (tmp_path / "pc1").exists()
    s = result
    assert s["steps"]["ok"] == 1 and s["steps"]["duplicate"] == 1
    assert s["stepper_position_usteps"] == 12 and s["scans"]["started"] == 1
    assert (hb.state, hb.stepper_position_usteps, hb.last_scan_frame) == (
        p.RigState.SCANNING, 12, 0)
    assert s["pose"]["received"] == st.sent["POSE"] == n - st.poses_superseded
    assert s["rx"]["frame_errors"] == 0 and s["rx"]["seq_gaps"] == 0
    assert s["tx"]["frames"]["STEP_DONE"] == 2 == st.received["STEP_DONE"]
    assert s["pc2"]["heartbeats"] == st.sent["HEARTBEAT"] >= 1
    text = out.getvalue()
    assert "PC1 emulator on" in text and "moved to 12 usteps" in text
    assert "DUPLICATE, not moved" in text and "SCAN_CTRL scan 9 START" in text
    lines = [json.loads(x) for x in (tmp_path / "sim.jsonl").read_text().splitlines()]
    assert sum(r["dir"] == "rx" for r in lines) == sum(s["rx"]["frames"].values())
    assert sum(r["dir"] == "tx" for r in lines) == sum(s["tx"]["frames"].values())


def test_run_pc1_emulator_writes_and_prints_the_summary(tmp_path):
    out = io.StringIO()
    with pytest.raises(UserError, match="does not exist"):  # checked before the port is taken
        run_pc1_emulator(Pc1Options(duration_s=0.5), pty_link=tmp_path / "pc1",
                         summary_path=tmp_path / "s" / "sum.json", out=out)
    assert not (tmp_path / "pc1").exists()
    (tmp_path / "s").mkdir()
    s = run_pc1_emulator(Pc1Options(duration_s=0.5, heartbeat_hz=10.0, quiet=True),
                         pty_link=tmp_path / "pc1", summary_path=tmp_path / "s" / "sum.json",
                         out=out)
    assert json.loads((tmp_path / "s" / "sum.json").read_text()) == s
    assert s["duration_s"] == pytest.approx(0.5, abs=0.1)
    assert 3 <= s["tx"]["frames"]["HEARTBEAT"] <= 6  # nobody reads: the pty buffers them
    text = out.getvalue()
    assert text.startswith("sim-pc1: PC1 emulator on ") and "sim-pc1 summary (0.5 s on" in text
    assert "sent HEARTBEAT" in text and not (tmp_path / "pc1").exists()


def test_options_and_one_line_errors(tmp_path):
    proc = run_cli("sim-pc1", "--help")
    assert proc.returncode == 0
    for opt in ("--port", "--pty", "--move-time", "--drop-rx", "--corrupt-tx", "--ack-delay",
                "--close-for", "--close-after", "--duration", "--summary", "--log", "--quiet",
                "--pc2-lost", "--no-trigger-line"):
        assert opt in proc.stdout
    assert_one_line_error(run_cli("sim-pc1", "--pty", str(tmp_path / "l"), "--close-for", "1"),
                          "--close-after and --close-for go together")
    assert_one_line_error(run_cli("sim-pc1", "--pty", "--close-for", "1", "--close-after", "1"),
                          "needs a LINK path")
    assert_one_line_error(run_cli("sim-pc1", "--port", str(tmp_path / "none")),
                          "cannot open serial port", "none")
    (tmp_path / "file").write_text("x")
    assert_one_line_error(run_cli("sim-pc1", "--pty", str(tmp_path / "file")),
                          "not a symlink")
    proc = run_cli("sim-pc1", "--pty", "--drop-rx", "1.5")
    assert proc.returncode == 2 and "fraction" in proc.stderr and "Traceback" not in proc.stderr


def test_clean_soak_100hz_zero_losses(tmp_path):
    """5 s of 100 Hz POSE + heartbeats both ways over a clean pty: nothing lost."""
    sim = Sim(tmp_path, "--duration", "20", "--quiet", "--log", str(tmp_path / "sim.jsonl"))
    with Link(str(sim.link)) as link:
        assert link.wait_for_pc1(2.0) is not None
        n, _ = publish_for(link, 5.0)
        assert link.flush()
        time.sleep(0.1)
        st = link.stats()
        sim.stop()  # while the link listens, so both sides count the same frames
    s = sim.finish()
    # a loop running late on a loaded machine can offer two poses to one free line: the older
    # is superseded (never written): that is latest-wins, not a loss (how long a call takes,
    # and how many are superseded at 100 Hz: benchmarks/bench_link.py)
    sup = st.poses_superseded
    assert st.poses_published == n and st.sent["POSE"] == n - sup and sup < n / 2
    rx = s["rx"]
    assert rx["frames"]["POSE"] == n - sup and s["pose"]["frames_skipped"] == sup
    assert s["pose"]["backwards"] == 0 and (s["pose"]["first_frame"], s["pose"]["last_frame"]) \
        == (0, n - 1)
    assert rx["frame_errors"] == 0 and rx["seq_gaps"] == 0 and rx["seq_resets"] == 0
    assert rx["frames"]["HEARTBEAT"] == st.sent["HEARTBEAT"] == s["pc2"]["heartbeats"]
    assert s["pc2"]["heartbeats"] >= 5 * 5 - 1 and s["pc2"]["link_lost"] == 0
    assert st.decoder.frame_errors == 0 and st.decoder.seq_gaps == 0
    assert st.received["HEARTBEAT"] >= 25
    assert 0 <= s["tx"]["frames"]["HEARTBEAT"] - st.received["HEARTBEAT"] <= 1  # in flight
    assert st.link_lost == 0 and st.pc1.sender == p.Node.PC1
    assert st.pc1.state == p.RigState.TRACKING and st.pc1.rx_seq_gaps == 0
    assert s["pose"]["age_ms_p99"] >= 0  # the figure: benchmarks/bench_link.py
    lines = [json.loads(x) for x in (tmp_path / "sim.jsonl").read_text().splitlines()]
    assert sum(r["dir"] == "rx" for r in lines) == sum(rx["frames"].values())
    assert sum(r["dir"] == "tx" for r in lines) == sum(s["tx"]["frames"].values())


def test_faults_are_counted_on_both_sides_and_steps_run_once(tmp_path):
    sim = Sim(tmp_path, "--duration", "20", "--quiet", "--seed", "4", "--move-time", "0.005",
              "--drop-rx", "0.05", "--corrupt-rx", "0.05", "--drop-tx", "0.15",
              "--corrupt-tx", "0.1", "--log", str(tmp_path / "sim.jsonl"))
    statuses = []
    with Link(str(sim.link), ack_timeout_s=0.1) as link:
        assert link.wait_for_pc1(3.0) is not None
        stop = threading.Event()

        def poses() -> None:
            k = 0
            while not stop.is_set():
                link.publish_pose(pose(k))
                k += 1
                time.sleep(0.01)

        th = threading.Thread(target=poses)
        th.start()
        try:
            link.scan_ctrl(7, p.ScanCommand.START)
            for k in range(40):
                statuses.append(link.request_step(7, k, 2 * k, timeout_s=3.0).status)
            time.sleep(0.5)
        finally:
            stop.set()
            th.join()
        last_hb = link.pc1
        st = link.stats()
        sim.stop()  # while the link listens, so both sides count the same frames
    s = sim.finish()
    # every step done exactly once by the stepper, whatever got lost on the way
    assert set(statuses) <= {p.StepStatus.OK, p.StepStatus.DUPLICATE}
    assert s["steps"]["ok"] == 40 and s["stepper_position_usteps"] == 78
    assert s["last_scan_frame"] == 39 and s["steps"]["out_of_seq"] == 0
    assert statuses.count(p.StepStatus.DUPLICATE) >= 1 and s["steps"]["duplicate"] >= 1
    assert st.step_retries >= 1 and last_hb.last_scan_frame >= 0
    # PC1's side: what was injected on reception shows as errors and sequence gaps
    rx = s["rx"]
    injected_rx = rx["injected_drops"] + rx["injected_corruptions"]
    assert injected_rx > 10
    assert rx["frame_errors"] >= rx["injected_corruptions"]
    assert injected_rx - 4 <= rx["seq_gaps"] <= injected_rx
    # PC2's side: what PC1 dropped or corrupted on sending
    tx = s["tx"]
    dropped, corrupted = sum(tx["injected_drops"].values()), sum(
        tx["injected_corruptions"].values())
    # how many frames PC1 sends depends on timing (heartbeats, retries), so the injected
    # counts vary from run to run; what must hold is that every one is accounted for below
    assert dropped >= 1 and corrupted >= 1
    assert st.decoder.frame_errors >= corrupted
    assert dropped + corrupted - 3 <= st.decoder.seq_gaps <= dropped + corrupted
    lines = [json.loads(x) for x in (tmp_path / "sim.jsonl").read_text().splitlines()]
    assert sum(r.get("fault") == "dropped" for r in lines) == dropped
    assert sum(r.get("fault") == "corrupted" for r in lines) == corrupted


def test_duplicate_out_of_seq_and_scan_control(tmp_path):
    sim = Sim(tmp_path, "--duration", "3", "--move-time", "0.05", "--ack-delay", "0.02",
              "--max-step", "100")
    with Link(str(sim.link)) as link:
        assert link.wait_for_pc1(3.0) is not None
        link.scan_ctrl(1, p.ScanCommand.START)
        link.scan_ctrl(1, p.ScanCommand.LASER_ON)
        t0 = time.monotonic()
        assert link.request_step(1, 0, 10).status == p.StepStatus.OK
        assert time.monotonic() - t0 >= 0.07  # move time + ack delay
        again = link.request_step(1, 0, 10)
        assert (again.status, again.actual_position_usteps) == (p.StepStatus.DUPLICATE, 10)
        skip = link.request_step(1, 2, 30)
        assert (skip.status, skip.actual_position_usteps) == (p.StepStatus.OUT_OF_SEQ, 10)
        assert link.request_step(1, 1, 20).status == p.StepStatus.OK
        assert link.request_step(2, 5, 50).status == p.StepStatus.OK  # a new scan: any index
        with pytest.raises(StepRefused, match="OUT_OF_RANGE"):
            link.request_step(2, 6, 151)  # farther than --max-step
        link.scan_ctrl(2, p.ScanCommand.END)
        publish_for(link, 0.5, rate_hz=50)
        time.sleep(0.4)
        hb = link.pc1
    s = sim.finish()
    assert (hb.stepper_position_usteps, hb.last_scan_frame) == (50, 5)
    assert s["steps"]["ok"] == 3 and s["steps"]["duplicate"] == 1
    assert s["steps"]["out_of_seq"] == 1 and s["stepper_position_usteps"] == 50
    assert s["steps"]["out_of_range"] == 1
    assert s["scans"] == {"started": 1, "ended": 1, "aborted": 0, "hw_trigger": 0,
                          "refused": 0} and s["laser_on"]
    out = sim.stdout
    assert "DUPLICATE, not moved" in out and "OUT_OF_SEQ" in out and "POSE frame" in out
    assert "SCAN_CTRL scan 1 START" in out and "moved to 50 usteps" in out


@pytest.mark.skipif(not os.path.exists("/dev/ptmx"), reason="needs ptys")
def test_port_closed_for_2s_link_reconnects_by_itself(tmp_path):
    sim = Sim(tmp_path, "--duration", "5.5", "--quiet", "--close-after", "1.2",
              "--close-for", "2")
    with Link(str(sim.link)) as link:
        assert link.wait_for_pc1(3.0) is not None
        n, _ = publish_for(link, 4.5)
        assert link.link_up and link.pc1.uptime_ms > 3000  # relearned after the reconnect
    st = link.stats()
    s = sim.finish()
    assert st.port_lost == 1 and st.reconnects == 1
    assert st.link_lost >= 1  # (more if a heartbeat is late on a loaded machine)
    assert st.open_failures >= 1
    # ~2 s of 100 Hz poses had nowhere to go (the caller kept going while the port was gone)
    assert st.poses_superseded >= 150 and st.poses_superseded == n - st.sent["POSE"]
    assert st.poses_published == n
    assert len(s["port_closed"]) == 1 and s["port_closed"][0]["for_s"] >= 1.9
    # PC1's counters show the gap: silence, a jump in the frame numbers, PC2 lost
    assert s["rx"]["longest_silence_s"] >= 1.9
    assert s["pose"]["max_frame_jump"] >= 150 and s["pose"]["backwards"] == 0
    assert s["pose"]["received"] + s["pose"]["frames_skipped"] == n - s["pose"]["first_frame"]
    assert s["pc2"]["link_lost"] >= 1
    assert s["pose"]["last_frame"] == n - 1
    assert "fault: port closed for 2 s" in sim.stdout and "port open again" in sim.stdout


def test_a_second_emulator_on_the_same_link_is_refused(tmp_path):
    first = Sim(tmp_path, "--duration", "6", "--quiet")
    target = os.readlink(first.link)
    proc = run_cli("sim-pc1", "--pty", str(first.link), "--duration", "1")
    assert_one_line_error(proc, f"{first.link} is in use", target)
    assert proc.stdout == ""  # it never started
    assert os.readlink(first.link) == target  # the first one's link is untouched
    with Link(str(first.link)) as link:  # and still works
        assert link.wait_for_pc1(3.0) is not None
    first.stop()
    first.finish()
    # a stale link (its emulator was killed: the pty is gone) is taken over
    stale = tmp_path / "stale"
    os.symlink("/dev/pts/999999", stale)
    s = run_pc1_emulator(Pc1Options(duration_s=0.2, quiet=True), pty_link=stale,
                         out=io.StringIO())
    assert s["duration_s"] >= 0.2 and not stale.exists()


def test_log_that_cannot_be_written_is_one_line(tmp_path, readonly_dir):
    ro, make_readonly = readonly_dir
    make_readonly()
    proc = run_cli("sim-pc1", "--pty", str(tmp_path / "pc1"), "--duration", "1",
                   "--log", str(ro / "pc1.jsonl"))
    # refused before the port is taken (dozervision.outputs.check_outputs)
    assert_one_line_error(proc, f"{ro / 'pc1.jsonl'}: the directory {ro} is not writable")
    assert proc.stdout == "" and not (tmp_path / "pc1").exists()
    if os.path.exists("/dev/full"):  # a device: never written over, refused in one line
        proc = run_cli("sim-pc1", "--pty", "--duration", "1", "--log", "/dev/full")
        assert_one_line_error(proc, "/dev/full: is not a regular file")


def test_log_that_fills_the_disk_during_the_run_is_one_line(tmp_path, small_fs):
    fill_fs(small_fs, leave_bytes=8192)
    log = small_fs / "pc1.jsonl"
    proc = run_cli("sim-pc1", "--pty", str(tmp_path / "pc1"), "--duration", "30",
                   "--heartbeat-hz", "200", "--log", str(log))
    assert_one_line_error(proc, f"{log}: cannot write the frame log (no space left on the "
                                "device)")
    lines = log.read_text().splitlines()  # what was written before is whole
    assert lines and all(json.loads(line)["dir"] in ("rx", "tx", "event") for line in lines)
    assert json.loads(lines[0])["event"] == "log_open"  # the write that proved it writable
    assert "sim-pc1 summary" in proc.stdout  # the run ended, with its summary
    assert not (tmp_path / "pc1").exists()


def test_hw_trigger_scan_over_the_emulator(tmp_path):
    sim = Sim(tmp_path, "--duration", "10", "--move-time", "0.005")
    start = p.ScanCtrl.hw_trigger_start(
        3, start_position_usteps=-20, frames=30, coarse_frames=10, coarse_step_usteps=2,
        fine_step_usteps=1, frame_period_ms=10, exposure_us=2000)
    with Link(str(sim.link)) as link:
        assert link.wait_for_pc1(3.0) is not None
        link.send(start)
        assert wait_until(lambda: link.stats().scan_frames == 31, 5.0)
        with pytest.raises(StepRefused, match="BAD_STATE"):
            link.request_step(3, 0, 0)  # PC1 steps by itself in this mode
        link.scan_ctrl(3, p.ScanCommand.END)
        frames = link.take_scan_frames()
        assert link.flush()
        time.sleep(0.3)
        hb = link.pc1
        sim.stop()
    s = sim.finish()
    assert [(f.frame_index, f.actual_position_usteps) for f in frames] == list(
        enumerate(start.frame_positions()))
    assert all(f.status == p.StepStatus.OK and f.scan_id == 3 for f in frames)
    assert s["frames_triggered"] == 31 and s["scans"]["hw_trigger"] == 1
    assert s["scans"]["ended"] == 1 and s["steps"]["bad_state"] == 1
    assert hb.last_scan_frame == 30 and hb.stepper_position_usteps == start.frame_positions()[-1]
    assert "trigger scan 3 frame 0 at -20 usteps, laser off" in sim.stdout
    assert "trigger scan 3 frame 30 at 19 usteps, laser on" in sim.stdout
