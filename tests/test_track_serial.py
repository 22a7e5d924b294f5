"""The tracker publishing to the PC1 emulator over a real pseudo-terminal, faults injected."""

from __future__ import annotations

import contextlib
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import run_cli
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


def test_faults_are_counted_and_never_misread(tmp_path, sims):
    sim = Sim(tmp_path, "--quiet", "--drop-rx", "0.1", "--corrupt-rx", "0.1", "--seed", "3")
    sims.append(sim)
    log = tmp_path / "poses.csv"
    track(sim.link, log, "--max-frames", "80", "--no-realtime")
    summary = sim_summary(sim)
    rx, pose = summary["rx"], summary["pose"]
    assert len(read_pose_log(log)) == 80  # the tracker's own log is complete
    assert rx["injected_drops"] > 0 and rx["injected_corruptions"] > 0
    # every corrupted frame was rejected and counted; every lost one shows as a gap
    rejected = rx["crc_errors"] + rx["length_errors"] + rx["cobs_errors"] + rx["unknown_ids"]
    assert rejected >= 0.8 * rx["injected_corruptions"]
    assert rx["seq_gaps"] >= rx["injected_drops"]
    assert pose["backwards"] == 0 and pose["last_frame"] <= 79
    assert pose["received"] < 80


def test_pulling_the_link_for_2_s_while_tracking(tmp_path, sims):
    # the tracker needs a few seconds to start (the synthetic rig renders its floor first);
    # the port is closed 9 s after the emulator starts, for 2 s, while frames come at 16 Hz
    sim = Sim(tmp_path, "--quiet", "--close-after", "9", "--close-for", "2")
    sims.append(sim)
    log = tmp_path / "poses.csv"
    out = track(sim.link, log, "--max-frames", "200")  # 12.5 s at the rig's 16 Hz
    summary = sim_summary(sim)
    rows = read_pose_log(log)
    assert [r.frame for r in rows] == list(range(200))  # the tracker kept logging throughout
    assert sum(r.status != "lost" for r in rows) >= 199
    assert len(summary["port_closed"]) == 1
    pose = summary["pose"]
    assert pose["frames_skipped"] >= 16  # PC1 sees the gap ...
    assert pose["last_frame"] >= 190  # ... and the link came back by itself
    assert summary["rx"]["longest_silence_s"] >= 1.8
    assert "reconnects 0" not in out.stdout


def sim_summary(sim: Sim) -> dict:
    sim.stop()
    return sim.finish()
