"""The tracker publishing to the PC1 emulator over a real pseudo-terminal, faults injected."""

from __future__ import annotations

import contextlib
import json
import os
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import run_cli, wait_until
from test_sim_pc1 import Sim

from dozervision.tracking.poselog import read_pose_log


def track(port: Path, log: Path, *args: str) -> subprocess.CompletedProcess:
    proc = run_cli("track", "--source", "synth", "--serial", str(port), "--log", str(log), *args)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    return proc


@pytest.fixture
def sims() -> Iterator[list[Sim]]:
    """The emulators a test starts; any still running at its end (a failed assertion) is
    ended, so that a failure does not leave a sim-pc1 process behind."""
    started: list[Sim] = []
    yield started
    for sim in started:
        if sim.proc.poll() is None:
            with contextlib.suppress(Exception):
                sim.proc.kill()
                sim.proc.wait(10)


def test_every_pose_reaches_pc1_in_order(tmp_path, sims):
    sim = Sim(tmp_path, "--quiet")
    sims.append(sim)
    log = tmp_path / "poses.csv"
    out = track(sim.link, log, "--max-frames", "48")
    summary = sim_summary(sim)
    rows = read_pose_log(log)
    assert len(rows) == 48
    pose = summary["pose"]
    assert pose["received"] == 48 and pose["frames_skipped"] == 0 and pose["backwards"] == 0
    assert (pose["first_frame"], pose["last_frame"]) == (0, 47)
    assert summary["rx"]["crc_errors"] == 0 and summary["rx"]["seq_gaps"] == 0
    assert "serial link" in out.stdout and "superseded 0" in out.stdout


def _frames(path: Path, direction: str) -> list[dict]:
    """The frames of a JSON-lines link log in one direction ("tx" or "rx")."""
    recs = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in recs if r.get("dir") == direction]


def _on_the_wire(fields: dict) -> dict:
    """A sent frame's logged fields as they travel: floats rounded to float32."""
    return {k: struct.unpack("<f", struct.pack("<f", v))[0] if isinstance(v, float) else v
            for k, v in fields.items()}


def test_faults_are_counted_and_never_misread(tmp_path, sims):
    """Every frame PC1 accepted is one the tracker sent, field for field (no false accept:
    counted, must be 0); every injected corruption was rejected and counted."""
    pc1_log = tmp_path / "pc1.jsonl"
    sim = Sim(tmp_path, "--quiet", "--drop-rx", "0.1", "--corrupt-rx", "0.1", "--seed", "3",
              "--log", str(pc1_log))
    sims.append(sim)
    log, pc2_log = tmp_path / "poses.csv", tmp_path / "pc2.jsonl"
    track(sim.link, log, "--max-frames", "80", "--no-realtime", "--serial-log", str(pc2_log))
    summary = sim_summary(sim)
    rx, pose = summary["rx"], summary["pose"]
    assert len(read_pose_log(log)) == 80  # the tracker's own log is complete
    assert rx["injected_drops"] > 0 and rx["injected_corruptions"] > 0
    sent = {(r["msg"], r["seq"]): _on_the_wire(r["fields"]) for r in _frames(pc2_log, "tx")}
    received = _frames(pc1_log, "rx")
    assert len(received) > 0
    false_accepts = [r for r in received if sent.get((r["msg"], r["seq"])) != r["fields"]]
    assert false_accepts == []
    assert sum(r["msg"] == "POSE" for r in received) == pose["received"] < 80
    # every corrupted frame was rejected and counted; a flipped bit that makes a zero byte
    # splits its frame at a false delimiter into two rejected pieces, so one corruption may
    # count twice; every lost one shows as a gap
    rejected = rx["crc_errors"] + rx["length_errors"] + rx["cobs_errors"] + rx["unknown_ids"]
    assert 2 * rx["injected_corruptions"] >= rejected >= 0.8 * rx["injected_corruptions"]
    accepted = len(received)
    assert accepted + rejected + rx["injected_drops"] >= len(sent) - 2  # nothing else lost
    assert rx["seq_gaps"] >= rx["injected_drops"]
    assert pose["backwards"] == 0 and pose["last_frame"] <= 79


def test_pulling_the_link_for_2_s_while_tracking(tmp_path, sims):
    """The tracker is started first, on a port that does not exist yet; once its pose log shows
    it tracking, the emulator creates the port and closes it 2 s later for 2 s, while frames
    come at 16 Hz. Nothing depends on how long the tracker takes to start."""
    link, log = tmp_path / "pc1", tmp_path / "poses.csv"
    env = dict(os.environ)
    tracker = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "track", "--source", "synth", "--serial",
         str(link), "--log", str(log), "--max-frames", "200"],  # 12.5 s at the rig's 16 Hz
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert wait_until(lambda: _rows(log) >= 16, 120.0), tracker.stderr.read()
        rows_before = _rows(log)
        sim = Sim(tmp_path, "--quiet", "--close-after", "2", "--close-for", "2")
        sims.append(sim)
        out, err = tracker.communicate(timeout=300)
    finally:
        if tracker.poll() is None:
            tracker.kill()
            tracker.wait(10)
    assert tracker.returncode == 0 and "Traceback" not in err, err
    summary = sim_summary(sim)
    rows = read_pose_log(log)
    assert [r.frame for r in rows] == list(range(200))  # the tracker kept logging throughout
    assert sum(r.status != "lost" for r in rows) >= 199
    assert rows_before < 150  # the port was pulled while the tracker was running
    assert len(summary["port_closed"]) == 1
    pose = summary["pose"]
    assert pose["frames_skipped"] >= 16  # PC1 sees the gap ...
    assert pose["last_frame"] >= 190  # ... and the link came back by itself
    assert summary["rx"]["longest_silence_s"] >= 1.8
    assert "reconnects 0" not in out


def _rows(log: Path) -> int:
    """Rows in a pose log being written (its header aside)."""
    return max(0, len(log.read_text().splitlines()) - 1) if log.exists() else 0


def sim_summary(sim: Sim) -> dict:
    sim.stop()
    return sim.finish()
