"""The serial link (dozervision.link.serial_link) over real pseudo-terminals and pyserial URLs
(no mock of the serial layer).

The far end of each pty is driven by :class:`PtyPeer`, a small PC1 stand-in in a thread that
decodes everything the link writes and can write frames back, stop reading, or make the pty
vanish (both ends closed, symlink removed) and come back as a new pty behind the same symlink.
"""

from __future__ import annotations

import json
import math
import os
import select
import socket
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path

import pytest
from conftest import fill_fs, wait_until

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.serial_link import (
    Link,
    LinkCounters,
    LinkError,
    LinkStats,
    StepRefused,
    StepTimeout,
    monotonic_us,
    tx_time_s,
)

POSE_WIRE = p.frame_size(p.Pose)


def pose(frame: int, capture_us: int | None = None) -> p.Pose:
    cap = monotonic_us() if capture_us is None else capture_us
    return p.Pose(cap, 0, frame, 500.0 + frame % 100, 250.0, 600.0, 255.0, 1.5, -35.25,
                  750.125, p.PoseStatus.TRACKED)


class PtyPeer:
    """The far end of a pty the link opens (through a symlink, so it can be replaced)."""

    def __init__(self, link_path: Path, reading: bool = True) -> None:
        self.link_path = link_path
        self.decoder = p.Decoder(validate=True)
        self.frames: list[p.Frame] = []
        self.reading = threading.Event()
        if reading:
            self.reading.set()
        self.on_frame: Callable[[PtyPeer, p.Frame], None] | None = None
        self.enc = p.Encoder()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.master = self.slave = -1
        self._make()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _make(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)
        os.set_blocking(m, False)
        tmp = self.link_path.with_name(self.link_path.name + ".tmp")
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.link_path)
        with self._lock:
            self.master, self.slave = m, s

    def _run(self) -> None:
        while not self._stop.is_set():
            m = self.master
            if m < 0 or not self.reading.is_set():
                time.sleep(0.005)
                continue
            try:
                r, _, _ = select.select([m], [], [], 0.02)
                data = os.read(m, 4096) if r else b""
            except OSError:
                continue  # closed under us by vanish()
            if data:
                for fr in self.decoder.feed_frames(data):
                    with self._lock:
                        self.frames.append(fr)
                    if self.on_frame is not None:
                        self.on_frame(self, fr)

    def send(self, msg: p.Message) -> None:
        os.write(self.master, self.enc.encode(msg))

    def heartbeat(self, **kw) -> None:
        self.send(p.Heartbeat.from_stats(self.decoder.stats(), state=p.RigState.IDLE,
                                         uptime_ms=1, sender=p.Node.PC1, **kw))

    def msgs(self, cls: type[p.Message] | None = None) -> list[p.Message]:
        with self._lock:
            return [f.msg for f in self.frames if cls is None or isinstance(f.msg, cls)]

    def vanish(self) -> None:
        """Close both ends and remove the symlink: the link's port fails like a pulled cable."""
        with self._lock:
            m, s = self.master, self.slave
            self.master = self.slave = -1
        self.link_path.unlink()
        os.close(m)
        os.close(s)

    def reappear(self) -> None:
        self._make()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1)
        if self.master >= 0:
            os.close(self.master)
            os.close(self.slave)
        self.link_path.unlink(missing_ok=True)


@pytest.fixture
def peer(tmp_path):
    pr = PtyPeer(tmp_path / "pc1")
    yield pr
    pr.close()


def same_fields(a: p.Message, b: p.Message) -> bool:
    return type(a) is type(b) and a.pack() == b.pack()


# --------------------------------------------------------------------------------------------


def test_open_errors_are_one_line_user_errors(tmp_path, peer):
    with pytest.raises(LinkError, match="cannot open serial port .*nothing") as ei:
        Link(str(tmp_path / "nothing")).start()
    assert isinstance(ei.value, UserError) and "\n" not in str(ei.value)
    with pytest.raises(LinkError, match="cannot open serial port"):
        Link("nosuchscheme://x").start()
    with Link(str(peer.link_path)), pytest.raises(LinkError, match="in use"):
        Link(str(peer.link_path)).start()  # exclusive open


def test_roundtrip_of_every_message_over_a_pty(peer):
    got: list[p.Frame] = []
    sent = [
        p.Profile.from_heights(7, 123456, h_a_mm=1.5, h_b_mm=2.25, h_r_l_mm=3.0),
        p.StepReq(3, 61, -122),
        p.ScanCtrl(3, p.ScanCommand.LASER_ON),
        p.Nack(p.StepDone.MSG_ID, 9, p.NackReason.UNSUPPORTED),
    ]
    the_pose = pose(42, capture_us=0)  # capture time 0: age_us left as given
    with Link(str(peer.link_path), stamp_age=False,
              on_message=lambda m, s: got.append(p.Frame(m, s))) as link:
        link.publish_pose(the_pose)
        for m in sent:
            link.send(m)
        assert wait_until(lambda: len(peer.msgs()) >= 1 + len(sent) + 1)
        back = [
            p.Heartbeat(2, p.Node.PC1, p.RigState.SCANNING, 99, 1, 2, 3, -1234, 41),
            p.StepDone(3, 61, p.StepStatus.OK, -122),
            p.Nack(p.StepReq.MSG_ID, 5, p.NackReason.BUSY),
            # PC1 never sends these; they still round-trip and are counted as unexpected
            pose(1, capture_us=5),
            p.Profile.from_heights(1, 2),
            p.StepReq(1, 2, 3),
            p.ScanCtrl(1, p.ScanCommand.ABORT),
            p.Heartbeat(2, p.Node.PC2, p.RigState.IDLE, 0, 0, 0, 0),
        ]
        for m in back:
            peer.send(m)
        assert wait_until(lambda: len(got) == len(back))
        st = link.stats()
    rx = peer.msgs()
    non_hb = [m for m in rx if not isinstance(m, p.Heartbeat)]
    assert sorted(m.MSG_ID for m in non_hb) == sorted(m.MSG_ID for m in [*sent, the_pose])
    by_type = {type(m): m for m in non_hb}
    for m in [*sent, the_pose]:
        assert same_fields(by_type[type(m)], m), m
    hbs = [m for m in rx if isinstance(m, p.Heartbeat)]
    assert hbs and all(h.sender == p.Node.PC2 and h.state == p.RigState.TRACKING for h in hbs)
    assert all(p.field_error(h) is None for h in hbs)
    for fr, m in zip(got, back, strict=True):
        assert same_fields(fr.msg, m)
    assert {type(m) for m in back} == set(p.MESSAGES.values())
    assert st.rx_unexpected == 5 and st.pc1 == back[0] and st.nacks == 1
    assert st.late_acks == 1  # the STEP_DONE nobody waited for
    assert st.decoder.frame_errors == 0 and st.decoder.seq_gaps == 0
    assert peer.decoder.stats().frame_errors == 0 and peer.decoder.stats().seq_gaps == 0


def test_latest_wins_flood_never_blocks_and_loses_no_step_message(peer):
    """1500 poses offered in bursts of 10 back to back, faster than 115200 baud carries them
    (169 POSE/s) however slowly the loop runs, with a STEP_REQ every 97. Behaviour only: how
    long a call takes and the line's use are measured in benchmarks/bench_link.py."""
    n_steps = 0
    t_start = time.monotonic()
    with Link(str(peer.link_path), heartbeat_hz=20) as link:
        for i in range(1500):
            link.publish_pose(pose(i))
            if i % 97 == 0:
                link.send(p.StepReq(1, n_steps, n_steps))
                n_steps += 1
            if i % 10 == 9:
                time.sleep(0.003)
        i = 1500
        st_before_close = link.stats()
    elapsed = time.monotonic() - t_start
    st = link.stats()
    # the line is never driven faster than its rate (however slowly the loop ran)
    assert tx_time_s(st.bytes_sent) <= elapsed + tx_time_s(200)
    assert st.poses_published == i
    assert st.poses_superseded == i - st.sent["POSE"]
    assert st.poses_superseded > 0 and st_before_close.poses_superseded > 0
    assert wait_until(lambda: len(peer.msgs(p.Pose)) == st.sent["POSE"])
    frames = [m.frame for m in peer.msgs(p.Pose)]
    assert all(a < b for a, b in zip(frames, frames[1:], strict=False))
    assert frames[-1] == i - 1  # the newest pose is flushed at close
    steps = peer.msgs(p.StepReq)
    assert [m.frame_index for m in steps] == list(range(n_steps))
    s = peer.decoder.stats()
    assert s.seq_gaps == 0 and s.frame_errors == 0 and s.seq_resets == 0


def test_heartbeat_rate_link_up_and_link_lost(peer):
    with Link(str(peer.link_path), heartbeat_hz=20, pc1_lost_s=0.15) as link:
        t_start = time.monotonic()
        assert not link.link_up and link.pc1 is None
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            peer.heartbeat(stepper_position_usteps=77, last_scan_frame=12)
            time.sleep(0.05)
        assert link.link_up
        assert link.pc1.stepper_position_usteps == 77 and link.pc1.last_scan_frame == 12
        assert wait_until(lambda: not link.link_up, 5.0)  # 0.15 s without heartbeats
        assert wait_until(lambda: link.stats().link_lost == 1, 5.0)  # counted once
        assert wait_until(lambda: len(peer.msgs(p.Heartbeat)) >= 5, 5.0)
        st = link.stats()
        n_hb = len(peer.msgs(p.Heartbeat))
        elapsed = time.monotonic() - t_start
    assert st.link_lost == 1 and not st.link_up and st.pc1_heartbeat_age_s > 0.15
    assert st.ever_up and st.port_ever_open and st.trouble() is None
    # heartbeats keep coming, never faster than 20 Hz (their timing: benchmarks/bench_link.py)
    assert 5 <= n_hb <= 20 * elapsed + 2, (n_hb, elapsed)
    ups = [h.uptime_ms for h in peer.msgs(p.Heartbeat)]
    assert ups == sorted(ups) and len(set(ups)) == len(ups)


def test_request_step_retries_refusals_and_timeouts(peer):
    seen: list[p.StepReq] = []

    def pc1(pr: PtyPeer, fr: p.Frame) -> None:
        m = fr.msg
        if not isinstance(m, p.StepReq):
            return
        seen.append(m)
        n = sum(1 for s in seen if s == m)
        if m.frame_index == 0 and n == 1:
            return  # first request lost
        if m.frame_index == 1:
            pr.send(p.Nack(p.StepReq.MSG_ID, fr.seq, p.NackReason.OUT_OF_RANGE))
        elif m.frame_index == 2 and n == 1:
            pr.send(p.Nack(p.StepReq.MSG_ID, fr.seq, p.NackReason.BUSY))
        elif m.frame_index == 3:
            return  # never answered
        else:
            status = p.StepStatus.OK if n == 1 or m.frame_index == 2 else p.StepStatus.DUPLICATE
            pr.send(p.StepDone(m.scan_id, m.frame_index, status, m.target_position_usteps))

    peer.on_frame = pc1
    # a timeout long enough that every answer the peer gives arrives within it, however loaded
    # the machine: the retry counts are then the peer's doing alone
    with Link(str(peer.link_path), ack_timeout_s=0.5) as link:
        done = link.request_step(5, 0, 100)
        assert (done.status, done.actual_position_usteps) == (p.StepStatus.DUPLICATE, 100)
        with pytest.raises(StepRefused, match="OUT_OF_RANGE"):
            link.request_step(5, 1, 200)
        assert link.request_step(5, 2, 300).status == p.StepStatus.OK  # BUSY, then retried
        t0 = time.monotonic()
        with pytest.raises(StepTimeout, match="scan 5 frame 3 after 3 attempt"):
            link.request_step(5, 3, 400, timeout_s=1.5)
        assert time.monotonic() - t0 >= 1.4  # it waited for all three attempts
        st = link.stats()
    assert st.step_requests == 4 and st.step_timeouts == 1 and st.nacks == 2
    assert st.step_retries == 1 + 1 + 2
    assert [s.frame_index for s in seen].count(3) == 3


def test_reconnects_after_the_port_vanishes(peer):
    with Link(str(peer.link_path), heartbeat_hz=20) as link:
        peer.heartbeat()
        assert link.wait_for_pc1(1.0) is not None
        i = 0
        phase_end = time.monotonic() + 0.3
        outage_at = None
        offered_while_gone = 0
        while True:
            now = time.monotonic()
            if outage_at is None and now > phase_end:
                peer.vanish()
                outage_at = now
            if outage_at is not None and now > outage_at + 0.6 and peer.master < 0:
                peer.reappear()
            if outage_at is not None and now > outage_at + 1.2:
                break
            link.publish_pose(pose(i))
            offered_while_gone += outage_at is not None and peer.master < 0
            i += 1
            time.sleep(0.005)
        assert link.port_open
        assert link.pc1 is None  # forgotten at the reconnect, relearned below
        peer.heartbeat(stepper_position_usteps=5)
        assert link.wait_for_pc1(1.0).stepper_position_usteps == 5
        st = link.stats()
    assert st.port_lost == 1 and st.reconnects == 1 and st.open_failures >= 1
    assert offered_while_gone > 10 and st.poses_superseded >= offered_while_gone - 2
    frames = [m.frame for m in peer.msgs(p.Pose)]
    assert all(a < b for a, b in zip(frames, frames[1:], strict=False))
    # the gap: the poses offered while the port was gone never reached the peer
    assert max(b - a for a, b in zip(frames, frames[1:], strict=False)) >= offered_while_gone
    assert frames[-1] == i - 1


def test_reliable_frames_survive_a_peer_that_stops_reading(tmp_path):
    pr = PtyPeer(tmp_path / "pc1", reading=False)
    try:
        n = 3000  # ~33 kB of SCAN_CTRL frames: more than the pty buffer holds
        with Link(str(pr.link_path), pace=False, write_timeout_s=0.1) as link:
            # more than the pty holds while nobody reads: the calls return (queued, not
            # written by the caller), else this loop would never end
            for k in range(n):
                link.send(p.ScanCtrl(k, p.ScanCommand.LASER_OFF))
            assert wait_until(lambda: link.stats().write_timeouts > 0, 3.0)
            pr.reading.set()
            assert link.flush(10.0)
            st = link.stats()
        def ids() -> set[int]:
            return {m.scan_id for m in pr.msgs(p.ScanCtrl)}

        wait_until(lambda: ids() == set(range(n)), 3.0)
        assert ids() == set(range(n))  # every one arrived (some twice: resent after a timeout)
        assert st.retransmits > 0
    finally:
        pr.close()


def test_jsonl_log_of_every_frame(tmp_path, peer):
    log = tmp_path / "link.jsonl"
    with Link(str(peer.link_path), log=log, heartbeat_hz=20) as link:
        for k in range(5):
            link.publish_pose(pose(k))
            time.sleep(0.01)
        link.publish_pose(p.Pose.lost(monotonic_us(), 0, 99))
        link.publish_profile(p.Profile.from_heights(99, 1, h_b_mm=3.5))
        link.scan_ctrl(2, p.ScanCommand.START)
        peer.heartbeat()
        peer.send(p.StepDone(2, 0, p.StepStatus.OK, 10))
        assert wait_until(lambda: link.stats().received.get("STEP_DONE") == 1)
    st = link.stats()
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    tx = [r for r in recs if r["dir"] == "tx"]
    rx = [r for r in recs if r["dir"] == "rx"]
    assert len(tx) == sum(st.sent.values()) and len(rx) == sum(st.received.values())
    assert {r["msg"] for r in rx} == {"HEARTBEAT", "STEP_DONE"}
    assert [r["event"] for r in recs if r["dir"] == "event"][:1] == ["port_open"]
    for r in tx + rx:
        assert set(r) == {"t", "dir", "msg", "seq", "fields"} and r["t"] > 1e9
    poses = [r for r in tx if r["msg"] == "POSE"]
    assert [r["seq"] for r in poses] == list(range(len(poses)))
    lost = poses[-1]["fields"]
    assert lost["status"] == "LOST" and lost["x_c_mm"] is None and lost["frame"] == 99
    assert poses[0]["fields"]["status"] == "TRACKED" and poses[0]["fields"]["age_us"] >= 0
    prof = next(r for r in tx if r["msg"] == "PROFILE")["fields"]
    assert prof["valid_mask"] == int(p.ProfileValid.H_B) and prof["h_a_mm"] is None
    assert next(r for r in tx if r["msg"] == "SCAN_CTRL")["fields"]["command"] == "START"


def test_pose_latency_records_and_age_stamp(peer):
    with Link(str(peer.link_path)) as link:
        for k in range(30):
            arrival = time.monotonic()
            link.publish_pose(pose(k, capture_us=monotonic_us() - 3000), arrival_s=arrival)
            time.sleep(0.01)
        assert link.flush()
        writes = link.pose_writes()
        st = link.stats()
    assert [w.frame for w in writes] == list(range(30))
    assert all(w.latency_s >= 0 for w in writes)  # the figures: benchmarks/bench_link.py
    assert all(w.batch_bytes >= POSE_WIRE - 1 for w in writes)
    assert math.isclose(writes[0].tx_time_s(), writes[0].batch_bytes * 10 / 115200)
    assert st.pose_latency_median_s is not None and st.pose_latency_p99_s is not None
    assert st.pose_latency_median_s <= st.pose_latency_p99_s <= max(w.latency_s for w in writes)
    ages = [m.age_us for m in peer.msgs(p.Pose)]
    # stamped at sending: the capture was 3 ms before the arrival, the stamp before the write
    worst_us = 3000 + 1e6 * max(w.latency_s for w in writes) + 5000
    assert len(ages) == 30 and all(3000 <= a <= worst_us for a in ages), ages


def test_rejects_what_pc1_would_reject(peer):
    with Link(str(peer.link_path)) as link:
        bad_lost = p.Pose(1, 0, 1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, p.PoseStatus.LOST)
        with pytest.raises(ValueError, match="status LOST with a float that is not NaN"):
            link.publish_pose(bad_lost)
        with pytest.raises(ValueError, match="does not fit"):
            link.publish_pose(p.Pose(-1, 0, 1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 0))
        with pytest.raises(ValueError, match="a height is NaN while its known bit is set"):
            link.publish_profile(p.Profile(1, 2, *([1.0] * 7), p.ProfileValid(0)))
        with pytest.raises(ValueError, match="own HEARTBEAT"):
            link.send(p.Heartbeat(2, p.Node.PC2, p.RigState.IDLE, 0, 0, 0, 0))
        with pytest.raises(TypeError):
            link.publish_pose(p.StepReq(1, 2, 3))
        assert link.stats().poses_published == 0


def test_loop_url_hears_itself():
    with Link("loop://", heartbeat_hz=20) as link:
        link.publish_pose(pose(1))
        link.send(p.StepReq(1, 0, 0))
        assert wait_until(lambda: link.stats().received.get("POSE") == 1)
        assert wait_until(lambda: link.stats().received.get("HEARTBEAT", 0) >= 1)
        st = link.stats()
    assert st.rx_unexpected >= 3  # its own POSE, STEP_REQ and PC2 heartbeats
    assert not st.link_up and st.decoder.frame_errors == 0


def test_socket_url():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    dec = p.Decoder(validate=True)
    got: list[p.Message] = []

    def serve() -> None:
        conn, _ = srv.accept()
        conn.settimeout(2.0)
        while len([m for m in got if isinstance(m, p.Pose)]) < 3:
            data = conn.recv(4096)
            if not data:
                break
            got.extend(dec.feed(data))
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    with Link(f"socket://127.0.0.1:{port}") as link:
        for k in range(3):
            link.publish_pose(pose(k))
            time.sleep(0.02)
        th.join(3)
    srv.close()
    assert [m.frame for m in got if isinstance(m, p.Pose)] == [0, 1, 2]


def test_close_flushes_what_is_queued(peer):
    with Link(str(peer.link_path)) as link:
        for k in range(20):
            link.send(p.StepReq(9, k, k))
        link.publish_pose(pose(7))
    assert link.stats().frames_unsent == 0
    assert wait_until(lambda: len(peer.msgs(p.StepReq)) == 20 and peer.msgs(p.Pose))
    assert peer.msgs(p.Pose)[-1].frame == 7


def test_stats_take_every_counter_by_name():
    names = [f.name for f in fields(LinkCounters)]
    values = {n: (Counter({"POSE": k + 1}) if n in ("sent", "received") else k + 1)
              for k, n in enumerate(names)}
    counters = LinkCounters(**values)
    link = Link("loop://")  # not started: stats() of the counters given
    link._counters = counters
    st = link.stats()
    for n in names:
        assert getattr(st, n) == values[n], n
    assert set(names) <= {f.name for f in fields(LinkStats)}
    d = st.as_dict()
    assert list(d) == [f.name for f in fields(LinkStats)]  # the JSON keeps the field order
    assert all(d[n] == getattr(st, n) for n in names)
    sent_before = names.index("sent") + 1
    assert type(st.sent) is dict and st.sent == {"POSE": sent_before}
    counters.sent["POSE"] += 10  # the snapshot is a copy
    assert st.sent == {"POSE": sent_before} and link.stats().sent == {"POSE": sent_before + 10}


def test_link_lost_time_is_the_rig_key_and_pc1_heartbeats_keep_it_up(peer):
    """The default link-lost time is 0.6 s: PC1 at its minimum rate (5 Hz) keeps the link up;
    Link.from_config takes [serial] pc1_lost_after from the rig."""
    from dozervision.config import default_rig

    cfg = default_rig().serial
    link = Link.from_config(cfg, port=str(peer.link_path))
    assert link.pc1_lost_s == getattr(cfg, "pc1_lost_s", 0.6)
    assert Link.from_config(cfg, port="loop://", pc1_lost_s=2.0).pc1_lost_s == 2.0
    with link:
        t_end = time.monotonic() + 1.5
        ups = []
        while time.monotonic() < t_end:
            peer.heartbeat()
            time.sleep(0.2)  # 5 Hz: the slowest rate PC1 may keep
            ups.append(link.link_up)
        st = link.stats()
    assert all(ups) and st.link_lost == 0 and st.ever_up


def test_another_protocol_version_never_brings_the_link_up(peer):
    got: list[p.Message] = []
    with Link(str(peer.link_path), on_message=lambda m, s: got.append(m)) as link:
        for _ in range(3):
            peer.send(p.Heartbeat(1, p.Node.PC1, p.RigState.IDLE, 5, 0, 0, 0))
            time.sleep(0.05)
        peer.send(p.StepDone(1, 0, p.StepStatus.OK, 0))  # from an incompatible PC1: ignored
        assert wait_until(lambda: link.stats().received.get("STEP_DONE") == 1)
        st = link.stats()
        assert not st.link_up and not st.ever_up and st.pc1 is None
        assert st.version_mismatches == 3 and st.pc1_protocol_version == 1
        assert st.late_acks == 0 and got == []  # nothing of it is handed on
        assert st.trouble() == (f"serial link {peer.link_path}: PC1 speaks protocol version 1, "
                                "PC2 version 2: nothing from PC1 was used")
        peer.heartbeat()  # PC1 updated: this version
        assert link.wait_for_pc1(1.0) is not None
        assert link.stats().trouble() is None and link.ever_up


def test_a_port_that_never_opens_or_a_silent_pc1_is_one_line(tmp_path, peer):
    missing = tmp_path / "ttyNOTHERE"
    with Link(str(missing), wait_for_port=True) as link:
        time.sleep(0.2)
        st = link.stats()
    assert not link.port_ever_open and not link.ever_up and st.open_failures >= 2
    line = st.trouble()
    assert line.startswith(f"serial link {missing}: the port never opened (cannot open serial "
                           f"port {missing}: No such file or directory")
    assert "\n" not in line
    with Link(str(peer.link_path)) as link:  # the port opens, PC1 says nothing
        time.sleep(0.1)
        st = link.stats()
    assert st.port_ever_open and not st.ever_up
    assert st.trouble() == (f"serial link {peer.link_path}: no heartbeat from PC1 ever arrived "
                            "(0 B received)")


def test_a_log_that_cannot_be_written_stops_the_log_not_the_link(peer, small_fs):
    fill_fs(small_fs, leave_bytes=4096)  # a real file system that fills up during the run
    log = small_fs / "link.jsonl"
    with Link(str(peer.link_path), log=log, heartbeat_hz=50) as link:
        peer.heartbeat()
        assert link.wait_for_pc1(1.0) is not None
        for k in range(200):  # far more lines than fit
            link.publish_pose(pose(k))
            time.sleep(0.005)
        assert link.flush()
        st = link.stats()
    assert st.log_error == f"{log}: cannot write the frame log (no space left on the device)"
    assert st.trouble().endswith(f"the frame log stopped: {st.log_error}")
    # every line in the log is whole (each is in the kernel when written, a torn one cut off)
    lines = log.read_text().splitlines()
    assert lines and all(json.loads(line)["t"] > 0 for line in lines)
    # the writer kept going after the log failed: every pose up to the last reached PC1
    # (a few superseded: 200 Hz is more than the line carries)
    assert wait_until(lambda: peer.msgs(p.Pose)[-1].frame == 199)
    assert len(peer.msgs(p.Pose)) > 100 and link.stats().sent.get("HEARTBEAT", 0) >= 5


def test_hw_trigger_scan_frames_are_reported_not_late_acks(peer):
    start = p.ScanCtrl.hw_trigger_start(
        4, start_position_usteps=10, frames=3, coarse_frames=1, coarse_step_usteps=2,
        fine_step_usteps=1, frame_period_ms=20, exposure_us=5000)
    with Link(str(peer.link_path)) as link:
        link.send(start)
        assert wait_until(lambda: peer.msgs(p.ScanCtrl) == [start])
        for k, pos in enumerate(start.frame_positions()):
            peer.send(p.StepDone(4, k, p.StepStatus.OK, pos))
        assert wait_until(lambda: link.stats().scan_frames == 4)
        frames = link.take_scan_frames()
        assert link.take_scan_frames() == []
        link.scan_ctrl(4, p.ScanCommand.END)
        assert wait_until(lambda: len(peer.msgs(p.ScanCtrl)) == 2)
        peer.send(p.StepDone(4, 9, p.StepStatus.OK, 0))  # after END: nobody waits for it
        assert wait_until(lambda: link.stats().late_acks == 1)
    assert [(f.frame_index, f.actual_position_usteps) for f in frames] == [
        (0, 10), (1, 10), (2, 12), (3, 13)]
