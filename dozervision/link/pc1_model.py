"""A model of PC1, the real-time control computer, as PC2 sees it over the serial link.

Pure: no I/O and no clock of its own. Every method is given the time ``now`` (s, on any
monotonic clock; :mod:`dozervision.link.pc1_emulator` passes ``time.monotonic()``) and returns
what PC1 does in response, in order, as a list of

* :class:`~dozervision.link.protocol.Frame`: a frame received and accepted (for a log);
* :class:`Sent`: a frame PC1 sends, with its wire bytes and the fault injected into it, if any;
* :class:`Note`: a line for the operator.

The rules modelled:

* HEARTBEATs (state, uptime, the receive counters, stepper position, last completed scan frame)
  every ``1 / heartbeat_hz`` s while the port is open;
* the stepper: a STEP_REQ is acknowledged with STEP_DONE OK ``move_time_s`` after it arrived
  (plus ``ack_delay_s``); a repeat of the last completed (scan id, frame index) is re-acked
  DUPLICATE without moving; a repeat of the step being executed is ignored (its STEP_DONE
  follows); a request for another frame while moving gets NACK BUSY; within a scan, a frame
  index other than the next one is answered OUT_OF_SEQ without moving (the first request of a
  new scan id may have any index); with ``max_step``, a step farther than that from the current
  position gets NACK OUT_OF_RANGE;
* SCAN_CTRL starts, ends or aborts a scan and switches the laser;
* hardware-triggered scans (SCAN_CTRL START with mode HW_TRIGGER): the stepper goes to the
  start position, then each frame of the schedule is "triggered" (a :class:`Trigger` output,
  where a real PC1 pulses the camera's trigger line) once the stepper has settled, at most one
  every ``frame_period_ms``, the stepper holding still for ``exposure_us``, the laser off for
  the dark frames and on for the others; each trigger is reported with a STEP_DONE OK. A
  STEP_REQ during such a scan gets NACK BAD_STATE; without ``hw_trigger`` (a PC1 with no
  trigger line) the START gets NACK UNSUPPORTED; with ``max_step``, a schedule whose steps
  are larger gets NACK OUT_OF_RANGE. A START while a scan is under way ends that one (counted
  aborted). Every START begins the step sequence afresh: the last completed step is forgotten
  (heartbeats report ``last_scan_frame`` -1), so the next STEP_REQ moves whatever its frame
  index (a resumed scan re-enters its sequence this way);
* PC2 counts as lost once its last HEARTBEAT is ``pc2_lost_s`` old; a PC2 HEARTBEAT of another
  protocol version is counted and, until one of this version arrives, every other frame from
  PC2 is ignored;
* faults, from a ``random.Random(seed)``: drop or corrupt (one flipped bit, always detected) a
  fraction of the frames received (``drop_rx``, ``corrupt_rx``) or sent (``drop_tx``,
  ``corrupt_tx``); STEP_DONEs sent twice (``dup_ack``); and a slipping motor (``slip``; these
  two from a second ``random.Random``): that fraction of the moves ends ``slip_usteps`` short
  of the target while PC1 counts the target reached.

The motor's true state, for a simulated camera only (never on the wire): :attr:`Pc1Model.motions`
(every move of the motor: from, to, start and end time, slips included), :attr:`Pc1Model.
laser_events` (when the laser went on or off) and :attr:`Pc1Model.trigger_log` (HW_TRIGGER
frames with the motor's true position); :attr:`Pc1Model.truth_version` counts their changes.
The emulator publishes them (:class:`~dozervision.link.pc1_emulator.MotorTruth`).

:meth:`Pc1Model.summary` gives the counters of a run as a JSON-friendly dict.
"""

from __future__ import annotations

import collections
import math
import random
from dataclasses import dataclass, replace
from typing import Any

from dozervision.link import protocol as p
from dozervision.link.frame_log import message_fields

__all__ = ["Motion", "Note", "Output", "Pc1Model", "Pc1Options", "Sent", "Trigger",
           "flip_bit"]

#: Moves, laser switches and triggers the model remembers for :attr:`Pc1Model.motions` etc.
TRUTH_HISTORY = 64

#: Received POSEs make PC1 report TRACKING for this long after the last one, s.
TRACKING_HOLD_S = 1.0
#: A POSE's transit time (reception - capture_time_us) is plausible below this (the same
#: monotonic clock on both sides: PC2 on this machine), us.
MAX_TRANSIT_US = 10_000_000


@dataclass(frozen=True)
class Pc1Options:
    """Settings of the PC1 model and its emulator; times in s, rates in Hz, fractions 0..1."""

    baud: int = p.BAUD  #: line speed of the emulator's port, bit/s
    heartbeat_hz: float = p.HEARTBEAT_HZ  #: rate of PC1's HEARTBEATs
    pc2_lost_s: float = p.LINK_LOST_S  #: PC2 counts as lost after this long without a heartbeat
    move_time_s: float = 0.02  #: stepper move time per STEP_REQ (and per HW_TRIGGER step)
    ack_delay_s: float = 0.0  #: extra delay before each STEP_DONE
    max_step: int | None = None  #: farthest STEP_REQ accepted from the position, usteps
    hw_trigger: bool = True  #: PC1 has a camera trigger line (HW_TRIGGER scans)
    drop_rx: float = 0.0  #: fraction of the received frames dropped
    drop_tx: float = 0.0  #: fraction of the sent frames dropped
    corrupt_rx: float = 0.0  #: fraction of the received frames corrupted (one bit)
    corrupt_tx: float = 0.0  #: fraction of the sent frames corrupted (one bit)
    dup_ack: float = 0.0  #: fraction of the STEP_DONEs sent twice
    slip: float = 0.0  #: fraction of the moves in which the motor slips (ends short)
    slip_usteps: int = 1  #: how far short a slipping move ends, usteps
    close_after_s: float | None = None  #: emulator: close the port this long after the start
    close_for_s: float | None = None  #: emulator: for this long
    duration_s: float | None = None  #: emulator: stop after this long (None: when told)
    seed: int = 1  #: seed of the fault injection
    print_rate_hz: float = 5.0  #: most notes about received POSEs per second
    quiet: bool = False  #: notes only for faults and the port (``Note.always``)


@dataclass(frozen=True)
class Sent:
    """A frame PC1 sends: write ``data`` to the port unless ``fault == "dropped"``."""

    msg: p.Message
    seq: int
    data: bytes  #: the wire frame (one bit flipped if ``fault == "corrupted"``)
    fault: str | None = None  #: None, "dropped" or "corrupted"


@dataclass(frozen=True)
class Note:
    """A line for the operator, ``t_s`` seconds after the model started."""

    t_s: float
    text: str
    always: bool = False  #: shown even when quiet (faults, the port)


@dataclass(frozen=True)
class Trigger:
    """A frame of a HW_TRIGGER scan: where a real PC1 pulses the camera's trigger line."""

    t_s: float  #: when, s after the model started
    scan_id: int
    frame_index: int
    position_usteps: int  #: the stepper's position, usteps
    laser_on: bool  #: the laser's state (off for the dark frames)
    exposure_us: int  #: how long the stepper holds still for the camera, us
    motor_usteps: int | None = None  #: the motor's true position (differs after a slip), usteps


@dataclass(frozen=True)
class Motion:
    """One move of the motor as it really happened (a simulated camera's truth, not PC1's
    count): from ``start`` to ``end`` usteps between ``t0_s`` and ``t1_s`` (the model's clock,
    s); linear in between."""

    t0_s: float
    t1_s: float
    start: int
    end: int

    def position_at(self, t_s: float) -> int:
        """The motor's position at ``t_s`` (rounded to a microstep while moving), usteps."""
        if t_s <= self.t0_s:
            return self.start
        if t_s >= self.t1_s or self.t1_s <= self.t0_s:
            return self.end
        return round(self.start + (self.end - self.start) * (t_s - self.t0_s)
                     / (self.t1_s - self.t0_s))


Output = p.Frame | Sent | Note | Trigger


@dataclass
class _HwScan:
    """A HW_TRIGGER scan under way: its START, the frame positions and the next frame."""

    start: p.ScanCtrl
    positions: tuple[int, ...]
    next_index: int  # the next frame to trigger (== len(positions): all done)
    next_at: float  # when it is triggered, s


@dataclass(frozen=True)
class _Move:
    key: tuple[int, int]  # (scan_id, frame_index)
    target: int  # usteps
    done_at: float  # s


def flip_bit(chunk: bytes, rng: random.Random) -> bytes:
    """``chunk`` with one bit, chosen by ``rng``, flipped."""
    i = rng.randrange(len(chunk))
    b = bytearray(chunk)
    b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


class Pc1Model:
    """PC1's state and counters (see the module docstring); ``t0_s``: its start time, s.

    Call :meth:`receive` with every chunk of bytes from the port and :meth:`tick` at least by
    :meth:`next_event_s`; write what they return. Tell it when the port closes and opens again
    (:meth:`port_closed`, :meth:`port_reopened`: nothing is sent meanwhile) and whether each
    write succeeded (:meth:`written`).
    """

    def __init__(self, opts: Pc1Options, t0_s: float) -> None:
        self.opts = opts
        self.t0 = t0_s
        self.rng = random.Random(opts.seed)
        self.enc = p.Encoder()
        self.dec = p.Decoder(validate=True)
        self.dec.feed(b"\x00")  # every chunk below is fed with its delimiter
        self._rxbuf = b""
        self._out: list[Output] = []
        self.port_open = True
        self._closed_t = 0.0
        self._hb_period_s = 1.0 / opts.heartbeat_hz
        self.next_hb = t0_s
        # stepper and scan state
        self.position = 0
        self.last_done: tuple[int, int] | None = None
        self.moving: _Move | None = None
        self.acks: list[tuple[float, p.StepDone]] = []
        self.scanning = False
        self.scan_id: int | None = None
        self.laser_on = False
        self.hw: _HwScan | None = None
        self.triggers = 0
        # the motor's true state (for a simulated camera)
        self.slip_rng = random.Random(opts.seed * 7919 + 0x511)
        self.motor = 0
        self.motions: collections.deque[Motion] = collections.deque(maxlen=TRUTH_HISTORY)
        self.laser_events: collections.deque[tuple[float, bool]] = collections.deque(
            [(t0_s, False)], maxlen=TRUTH_HISTORY)
        self.trigger_log: collections.deque[Trigger] = collections.deque(maxlen=TRUTH_HISTORY)
        self.truth_version = 0
        self.slips = 0
        # counters
        self.rx_frames: collections.Counter[str] = collections.Counter()
        self.tx_frames: collections.Counter[str] = collections.Counter()
        self.tx_dropped: collections.Counter[str] = collections.Counter()
        self.tx_corrupted: collections.Counter[str] = collections.Counter()
        self.rx_bytes = self.rx_dropped = self.rx_corrupted = self.tx_blocked = 0
        self.rx_unexpected = 0
        self.steps: collections.Counter[str] = collections.Counter()
        self.scans: collections.Counter[str] = collections.Counter()
        self.nacks_received = 0
        self.last_rx_t: float | None = None
        self.longest_silence_s = 0.0
        self.closed: list[dict[str, float]] = []
        # poses
        self.pose_first: int | None = None
        self.pose_last: int | None = None
        self.pose_backwards = self.pose_skipped = self.pose_max_jump = 0
        self.pose_ages_us: list[int] = []
        self.pose_transit_us: list[int] = []
        self.last_pose_t = -math.inf
        self._next_print = 0.0
        self.profiles_known = 0
        # PC2 link
        self.pc2_hb: p.Heartbeat | None = None
        self.pc2_t: float | None = None
        self.pc2_up = False
        self.pc2_link_lost = 0
        self.pc2_heartbeats = 0
        self.pc2_version: int | None = None
        self.pc2_version_mismatches = 0
        self.rx_ignored = 0

    # ---- the interface ------------------------------------------------------------------

    def tick(self, now: float) -> list[Output]:
        """Finish a move that is done, send the acknowledgements and heartbeat due, check PC2."""
        if self.moving is not None and now >= self.moving.done_at:
            self._finish_move(now)
        while self.hw is not None and self.hw.next_index < len(self.hw.positions) and (
                now >= self.hw.next_at):
            self._trigger(self.hw)
        if self.acks:
            due = [a for a in self.acks if a[0] <= now]
            if due:
                self.acks = [a for a in self.acks if a[0] > now]
                for _, ack in due:
                    self._send(ack)
        if self.port_open and now >= self.next_hb:
            self._send(self._heartbeat(now))
            self.next_hb += self._hb_period_s
            if self.next_hb < now:  # fell behind (port closed): restart the grid
                self.next_hb = now + self._hb_period_s
        self._check_pc2(now)
        return self._take()

    def next_event_s(self) -> float:
        """The earliest time :meth:`tick` has something to do, s."""
        times = [self.next_hb, *(a[0] for a in self.acks)]
        if self.moving is not None:
            times.append(self.moving.done_at)
        if self.hw is not None and self.hw.next_index < len(self.hw.positions):
            times.append(self.hw.next_at)
        return min(times)

    def receive(self, data: bytes, now: float) -> list[Output]:
        """Take bytes from the port (any chunking); inject the receive faults, act on the frames.

        Faults are drawn per frame, i.e. per run of bytes between two 0x00 delimiters.
        """
        self.rx_bytes += len(data)
        parts = (self._rxbuf + data).split(b"\x00")
        self._rxbuf = parts.pop()
        if len(self._rxbuf) > 4 * p.MAX_ENCODED_SIZE:  # no delimiter for long: let it go
            parts.append(self._rxbuf)
            self._rxbuf = b""
        o, rng = self.opts, self.rng
        frames: list[p.Frame] = []
        for chunk in parts:
            if not chunk:
                continue
            if o.drop_rx and rng.random() < o.drop_rx:
                self.rx_dropped += 1
                continue
            if o.corrupt_rx and rng.random() < o.corrupt_rx:
                chunk = flip_bit(chunk, rng)
                self.rx_corrupted += 1
            frames.extend(self.dec.feed_frames(chunk + b"\x00"))
        for fr in frames:
            self._on_frame(fr, now)
        return self._take()

    def port_closed(self, now: float) -> None:
        """The port was closed at ``now``: nothing is sent until :meth:`port_reopened`."""
        self.port_open = False
        self._closed_t = now

    def port_reopened(self, now: float) -> None:
        """The port is open again (a partial frame received before is forgotten)."""
        self.port_open = True
        self._rxbuf = b""
        self.closed.append({"at_s": round(self._closed_t - self.t0, 3),
                            "for_s": round(now - self._closed_t, 3)})

    def written(self, sent: Sent, ok: bool) -> None:
        """Count a frame written to the port (``ok``) or refused by it (buffer full, gone)."""
        if ok:
            self.tx_frames[sent.msg.NAME] += 1
        else:
            self.tx_blocked += 1

    # ---- receiving ----------------------------------------------------------------------

    def _on_frame(self, fr: p.Frame, now: float) -> None:
        msg = fr.msg
        self.rx_frames[msg.NAME] += 1
        if self.last_rx_t is not None:
            self.longest_silence_s = max(self.longest_silence_s, now - self.last_rx_t)
        self.last_rx_t = now
        self._out.append(fr)
        if isinstance(msg, p.Heartbeat):
            self._on_heartbeat(msg, now)
        elif self.pc2_version not in (None, p.PROTOCOL_VERSION):
            self.rx_ignored += 1  # PC2 speaks another protocol version: not acted on
        elif isinstance(msg, p.Pose):
            self._on_pose(msg, now)
        elif isinstance(msg, p.Profile):
            if msg.valid_mask:
                self.profiles_known += 1
        elif isinstance(msg, p.StepReq):
            self._on_step(msg, fr.seq, now)
        elif isinstance(msg, p.ScanCtrl):
            self._on_scan_ctrl(msg, now, fr.seq)
        elif isinstance(msg, p.Nack):
            self.nacks_received += 1
            self._say(now, f"NACK from PC2: {message_fields(msg)}")
        else:
            self.rx_unexpected += 1

    def _on_heartbeat(self, msg: p.Heartbeat, now: float) -> None:
        if msg.sender != p.Node.PC2:
            self.rx_unexpected += 1
            return
        if msg.protocol_version != self.pc2_version and msg.protocol_version != (
                p.PROTOCOL_VERSION):
            self._say(now, f"PC2 speaks protocol version {msg.protocol_version}, this PC1 "
                           f"{p.PROTOCOL_VERSION}: ignoring it", always=True)
        self.pc2_version = msg.protocol_version
        if msg.protocol_version != p.PROTOCOL_VERSION:
            self.pc2_version_mismatches += 1
            self.pc2_t = None
            self._check_pc2(now)
            return
        self.pc2_hb, self.pc2_t = msg, now
        self.pc2_heartbeats += 1
        self._check_pc2(now)

    def _on_pose(self, pose: p.Pose, now: float) -> None:
        f = pose.frame
        if self.pose_first is None:
            self.pose_first = f
        elif self.pose_last is not None:
            if f <= self.pose_last:
                self.pose_backwards += 1
            else:
                jump = f - self.pose_last
                self.pose_skipped += jump - 1
                self.pose_max_jump = max(self.pose_max_jump, jump)
        self.pose_last = f
        self.pose_ages_us.append(pose.age_us)
        transit = int(now * 1e6) - pose.capture_time_us
        if 0 <= transit < MAX_TRANSIT_US:  # same monotonic clock: PC2 on this machine (a pty)
            self.pose_transit_us.append(transit)
        self.last_pose_t = now
        if not self.opts.quiet and now >= self._next_print:
            self._next_print = now + 1.0 / self.opts.print_rate_hz
            st = pose.status.name if isinstance(pose.status, p.PoseStatus) else pose.status
            self._say(now, f"POSE frame {f} x_c {pose.x_c_mm:.1f} y_c {pose.y_c_mm:.1f} x_b "
                           f"{pose.x_b_mm:.1f} y_b {pose.y_b_mm:.1f} mm heading "
                           f"{pose.heading_deg:.2f} deg v_b {pose.v_b_mm_s:.1f} mm/s {st} "
                           f"age {pose.age_us / 1000:.2f} ms")

    def _on_step(self, req: p.StepReq, seq: int, now: float) -> None:
        key = (req.scan_id, req.frame_index)
        self.steps["requests"] += 1
        o = self.opts
        if self.hw is not None:
            self.steps["bad_state"] += 1
            self._send(p.Nack(p.StepReq.MSG_ID, seq, p.NackReason.BAD_STATE))
            self._say(now, f"STEP_REQ scan {key[0]} frame {key[1]} during a HW_TRIGGER scan: "
                           "refused")
            return
        if self.moving is not None and self.moving.key == key:
            self.steps["repeat_while_moving"] += 1
            return
        if key == self.last_done:
            self.steps["duplicate"] += 1
            self._ack(now, p.StepDone(req.scan_id, req.frame_index, p.StepStatus.DUPLICATE,
                                      self.position))
            self._say(now, f"STEP_REQ scan {key[0]} frame {key[1]} again: DUPLICATE, not moved")
            return
        if self.moving is not None:
            self.steps["busy"] += 1
            self._send(p.Nack(p.StepReq.MSG_ID, seq, p.NackReason.BUSY))
            return
        if (self.last_done is not None and req.scan_id == self.last_done[0]
                and req.frame_index != self.last_done[1] + 1):
            self.steps["out_of_seq"] += 1
            self._ack(now, p.StepDone(req.scan_id, req.frame_index, p.StepStatus.OUT_OF_SEQ,
                                      self.position))
            self._say(now, f"STEP_REQ scan {key[0]} frame {key[1]}: OUT_OF_SEQ (last done "
                           f"{self.last_done[1]}), not moved")
            return
        if o.max_step is not None and abs(req.target_position_usteps - self.position) > o.max_step:
            self.steps["out_of_range"] += 1
            self._send(p.Nack(p.StepReq.MSG_ID, seq, p.NackReason.OUT_OF_RANGE))
            self._say(now, f"STEP_REQ scan {key[0]} frame {key[1]} to "
                           f"{req.target_position_usteps}: farther than --max-step "
                           f"{o.max_step}, refused")
            return
        self.moving = _Move(key, req.target_position_usteps, now + o.move_time_s)
        self._move_motor(now, now + o.move_time_s, req.target_position_usteps)
        if o.move_time_s == 0:
            self._finish_move(now)

    def _move_motor(self, t0: float, t1: float, target: int) -> None:
        """The motor's true move towards ``target`` (PC1's count), slipping at ``slip``."""
        end = self.motor + (target - self.position)
        o = self.opts
        if o.slip and end != self.motor and self.slip_rng.random() < o.slip:
            end -= o.slip_usteps if end > self.motor else -o.slip_usteps
            self.slips += 1
            self._say(t0, f"fault: the motor slipped {o.slip_usteps} usteps (PC1 counts "
                          f"{target})", always=True)
        self.motions.append(Motion(t0, t1, self.motor, end))
        self.motor = end
        self.truth_version += 1

    def _set_laser(self, now: float, on: bool) -> None:
        if on != self.laser_on:
            self.laser_events.append((now, on))
            self.truth_version += 1
        self.laser_on = on

    def _finish_move(self, now: float) -> None:
        m = self.moving
        assert m is not None
        self.moving = None
        self.position = m.target
        self.last_done = m.key
        self.steps["ok"] += 1
        self._ack(now, p.StepDone(m.key[0], m.key[1], p.StepStatus.OK, self.position))
        self._say(now, f"STEP_REQ scan {m.key[0]} frame {m.key[1]}: moved to {self.position} "
                       "usteps")

    def _ack(self, now: float, ack: p.StepDone) -> None:
        copies = 2 if self.opts.dup_ack and self.slip_rng.random() < self.opts.dup_ack else 1
        for _ in range(copies):
            if self.opts.ack_delay_s > 0:
                self.acks.append((now + self.opts.ack_delay_s, ack))
            else:
                self._send(ack)

    def _on_scan_ctrl(self, msg: p.ScanCtrl, now: float, seq: int = 0) -> None:
        cmd = msg.command
        name = cmd.name if isinstance(cmd, p.ScanCommand) else str(cmd)
        if cmd == p.ScanCommand.START:
            if msg.mode == p.ScanMode.HW_TRIGGER and not self._hw_possible(msg, seq, now):
                return
            if self.scanning:  # a new START ends the scan under way
                self.scans["aborted"] += 1
                self.hw = None
            self.scanning, self.scan_id = True, msg.scan_id
            self.last_done = None  # the step sequence begins afresh
            self.scans["started"] += 1
            if msg.mode == p.ScanMode.HW_TRIGGER:
                self._start_hw(msg, now)
                name += f" HW_TRIGGER ({msg.dark_frames} dark + {msg.frames} frames)"
        elif cmd in (p.ScanCommand.END, p.ScanCommand.ABORT):
            if self.scanning:
                self.scans["ended" if cmd == p.ScanCommand.END else "aborted"] += 1
            self.scanning = False
            if self.hw is not None:
                self.hw = None
                self._set_laser(now, False)
        elif cmd == p.ScanCommand.LASER_ON:
            self._set_laser(now, True)
        elif cmd == p.ScanCommand.LASER_OFF:
            self._set_laser(now, False)
        self._say(now, f"SCAN_CTRL scan {msg.scan_id} {name}")

    def _hw_possible(self, msg: p.ScanCtrl, seq: int, now: float) -> bool:
        """Whether this PC1 can run the HW_TRIGGER START ``msg``; NACKs it if not."""
        o = self.opts
        reason = None
        if not o.hw_trigger:
            reason, why = p.NackReason.UNSUPPORTED, "no camera trigger line"
        elif o.max_step is not None and max(msg.coarse_step_usteps, msg.fine_step_usteps) > (
                o.max_step):
            reason, why = p.NackReason.OUT_OF_RANGE, f"a step larger than --max-step {o.max_step}"
        if reason is None:
            return True
        self.scans["refused"] += 1
        self._send(p.Nack(p.ScanCtrl.MSG_ID, seq, reason))
        self._say(now, f"SCAN_CTRL scan {msg.scan_id} START HW_TRIGGER refused: {why}")
        return False

    def _start_hw(self, msg: p.ScanCtrl, now: float) -> None:
        """Go to the start position; the first frame is triggered once the stepper settled."""
        self.scans["hw_trigger"] += 1
        self.moving = None
        self.last_done = None
        self._set_laser(now, msg.dark_frames == 0)
        self.hw = _HwScan(msg, msg.frame_positions(), 0, now + self.opts.move_time_s)
        if msg.start_position_usteps != self.position:
            self._move_motor(now, now + self.opts.move_time_s, msg.start_position_usteps)
            self.position = msg.start_position_usteps

    def _trigger(self, hw: _HwScan) -> None:
        """Trigger frame ``hw.next_index`` at ``hw.next_at``; schedule the next one."""
        k, t = hw.next_index, hw.next_at
        st = hw.start
        if hw.positions[k] != self.position:
            self._move_motor(t - self.opts.move_time_s, t, hw.positions[k])
        self.position = hw.positions[k]
        self._set_laser(t, k >= st.dark_frames)
        self.last_done = (st.scan_id, k)
        self.triggers += 1
        trig = Trigger(t - self.t0, st.scan_id, k, self.position, self.laser_on,
                       st.exposure_us, self.motor)
        self.trigger_log.append(replace(trig, t_s=t))  # on the model's clock
        self.truth_version += 1
        self._out.append(trig)
        self._send(p.StepDone(st.scan_id, k, p.StepStatus.OK, self.position))
        hw.next_index = k + 1
        if hw.next_index == len(hw.positions):
            self._set_laser(t + st.exposure_us / 1e6, False)
            self._say(t, f"HW_TRIGGER scan {st.scan_id}: {len(hw.positions)} frames triggered")
            return
        settle = st.exposure_us / 1e6 + (
            self.opts.move_time_s if hw.positions[k + 1] != self.position else 0.0)
        hw.next_at = t + max(st.frame_period_ms / 1000, settle)

    def _check_pc2(self, now: float) -> None:
        up = self.pc2_t is not None and now - self.pc2_t < self.opts.pc2_lost_s
        if up != self.pc2_up:
            self.pc2_up = up
            if up:
                self._say(now, "link to PC2 up (heartbeat received)")
            else:
                self.pc2_link_lost += 1
                self._say(now, f"link to PC2 LOST (no heartbeat for {self.opts.pc2_lost_s:g} s)",
                          always=True)

    # ---- sending ------------------------------------------------------------------------

    def _state(self, now: float) -> p.RigState:
        if self.scanning:
            return p.RigState.SCANNING
        if now - self.last_pose_t < TRACKING_HOLD_S:
            return p.RigState.TRACKING
        return p.RigState.IDLE

    def _heartbeat(self, now: float) -> p.Heartbeat:
        return p.Heartbeat.from_stats(
            self.dec.stats(), state=self._state(now), uptime_ms=int((now - self.t0) * 1000),
            sender=p.Node.PC1, stepper_position_usteps=self.position,
            last_scan_frame=self.last_done[1] if self.last_done is not None else -1,
        )

    def _send(self, msg: p.Message) -> None:
        """Encode ``msg`` (nothing while the port is closed) and inject the send faults."""
        if not self.port_open:
            return
        seq = self.enc.next_seq(type(msg))
        data = self.enc.encode(msg)
        o, rng = self.opts, self.rng
        fault = None
        if o.drop_tx and rng.random() < o.drop_tx:
            self.tx_dropped[msg.NAME] += 1
            fault = "dropped"
        elif o.corrupt_tx and rng.random() < o.corrupt_tx:
            data = data[:1] + flip_bit(data[1:-1], rng) + data[-1:]
            self.tx_corrupted[msg.NAME] += 1
            fault = "corrupted"
        self._out.append(Sent(msg, seq, data, fault))

    def _say(self, now: float, text: str, always: bool = False) -> None:
        self._out.append(Note(now - self.t0, text, always))

    def _take(self) -> list[Output]:
        out, self._out = self._out, []
        return out

    # ---- summary ------------------------------------------------------------------------

    def summary(self, now: float, port: str) -> dict[str, Any]:
        """Counters of the run until ``now`` on ``port`` (its description) as a JSON-friendly
        dict. ``pose.age_ms_*``: the POSEs' own ``age_us``; ``pose.transit_ms_*``: reception
        time minus ``capture_time_us``, counted only when plausible (same clock), ms."""
        return {
            "port": port,
            "duration_s": round(now - self.t0, 3),
            "rx": self._rx_summary(),
            "tx": {
                "frames": dict(sorted(self.tx_frames.items())),
                "injected_drops": dict(sorted(self.tx_dropped.items())),
                "injected_corruptions": dict(sorted(self.tx_corrupted.items())),
                "blocked": self.tx_blocked,
            },
            "pose": self._pose_summary(),
            "profile": {"received": self.rx_frames.get("PROFILE", 0),
                        "with_known_values": self.profiles_known},
            "steps": {k: self.steps.get(k, 0) for k in
                      ("requests", "ok", "duplicate", "out_of_seq", "busy", "out_of_range",
                       "bad_state", "repeat_while_moving")},
            "stepper_position_usteps": self.position,
            "last_scan_frame": self.last_done[1] if self.last_done is not None else -1,
            "scans": {k: self.scans.get(k, 0) for k in
                      ("started", "ended", "aborted", "hw_trigger", "refused")},
            "frames_triggered": self.triggers,
            "motor_slips": self.slips,
            "motor_position_usteps": self.motor,
            "laser_on": self.laser_on,
            "pc2": {
                "heartbeats": self.pc2_heartbeats,
                "link_lost": self.pc2_link_lost,
                "protocol_version": self.pc2_version,
                "version_mismatches": self.pc2_version_mismatches,
                "last_heartbeat": message_fields(self.pc2_hb) if self.pc2_hb else None,
            },
            "nacks_received": self.nacks_received,
            "port_closed": list(self.closed),
        }

    def _rx_summary(self) -> dict[str, Any]:
        s = self.dec.stats()
        return {
            "bytes": self.rx_bytes,
            "frames": dict(sorted(self.rx_frames.items())),
            "frames_ok": s.frames_ok,
            "crc_errors": s.crc_errors,
            "length_errors": s.length_errors,
            "unknown_ids": s.unknown_ids,
            "cobs_errors": s.cobs_errors,
            "invalid_fields": s.invalid_fields,
            "frame_errors": s.frame_errors,
            "seq_gaps": s.seq_gaps,
            "seq_resets": s.seq_resets,
            "bytes_discarded": s.bytes_discarded,
            "unexpected": self.rx_unexpected,
            "ignored": self.rx_ignored,
            "injected_drops": self.rx_dropped,
            "injected_corruptions": self.rx_corrupted,
            "longest_silence_s": round(self.longest_silence_s, 3),
        }

    def _pose_summary(self) -> dict[str, Any]:
        ages = sorted(self.pose_ages_us)
        transit = sorted(self.pose_transit_us)
        return {
            "received": self.rx_frames.get("POSE", 0),
            "first_frame": self.pose_first,
            "last_frame": self.pose_last,
            "frames_skipped": self.pose_skipped,
            "max_frame_jump": self.pose_max_jump,
            "backwards": self.pose_backwards,
            "age_ms_median": _percentile_ms(ages, 50),
            "age_ms_p99": _percentile_ms(ages, 99),
            "transit_ms_median": _percentile_ms(transit, 50),
            "transit_ms_p99": _percentile_ms(transit, 99),
            "transit_samples": len(transit),
        }


def _percentile_ms(sorted_us: list[int], q: float) -> float | None:
    """Percentile ``q`` (0..100, nearest rank below) of sorted microseconds, in ms (3 places)."""
    if not sorted_us:
        return None
    return round(sorted_us[min(len(sorted_us) - 1, int(q / 100 * len(sorted_us)))] / 1000, 3)
