"""Benchmark: what PROFILE adds to a live `dozervision track` frame, over a pseudo-terminal.

`dozervision track --source synth` runs as a subprocess with ``--serial`` on a pseudo-terminal,
twice in one run: without a height map (POSE only) and with ``--heightmap`` (POSE, then
PROFILE). A second process reads the terminal's other end and stamps, on the same
``time.monotonic()`` clock, the moment each frame's last byte arrives there. A message's
``capture_time_us`` is its frame's arrival at the session (the synthetic source is not a
camera), so the latency of a message is frame arrival -> its last byte written and read at the
far end. Reported: median and p99 over ``--frames`` frames of POSE without a map, POSE and
PROFILE with one, and what the height map adds (PROFILE with it against POSE without it).

    python benchmarks/bench_track_profile.py               # 1,000 frames at 40 Hz, ~1 min
    python benchmarks/bench_track_profile.py --frames 300
"""

from __future__ import annotations

import argparse
import json
import os
import select
import statistics
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path

import numpy as np


def _reader(fd: int) -> int:
    """Read the terminal's other end until stdin closes; print one JSON line of
    [name, frame, capture_time_us, arrived_us] per POSE and PROFILE."""
    from dozervision.link.protocol import Decoder, Pose, Profile

    decoder = Decoder()
    seen = []
    stdin = sys.stdin.fileno()
    while True:
        ready, _, _ = select.select([fd, stdin], [], [], 1.0)
        if fd in ready:
            data = os.read(fd, 65536)
            now_us = time.monotonic_ns() // 1000
            for msg in decoder.feed(data):
                if isinstance(msg, (Pose, Profile)):
                    seen.append([msg.NAME, msg.frame, msg.capture_time_us, now_us])
        if stdin in ready and not os.read(stdin, 1024):
            break
    print(json.dumps(seen))
    return 0


def _write_map(path: Path) -> Path:
    from dozervision.laser.heightmap import HeightMap
    from dozervision.laser.heightmap_files import save_npz

    rng = np.random.default_rng(4)
    x = (np.arange(600) + 0.5) * 2.0
    y = -500 + (np.arange(250) + 0.5) * 2.0
    h = 10 + rng.normal(0, 1, (250, 600))
    save_npz(HeightMap(h, x, y, np.ones(h.shape, int), np.zeros(h.shape, bool), 2.0), path)
    return path


def _run(frames: int, fps: float, heightmap: Path | None) -> list[list]:
    """One `track` run on a fresh pseudo-terminal; the messages its far end read."""
    master, slave = os.openpty()
    tty.setraw(master)
    port = os.ttyname(slave)
    reader = subprocess.Popen([sys.executable, __file__, "--reader", str(master)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                              pass_fds=(master,))
    cmd = [sys.executable, "-m", "dozervision", "track", "--source", "synth", "--max-frames",
           str(frames), "--fps", str(fps), "--realtime", "--serial", port, "--quiet"]
    if heightmap is not None:
        cmd += ["--heightmap", str(heightmap)]
    try:
        proc = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            print(f"  ({' '.join(cmd[2:])}: exit {proc.returncode}: {proc.stderr.strip()})")
        time.sleep(0.5)  # the last bytes reach the reader
    finally:
        out, _ = reader.communicate("", timeout=60)
        os.close(master)
        os.close(slave)
    return json.loads(out)


def _latencies(seen: list[list], name: str) -> list[float]:
    """Per frame (first copy), ms from the frame's arrival to the message's last byte read."""
    first = {}
    for kind, frame, cap_us, now_us in seen:
        if kind == name and frame not in first:
            first[frame] = (now_us - cap_us) / 1e3
    return sorted(first.values())


def _stat(lat: list[float]) -> str:
    if not lat:
        return "none received"
    p99 = lat[int(0.99 * (len(lat) - 1))]
    return f"median {statistics.median(lat):.3f} ms, p99 {p99:.3f} ms ({len(lat)} frames)"


def main() -> int:
    if len(sys.argv) == 3 and sys.argv[1] == "--reader":
        return _reader(int(sys.argv[2]))
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--fps", type=float, default=40.0, help="frame rate of the source, Hz")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        pre = _write_map(Path(tmp) / "pre.npz")
        without = _run(args.frames, args.fps, None)
        with_map = _run(args.frames, args.fps, pre)
    pose0 = _latencies(without, "POSE")
    pose1, prof1 = _latencies(with_map, "POSE"), _latencies(with_map, "PROFILE")
    print(f"track --source synth, {args.frames} frames at {args.fps:g} Hz, serial on a "
          "pseudo-terminal; frame arrival -> last byte read at the far end")
    print(f"  without --heightmap: POSE    {_stat(pose0)}")
    print(f"  with --heightmap:    POSE    {_stat(pose1)}")
    print(f"                       PROFILE {_stat(prof1)}")
    if pose0 and prof1:
        add_med = statistics.median(prof1) - statistics.median(pose0)
        p = int(0.99 * (len(prof1) - 1)), int(0.99 * (len(pose0) - 1))
        add_p99 = prof1[p[0]] - pose0[p[1]]
        from dozervision.link.protocol import Profile, frame_size
        from dozervision.link.serial_link import tx_time_s

        print(f"  (a PROFILE frame is {frame_size(Profile)} bytes: "
              f"{tx_time_s(frame_size(Profile)) * 1e3:.2f} ms on the line at 115200 baud, which "
              "the link waits for after the POSE before it writes the PROFILE)")
        print(f"  the height map adds (PROFILE with it - POSE without): median {add_med:.3f} ms,"
              f" p99 {add_p99:.3f} ms (required <= 0.1 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
