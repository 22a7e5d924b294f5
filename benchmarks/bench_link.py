"""Benchmark: the serial link to PC1 over a pseudo-terminal, with ``sim-pc1`` as PC1.

(a) Latency from a frame's arrival (the time the caller passes to ``publish_pose``) to the
    moment the POSE's last byte has been written and ``flush()`` (tcdrain) has returned.
    A pty does not pace at the baud rate: its ``flush()`` returns at once, so the latency
    measured here is the software's share, i.e. the latency *beyond the bytes' transmission
    time*. On a real 115200-baud UART the same write returns after the transmission time too:
    that figure is COMPUTED (measured latency + the byte count's transmission time, 10 bits
    per byte, 8N1), not measured, and printed as such.
    Measured on the 100 Hz run of (b), then for 10 s with a busy caller (a thread that
    keeps the GIL busy in pure Python, like a tracker doing Python work between frames), at
    Python's default 5 ms switch interval and at 1 ms.
(b) 100 Hz POSE + heartbeats both ways over a clean pty for ``--duration`` s (default 60):
    losses as counted by the receiving side (sim-pc1's sequence gaps and frame errors, and
    the POSE count), and the same on PC2's side for PC1's heartbeats.
(c) Decoder throughput on a clean stream of random valid frames, median of 5 (required
    >= 1.5 MB/s, on a busy machine too: benchmarks/bench_protocol.py measures it with every
    core busy).
(d) The timings the unit tests do not assert (tests/test_link.py, test_sim_pc1.py assert
    behaviour only): the slowest ``publish_pose`` call of the 100 Hz run (the caller never
    waits for the port), and the largest gap between PC2's heartbeats as PC1 received them
    (sim-pc1's log; period 200 ms at the default 5 Hz).
(e) A flood: poses offered as fast as a loop with a 0.3 ms sleep offers them (~10x what the
    line carries) for 2 s: the share of the line's 115200 baud used, the poses superseded
    (latest wins) and the slowest ``publish_pose`` call.

    python benchmarks/bench_link.py                  # 60 s soak
    python benchmarks/bench_link.py --duration 10 --busy-duration 5
"""

from __future__ import annotations

import argparse
import json
import select
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from bench_protocol import throughput

from dozervision.link import protocol as p
from dozervision.link.serial_link import Link, monotonic_us, tx_time_s


def _pose(frame: int) -> p.Pose:
    return p.Pose(monotonic_us(), 0, frame, 512.25 + frame % 50, 250.5, 600.75, 255.0, 1.5,
                  -35.25, 750.125, p.PoseStatus.TRACKED)


def _start_sim(tmp: Path) -> tuple[subprocess.Popen, Path, Path]:
    link, summary = tmp / "pc1", tmp / "summary.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link), "--quiet",
         "--summary", str(summary), "--log", str(tmp / "pc1.jsonl")],
        stdout=subprocess.PIPE, text=True)
    r, _, _ = select.select([proc.stdout], [], [], 30)
    if not r or "PC1 emulator on" not in proc.stdout.readline():
        raise RuntimeError("sim-pc1 did not start")
    return proc, link, summary


def _busy(stop: threading.Event) -> None:
    x = 0
    while not stop.is_set():
        for i in range(1000):
            x += i * i


def _run(duration_s: float, rate_hz: float = 100.0, busy: bool = False,
         switch_interval_s: float | None = None) -> dict:
    """Publish at ``rate_hz`` for ``duration_s`` to sim-pc1; latency and both sides' counts."""
    old_si = sys.getswitchinterval()
    with tempfile.TemporaryDirectory() as tmp:
        proc, link_path, summary_path = _start_sim(Path(tmp))
        stop = threading.Event()
        th = threading.Thread(target=_busy, args=(stop,), daemon=True) if busy else None
        try:
            if switch_interval_s is not None:
                sys.setswitchinterval(switch_interval_s)
            with Link(str(link_path)) as link:
                if link.wait_for_pc1(5.0) is None:
                    raise RuntimeError("no heartbeat from sim-pc1")
                if th is not None:
                    th.start()
                t0 = time.monotonic()
                k = 0
                calls = []
                while True:
                    t_next = t0 + k / rate_hz
                    if t_next - t0 >= duration_s:
                        break
                    now = time.monotonic()
                    if t_next > now:
                        time.sleep(t_next - now)
                    a = time.perf_counter()
                    link.publish_pose(_pose(k), arrival_s=time.monotonic())
                    calls.append(time.perf_counter() - a)
                    k += 1
                link.flush()
                time.sleep(0.3)
                writes = link.pose_writes()
                st = link.stats()
                proc.terminate()  # while the link listens: both sides count the same frames
                proc.wait(10)
        finally:
            stop.set()
            if th is not None:
                th.join()
            sys.setswitchinterval(old_si)
            if proc.poll() is None:
                proc.kill()
        sim = json.loads(summary_path.read_text())
        recs = [json.loads(line) for line in (Path(tmp) / "pc1.jsonl").read_text().splitlines()]
    hb_t = [r["t"] for r in recs if r.get("dir") == "rx" and r.get("msg") == "HEARTBEAT"]
    lat = sorted(w.latency_s for w in writes)
    real = sorted(w.latency_s + w.tx_time_s() for w in writes)
    sizes = [w.batch_bytes for w in writes]
    q99 = statistics.quantiles(lat, n=100)[98]
    return {
        "published": k, "writes": len(writes), "st": st, "sim": sim,
        "median_ms": statistics.median(lat) * 1e3, "p99_ms": q99 * 1e3,
        "max_ms": lat[-1] * 1e3,
        "real_median_ms": statistics.median(real) * 1e3,
        "real_p99_ms": statistics.quantiles(real, n=100)[98] * 1e3,
        "batch_bytes": (min(sizes), statistics.median(sizes), max(sizes)),
        "direct": sum(w.direct for w in writes) / len(writes),
        "transit_median_ms": sim["pose"]["transit_ms_median"],
        "transit_p99_ms": sim["pose"]["transit_ms_p99"],
        "slowest_call_ms": max(calls) * 1e3,
        "call_p99_ms": statistics.quantiles(calls, n=100)[98] * 1e3,
        "hb_gap_max_ms": max(b - a for a, b in zip(hb_t, hb_t[1:], strict=False)) * 1e3,
        "hb_n": len(hb_t),
    }


def _flood(duration_s: float = 2.0) -> dict:
    """(e): offer poses much faster than the line carries them; line use and supersession."""
    with tempfile.TemporaryDirectory() as tmp:
        proc, link_path, _ = _start_sim(Path(tmp))
        try:
            t_start = time.monotonic()
            with Link(str(link_path), heartbeat_hz=20) as link:
                calls, k = [], 0
                t_end = time.monotonic() + duration_s
                while time.monotonic() < t_end:
                    a = time.perf_counter()
                    link.publish_pose(_pose(k))
                    calls.append(time.perf_counter() - a)
                    k += 1
                    time.sleep(0.0003)
            elapsed = time.monotonic() - t_start
            st = link.stats()
        finally:
            proc.terminate()
            proc.wait(10)
    return {"offered": k, "offered_hz": k / duration_s, "sent": st.sent.get("POSE", 0),
            "superseded": st.poses_superseded, "line_use": tx_time_s(st.bytes_sent) / elapsed,
            "slowest_call_ms": max(calls) * 1e3}


def main(duration_s: float = 60.0, busy_s: float = 10.0) -> dict:
    pose_b = p.frame_size(p.Pose)
    hb_b = p.frame_size(p.Heartbeat)
    print(f"POSE {pose_b} B on the wire = {tx_time_s(pose_b) * 1e3:.2f} ms at 115200 baud 8N1, "
          f"at most {p.max_rate_hz(p.Pose):.0f} POSE/s; HEARTBEAT {hb_b} B")
    r = _run(duration_s)
    st, sim = r["st"], r["sim"]
    rx = sim["rx"]
    lo, med, hi = r["batch_bytes"]
    print(f"(b) 100 Hz POSE + 5 Hz heartbeats both ways, clean pty, {duration_s:g} s:")
    print(f"    PC2 published {r['published']}, wrote {st.sent.get('POSE', 0)} POSE, superseded "
          f"{st.poses_superseded}, {st.sent.get('HEARTBEAT', 0)} heartbeats, write errors "
          f"{st.write_errors}")
    print(f"    sim-pc1 received {rx['frames'].get('POSE', 0)} POSE, "
          f"{rx['frames'].get('HEARTBEAT', 0)} heartbeats; seq gaps (losses) {rx['seq_gaps']}, "
          f"frame errors {rx['frame_errors']}, frame numbers skipped "
          f"{sim['pose']['frames_skipped']}")
    d = st.decoder
    print(f"    PC2 received {st.received.get('HEARTBEAT', 0)} PC1 heartbeats; seq gaps "
          f"{d.seq_gaps}, frame errors {d.frame_errors}; link lost {st.link_lost}")
    losses = rx["seq_gaps"] + rx["frame_errors"] + d.seq_gaps + d.frame_errors + (
        st.sent.get("POSE", 0) - rx["frames"].get("POSE", 0))
    print(f"    => {'ZERO LOSSES' if losses == 0 else f'{losses} LOSSES'} (target: zero; "
          "losses = sequence gaps + rejected frames on either side + POSE written but not "
          "received)")
    if st.poses_superseded:
        print(f"    ({st.poses_superseded} POSE superseded by a newer one before the line was "
              "free: the publishing loop ran late on a loaded machine; latest-wins by design, "
              "never written, so not a loss)")
    print("(a) frame arrival -> last byte written and flushed, per POSE (pty: no pacing, so "
          "this is the time beyond transmission):")
    print(f"    100 Hz, idle caller:   median {r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms, "
          f"max {r['max_ms']:.2f} ms  (target p99 <= 2 ms); {r['direct']:.0%} direct writes")
    print(f"      cross-check at the receiver (sim-pc1, same clock): capture -> received median "
          f"{r['transit_median_ms']} ms, p99 {r['transit_p99_ms']} ms")
    print(f"    bytes per write {lo}-{hi} (median {med:g}; a heartbeat rides along with some "
          f"poses); on a real UART, COMPUTED (not measured) as this latency plus the bytes' "
          f"transmission time: median {r['real_median_ms']:.2f} ms, p99 "
          f"{r['real_p99_ms']:.2f} ms")
    print(f"(d) publish_pose calls of the 100 Hz run: p99 {r['call_p99_ms']:.3f} ms, slowest "
          f"{r['slowest_call_ms']:.2f} ms; PC2 heartbeats received by PC1 {r['hb_n']}, largest "
          f"gap {r['hb_gap_max_ms']:.0f} ms (period 200 ms)")
    out = {"duration_s": duration_s, "losses": losses, "median_ms": r["median_ms"],
           "p99_ms": r["p99_ms"], "real_uart_p99_ms_computed": r["real_p99_ms"],
           "slowest_call_ms": r["slowest_call_ms"], "hb_gap_max_ms": r["hb_gap_max_ms"]}
    if busy_s > 0:
        for si in (None, 0.001):
            b = _run(busy_s, busy=True, switch_interval_s=si)
            label = f"switch interval {'5 ms (default)' if si is None else '1 ms'}"
            print(f"    100 Hz, busy caller, {label}: median {b['median_ms']:.3f} ms, p99 "
                  f"{b['p99_ms']:.3f} ms, max {b['max_ms']:.2f} ms ({busy_s:g} s); received "
                  f"median {b['transit_median_ms']} ms, p99 {b['transit_p99_ms']} ms")
            out[f"busy_p99_ms_si_{'default' if si is None else '1ms'}"] = b["p99_ms"]
    fl = _flood()
    print(f"(e) flood for 2 s: {fl['offered']} poses offered ({fl['offered_hz']:.0f}/s), "
          f"{fl['sent']} written, {fl['superseded']} superseded "
          f"({fl['superseded'] / fl['offered']:.0%}); line use {fl['line_use']:.0%} of 115200 "
          f"baud (from the bytes written over the wall time); slowest call "
          f"{fl['slowest_call_ms']:.2f} ms")
    out["flood"] = fl
    tp = throughput(50_000)
    print("(c) decoder throughput, clean stream of random valid frames (median of 5; "
          "need >= 1.5 MB/s):")
    for k, v in tp.items():
        print(f"    {k:<26} {v:6.2f} MB/s")
    out["throughput_mb_s"] = tp
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="soak duration, s")
    ap.add_argument("--busy-duration", type=float, default=10.0,
                    help="duration of each busy-caller run, s (0: skip)")
    args, _ = ap.parse_known_args(sys.argv[1:])
    main(args.duration, args.busy_duration)
