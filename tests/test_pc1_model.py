"""The PC1 model (dozervision.link.pc1_model) in process, on a clock of its own: no port."""

from __future__ import annotations

import pytest

from dozervision.link import protocol as p
from dozervision.link.pc1_model import Note, Pc1Model, Pc1Options, Sent, Trigger, flip_bit


class Pc2:
    """PC2's side of the wire: encodes what it sends, decodes (and checks) what PC1 sends."""

    def __init__(self) -> None:
        self.enc = p.Encoder()
        self.dec = p.Decoder(validate=True)

    def frame(self, msg: p.Message) -> bytes:
        return self.enc.encode(msg)

    def got(self, outputs: list) -> list[p.Message]:
        """The messages PC1 wrote (not dropped), decoded from their wire bytes."""
        data = b"".join(x.data for x in outputs if isinstance(x, Sent) and x.fault != "dropped")
        return self.dec.feed(data)


def model(**kw) -> Pc1Model:
    kw.setdefault("quiet", True)
    return Pc1Model(Pc1Options(**kw), t0_s=100.0)


def not_heartbeats(msgs: list[p.Message]) -> list[p.Message]:
    return [m for m in msgs if not isinstance(m, p.Heartbeat)]


def test_step_req_moves_the_stepper_and_is_acked_after_the_move_time():
    m, pc2 = model(move_time_s=0.02), Pc2()
    out = m.receive(pc2.frame(p.StepReq(3, 0, 40)), now=100.001)
    assert [type(x) for x in out] == [p.Frame]  # received; nothing sent yet
    assert m.position == 0 and m.next_event_s() == pytest.approx(100.0)  # first heartbeat due
    assert [type(x) for x in pc2.got(m.tick(100.001))] == [p.Heartbeat]
    assert m.next_event_s() == pytest.approx(100.021)  # the move ends before the next heartbeat
    assert pc2.got(m.tick(100.015)) == [] and m.position == 0  # still moving
    done = pc2.got(m.tick(100.021))
    assert done == [p.StepDone(3, 0, p.StepStatus.OK, 40)]
    assert m.position == 40 and m.last_done == (3, 0) and m.moving is None
    hb = pc2.got(m.tick(100.2))[0]  # the next heartbeat reports the new position
    assert (hb.sender, hb.stepper_position_usteps, hb.last_scan_frame) == (p.Node.PC1, 40, 0)
    assert hb.uptime_ms == 200 and hb.rx_frames_ok == 1
    s = m.summary(100.3, "here")
    assert s["steps"]["ok"] == 1 and s["steps"]["requests"] == 1
    assert s["stepper_position_usteps"] == 40 and s["last_scan_frame"] == 0
    assert s["tx"]["frames"] == {}  # counted only once written (written() is the port's word)


def test_ack_delay_adds_to_the_move_time():
    m, pc2 = model(move_time_s=0.0, ack_delay_s=0.05), Pc2()
    m.tick(100.0)
    assert pc2.got(m.receive(pc2.frame(p.StepReq(1, 0, 5)), 100.01)) == []
    assert m.position == 5  # a zero move time moves at once; the answer waits
    assert m.next_event_s() == pytest.approx(100.06)
    assert pc2.got(m.tick(100.059)) == []
    assert pc2.got(m.tick(100.06)) == [p.StepDone(1, 0, p.StepStatus.OK, 5)]


def test_duplicate_busy_out_of_seq_and_out_of_range():
    m, pc2 = model(move_time_s=0.01, max_step=100), Pc2()
    m.tick(100.0)

    def ask(req: p.StepReq, t: float) -> list[p.Message]:
        return not_heartbeats(pc2.got(m.receive(pc2.frame(req), t) + m.tick(t)))

    assert ask(p.StepReq(1, 0, 10), 100.0) == []
    assert ask(p.StepReq(1, 0, 10), 100.005) == []  # repeat of the step being executed: ignored
    busy = ask(p.StepReq(1, 1, 20), 100.006)  # another step while moving
    assert busy == [p.Nack(p.StepReq.MSG_ID, 2, p.NackReason.BUSY)]  # seq 2: third STEP_REQ
    assert ask(p.StepReq(1, 0, 10), 100.01) == [p.StepDone(1, 0, p.StepStatus.OK, 10)]
    # the same step again once done: re-acked DUPLICATE, not moved again
    assert ask(p.StepReq(1, 0, 10), 100.02) == [p.StepDone(1, 0, p.StepStatus.DUPLICATE, 10)]
    assert m.position == 10 and m.moving is None
    assert ask(p.StepReq(1, 2, 30), 100.03) == [p.StepDone(1, 2, p.StepStatus.OUT_OF_SEQ, 10)]
    assert ask(p.StepReq(2, 7, 111), 100.04) == [  # a new scan: any index, but 101 usteps away
        p.Nack(p.StepReq.MSG_ID, 6, p.NackReason.OUT_OF_RANGE)]
    assert ask(p.StepReq(2, 7, 110), 100.05) == []
    assert ask(p.StepReq(2, 7, 110), 100.06) == [p.StepDone(2, 7, p.StepStatus.OK, 110)]
    steps = m.summary(100.1, "here")["steps"]
    # the requests at 100.005, 100.01 and 100.06 arrive while their own step is executing
    assert steps == {"requests": 9, "ok": 2, "duplicate": 1, "out_of_seq": 1, "busy": 1,
                     "out_of_range": 1, "bad_state": 0, "repeat_while_moving": 3}


def test_scan_ctrl_and_the_state_in_heartbeats():
    m, pc2 = model(), Pc2()
    pose = p.Pose(0, 0, 1, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, p.PoseStatus.TRACKED)
    states = [pc2.got(m.tick(100.0))[0].state]
    m.receive(pc2.frame(pose), 100.1)
    states.append(pc2.got(m.tick(100.201))[0].state)  # heartbeats every 0.2 s
    m.receive(pc2.frame(p.ScanCtrl(4, p.ScanCommand.START)), 100.3)
    m.receive(pc2.frame(p.ScanCtrl(4, p.ScanCommand.LASER_ON)), 100.3)
    states.append(pc2.got(m.tick(100.401))[0].state)
    m.receive(pc2.frame(p.ScanCtrl(4, p.ScanCommand.ABORT)), 100.5)
    states.append(pc2.got(m.tick(100.601))[0].state)
    states.append(pc2.got(m.tick(101.201))[0].state)  # more than 1 s after the pose
    assert states == [p.RigState.IDLE, p.RigState.TRACKING, p.RigState.SCANNING,
                      p.RigState.TRACKING, p.RigState.IDLE]
    s = m.summary(101.3, "here")
    assert s["scans"] == {"started": 1, "ended": 0, "aborted": 1, "hw_trigger": 0,
                          "refused": 0} and s["laser_on"]


def test_heartbeat_grid_and_pc2_silence():
    m, pc2 = model(heartbeat_hz=10.0, quiet=False), Pc2()  # PC2 lost after 0.6 s
    n_hb = sum(isinstance(x, p.Heartbeat) for t in range(50) for x in pc2.got(
        m.tick(100.0 + t * 0.02)))
    assert n_hb == 10  # 1 s at 10 Hz, ticked every 20 ms
    hb = p.Heartbeat.from_stats(p.DecoderStats(), state=p.RigState.TRACKING, uptime_ms=5)
    out = m.receive(pc2.frame(hb), 101.0)
    assert m.pc2_up and any(isinstance(x, Note) and "PC2 up" in x.text for x in out)
    early = m.tick(101.59)  # 3 periods of 5 Hz = 0.6 s: not yet lost
    assert m.pc2_up and not any(isinstance(x, Note) for x in early)
    lost = [x for x in m.tick(101.61) if isinstance(x, Note)]
    assert [x.text for x in lost] == ["link to PC2 LOST (no heartbeat for 0.6 s)"]
    assert lost[0].always and lost[0].t_s == pytest.approx(1.61)
    s = m.summary(102.0, "here")["pc2"]
    assert s["heartbeats"] == 1 and s["link_lost"] == 1 and s["last_heartbeat"]["uptime_ms"] == 5


def test_receive_faults_with_a_fixed_seed_are_dropped_or_rejected_and_counted():
    def run(seed: int) -> tuple[Pc1Model, list[int]]:
        m, pc2 = model(drop_rx=0.3, corrupt_rx=0.3, seed=seed), Pc2()
        stream = b"".join(pc2.frame(p.ScanCtrl(k, p.ScanCommand.LASER_ON)) for k in range(200))
        got = []
        for i in range(0, len(stream), 7):  # any chunking
            got += [x.msg.scan_id for x in m.receive(stream[i:i + 7], 100.0)
                    if isinstance(x, p.Frame)]
        return m, got

    m, got = run(5)
    s = m.summary(100.0, "here")["rx"]
    assert 30 < s["injected_drops"] < 90 and 20 < s["injected_corruptions"] < 80
    # a flipped bit never passes: every corrupted frame is rejected, and counted as an error
    # (twice when the flip made a 0x00, which splits the frame in two)
    assert len(got) == 200 - s["injected_drops"] - s["injected_corruptions"]
    assert s["frames_ok"] == len(got)
    assert s["injected_corruptions"] <= s["frame_errors"] <= 2 * s["injected_corruptions"]
    assert got == sorted(got)  # what passes is in order, and intact
    assert s["seq_gaps"] == 200 - len(got) - (199 - got[-1]) - got[0]
    m2, got2 = run(5)
    assert got2 == got and m2.summary(100.0, "x")["rx"] == s  # the seed fixes the faults
    assert run(6)[1] != got


def test_send_faults_and_a_closed_port():
    m, pc2 = model(drop_tx=0.5, corrupt_tx=0.5, seed=2, heartbeat_hz=100.0), Pc2()
    outs = [x for t in range(100) for x in m.tick(100.0 + t * 0.01 + 1e-6)]
    sent = [x for x in outs if isinstance(x, Sent)]
    assert len(sent) == 100 and {x.fault for x in sent} == {None, "dropped", "corrupted"}
    dropped = [x for x in sent if x.fault == "dropped"]
    corrupted = [x for x in sent if x.fault == "corrupted"]
    assert len(pc2.got(outs)) == 100 - len(dropped) - len(corrupted)
    assert len(corrupted) <= pc2.dec.stats().frame_errors <= 2 * len(corrupted)
    for x in corrupted:  # one bit flipped, delimiters kept
        clean = p.encode(x.msg, x.seq)
        assert x.data[0] == x.data[-1] == 0 and len(x.data) == len(clean)
        assert sum(bin(a ^ b).count("1") for a, b in zip(x.data, clean, strict=True)) == 1
    s = m.summary(101.0, "here")["tx"]
    assert sum(s["injected_drops"].values()) == len(dropped)
    assert sum(s["injected_corruptions"].values()) == len(corrupted)
    for x in sent[:3]:
        m.written(x, ok=True)
    m.written(sent[3], ok=False)
    s = m.summary(101.0, "here")["tx"]
    assert s["frames"] == {"HEARTBEAT": 3} and s["blocked"] == 1
    # nothing is sent while the port is closed; the heartbeat grid restarts when it opens
    m.port_closed(101.0)
    assert m.tick(101.5) == []
    m.port_reopened(102.0)
    assert [type(x) for x in m.tick(102.0)] == [Sent]
    assert m.summary(102.0, "here")["port_closed"] == [{"at_s": 1.0, "for_s": 1.0}]


def test_flip_bit_flips_one_bit():
    import random

    rng = random.Random(1)
    for n in (1, 2, 50):
        data = bytes(range(n))
        out = flip_bit(data, rng)
        assert sum(bin(a ^ b).count("1") for a, b in zip(data, out, strict=True)) == 1


def _hw_start(scan_id: int = 6, **kw) -> p.ScanCtrl:
    args = dict(start_position_usteps=100, frames=5, coarse_frames=2, coarse_step_usteps=2,
                fine_step_usteps=1, frame_period_ms=50, exposure_us=10_000, dark_frames=1)
    return p.ScanCtrl.hw_trigger_start(scan_id, **{**args, **kw})


def _run(m: Pc1Model, t0: float, t1: float, dt: float = 0.001) -> list:
    out, t = [], t0
    while t <= t1:
        out += m.tick(t)
        t = round(t + dt, 6)
    return out


def test_hw_trigger_scan_steps_triggers_and_reports_every_frame():
    m, pc2 = model(move_time_s=0.02), Pc2()
    start = _hw_start()
    m.receive(pc2.frame(start), 100.0)
    assert m.scanning and m.hw is not None
    out = _run(m, 100.0, 100.5)
    triggers = [x for x in out if isinstance(x, Trigger)]
    done = [x for x in not_heartbeats(pc2.got(out))]
    # the dark frame and the first lit one at the start position, then 2, 2, 1, 1 usteps on
    assert [t.position_usteps for t in triggers] == [100, 100, 102, 104, 105, 106] == list(
        start.frame_positions())
    assert [t.laser_on for t in triggers] == [False, True, True, True, True, True]
    assert done == [p.StepDone(6, k, p.StepStatus.OK, pos)
                    for k, pos in enumerate(start.frame_positions())]
    t = [x.t_s for x in triggers]
    assert t[0] == pytest.approx(0.02)  # after the move to the start position
    assert all(b - a == pytest.approx(0.05) for a, b in zip(t, t[1:], strict=False))  # period
    assert not m.laser_on and m.position == 106 and m.scanning  # SCANNING until END
    hb = pc2.got(m.tick(100.61))[0]
    assert hb.state == p.RigState.SCANNING and hb.last_scan_frame == 5
    m.receive(pc2.frame(p.ScanCtrl(6, p.ScanCommand.END)), 100.7)
    s = m.summary(100.8, "here")
    assert s["scans"]["hw_trigger"] == 1 and s["scans"]["ended"] == 1
    assert s["frames_triggered"] == 6 and not m.scanning


def test_hw_trigger_timing_waits_for_the_exposure_and_the_move():
    m, pc2 = model(move_time_s=0.03), Pc2()
    m.receive(pc2.frame(_hw_start(frame_period_ms=20, exposure_us=15_000)), 100.0)
    t = [x.t_s for x in _run(m, 100.0, 100.5) if isinstance(x, Trigger)]
    # dark -> first lit frame: no move, the 20 ms period (longer than the 15 ms exposure);
    # then the exposure and a move (45 ms) each time
    gaps = [round(b - a, 4) for a, b in zip(t, t[1:], strict=False)]
    assert gaps == [0.02, 0.045, 0.045, 0.045, 0.045]


def test_hw_trigger_refusals_and_step_req_during_the_scan():
    m, pc2 = model(hw_trigger=False), Pc2()
    got = not_heartbeats(pc2.got(m.receive(pc2.frame(_hw_start()), 100.0)))
    assert got == [p.Nack(p.ScanCtrl.MSG_ID, 0, p.NackReason.UNSUPPORTED)] and not m.scanning
    m, pc2 = model(max_step=1), Pc2()
    got = not_heartbeats(pc2.got(m.receive(pc2.frame(_hw_start()), 100.0)))
    assert got == [p.Nack(p.ScanCtrl.MSG_ID, 0, p.NackReason.OUT_OF_RANGE)]
    assert m.summary(100.1, "x")["scans"]["refused"] == 1
    m, pc2 = model(), Pc2()
    m.receive(pc2.frame(_hw_start()), 100.0)
    got = not_heartbeats(pc2.got(m.receive(pc2.frame(p.StepReq(6, 0, 100)), 100.001)))
    assert got == [p.Nack(p.StepReq.MSG_ID, 0, p.NackReason.BAD_STATE)]
    m.receive(pc2.frame(p.ScanCtrl(6, p.ScanCommand.ABORT)), 100.03)
    assert not [x for x in _run(m, 100.03, 100.5) if isinstance(x, Trigger)]  # none after ABORT
    assert m.summary(100.5, "x")["steps"]["bad_state"] == 1
    # a new START while scanning ends the scan under way
    m.receive(pc2.frame(_hw_start(7)), 100.6)
    m.receive(pc2.frame(_hw_start(8)), 100.61)
    frames = not_heartbeats(pc2.got(_run(m, 100.61, 101.0)))
    assert {f.scan_id for f in frames} == {8} and len(frames) == 6
    assert m.summary(101.0, "x")["scans"]["aborted"] == 2


def test_pc2_of_another_protocol_version_is_ignored():
    m, pc2 = model(quiet=False), Pc2()
    old = p.Heartbeat(1, p.Node.PC2, p.RigState.TRACKING, 5, 0, 0, 0)
    out = m.receive(pc2.frame(old) + pc2.frame(p.StepReq(1, 0, 5)), 100.0)
    notes = [x.text for x in out if isinstance(x, Note)]
    assert notes == ["PC2 speaks protocol version 1, this PC1 2: ignoring it"]
    assert not m.pc2_up and m.moving is None  # the STEP_REQ was not acted on
    s = m.summary(100.1, "x")
    assert s["pc2"]["version_mismatches"] == 1 and s["rx"]["ignored"] == 1
    hb = p.Heartbeat.from_stats(p.DecoderStats(), state=p.RigState.TRACKING, uptime_ms=5)
    m.receive(pc2.frame(hb) + pc2.frame(p.StepReq(1, 0, 5)), 100.2)
    assert m.pc2_up and m.moving is not None
