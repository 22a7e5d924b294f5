"""Benchmark: the live scan (``dozervision scan``) against the PC1 emulator over a pty.

PC1 is ``dozervision sim-pc1`` in its own process (as PC1 is another computer), on a pty, with
``--motor-state`` for the synthetic scan camera, which runs in the scan's process.

(a) Per frame, the time on the critical path beyond capture and the stepper's move: from one
    image in memory to the start of the next capture (STEP_REQ, the emulator's move of
    ``--move-time`` s, STEP_DONE, the bookkeeping; median over the scan) minus the move time.
    Required <= 5 ms: encoding and writing the PNG and the manifest overlap the move, in the
    writer thread. Against, in the same run, capture alone: the synthetic camera's wait for a
    fresh exposure plus its rendering, as in the scan (median of ``--frames`` captures).
(b) The height map ready after the last frame: from the last image in memory to
    ``heightmap.npz`` written (the writer's last frames, SCAN_CTRL END, the manifest, the
    reprocess engine with ``--jobs`` workers). Required <= 2 s.

    python benchmarks/bench_scan.py                 # the rig's 275-frame schedule
    python benchmarks/bench_scan.py --frames 60     # a shorter schedule (a rig file copy)
    python benchmarks/bench_scan.py --no-process    # (a) without the height map's worker
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dozervision.config import load_rig
from dozervision.laser import live_scan as ls
from dozervision.link.pc1_emulator import MotorTruth
from dozervision.link.serial_link import Link
from dozervision.synth.live_camera import LiveScanCamera, write_truth_files
from dozervision.synth.scan import scan_renderer

RIG = Path(__file__).resolve().parents[1] / "dozervision" / "data" / "rig.toml"


def _rig(tmp: Path, frames: int | None) -> Path:
    if frames is None:
        return RIG
    text = re.sub(r"^frames = 275", f"frames = {frames}", RIG.read_text(), flags=re.M)
    text = re.sub(r"^coarse_frames = 60", f"coarse_frames = {min(60, frames)}", text,
                  flags=re.M)
    path = tmp / "rig.toml"
    path.write_text(text)
    return path


def _state_path(tmp: Path) -> Path:
    """The emulator's motor state file: in memory (/dev/shm) where there is one, so that the
    simulation's own channel does not wait for the disk the scan writes to."""
    shm = Path("/dev/shm")
    return shm / f"dozervision-bench-{os.getpid()}.json" if shm.is_dir() else tmp / "motor.json"


def capture_alone(cam: LiveScanCamera, n: int) -> float:
    """Median time of a capture as the scan does it (first exposure after now, rendered), s."""
    times = []
    for i in range(n):
        t0 = time.monotonic()
        while cam.grab() < t0:
            pass
        cam.retrieve(i)
        times.append(time.monotonic() - t0)
    return statistics.median(times)


def step_alone(port: str, n: int) -> float:
    """Median STEP_REQ -> STEP_DONE round trip of a bare link (no camera, no writer), s."""
    times = []
    with Link(port) as link:
        link.wait_for_pc1(5.0)
        for i in range(n):
            t0 = time.monotonic()
            link.request_step(0xFFFF, i, 1000 + i)
            times.append(time.monotonic() - t0)
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=None, help="schedule length (default 275)")
    ap.add_argument("--move-time", type=float, default=0.02, help="stepper move, s")
    ap.add_argument("--jobs", type=int, default=1, help="workers of a fallback reprocess")
    ap.add_argument("--no-process", action="store_true",
                    help="no height map (and no extraction during the scan): (a) alone")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmpname:
        tmp = Path(tmpname)
        rig_path = _rig(tmp, args.frames)
        rig = load_rig(rig_path)
        renderer = scan_renderer("beams", supersample=1)
        cam_file, laser_file = write_truth_files(renderer, tmp / "truth")
        link_path, state = tmp / "pc1", _state_path(tmp)
        sim = subprocess.Popen(
            [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link_path),
             "--motor-state", str(state), "--move-time", str(args.move_time), "--quiet"],
            stdout=subprocess.PIPE, text=True)
        r, _, _ = select.select([sim.stdout], [], [], 30)
        if not r or "PC1 emulator on" not in sim.stdout.readline():
            raise RuntimeError("sim-pc1 did not start")
        cam = LiveScanCamera(renderer, MotorTruth.follow(state))
        port = str(link_path)
        n = len(rig.laser.frame_microsteps())
        cap = capture_alone(cam, min(n, 60))
        rtt = step_alone(port, 40)
        clock = ls.AckClock()
        opts = ls.LiveScanOptions(out=tmp / "scan", rig=rig, rig_path=rig_path,
                                  camera_file=cam_file, laser_file=laser_file, port=port,
                                  jobs=args.jobs, process=not args.no_process)
        try:
            with Link(port, on_message=clock.on_message) as link:
                s = ls.run_live_scan(cam, link, clock, opts)
        finally:
            sim.terminate()
            sim.communicate(timeout=20)
            state.unlink(missing_ok=True)
        report = tmp / "scan" / "reprocess.json"
        phases = json.loads(report.read_text()) if report.is_file() else None
    assert s.between_ms is not None and s.per_frame_s is not None
    beyond = s.between_ms - args.move_time * 1000
    print(f"scan of {s.frames} frames, move time {args.move_time * 1000:.0f} ms; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"  capture alone (wait for a fresh exposure + render), median: {cap * 1000:.1f} ms")
    print(f"  a bare link's step (STEP_REQ -> STEP_DONE), median: {rtt * 1000:.2f} ms, "
          f"{(rtt - args.move_time) * 1000:.2f} ms beyond the move")
    print(f"  per frame in the scan: {s.per_frame_s * 1000:.1f} ms; image in memory -> next "
          f"capture, median: {s.between_ms:.2f} ms")
    print(f"  (a) critical path beyond capture and the move: {beyond:.2f} ms/frame "
          f"(required <= 5 ms) {'OK' if beyond <= 5 else 'FAIL'}; image in memory -> "
          f"STEP_REQ {s.critical_ms:.3f} ms")
    if s.ready_s is not None:
        print(f"  (b) height map ready {s.ready_s:.2f} s after the last frame (required <= 2 s)"
              f" {'OK' if s.ready_s <= 2 else 'FAIL'}")
        if phases is not None:
            print(f"      of which the map's own {phases['time_s']:.2f} s: "
                  f"{phases['time_phases_s']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
