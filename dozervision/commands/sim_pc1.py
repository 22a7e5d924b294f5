"""``dozervision sim-pc1``: an emulator of PC1, the real-time control computer.

For the tests, the demo, and for trying a set-up before PC1 exists. It speaks the protocol of
:mod:`dozervision.link.protocol` on a serial port (``--port``) or on a pseudo-terminal pair it
creates (``--pty [LINK]``: it prints the path of the pty's other end, which the tracker opens;
with LINK it also keeps a symlink LINK pointing at it, so that the path stays the same when the
emulator closes the pty and makes a new one for ``--close-for``).

What it does:

* sends HEARTBEATs (state, uptime, its receive counters, stepper position, last completed scan
  frame) at ``--heartbeat-hz``;
* prints (at most ``--print-rate`` poses per second) or logs (``--log``, JSON lines) what it
  receives; counts every frame by id, the decoder's errors and sequence gaps (= losses);
* models the stepper: a STEP_REQ is acknowledged with STEP_DONE OK after ``--move-time``
  (plus ``--ack-delay``); a repeat of the last completed (scan id, frame index) is re-acked
  DUPLICATE without moving; a repeat of the step being executed is ignored (its STEP_DONE
  follows); a request for another frame while moving gets NACK BUSY; within a scan, a frame
  index other than the next one is answered OUT_OF_SEQ without moving (the first request of a
  new scan id may have any index); with ``--max-step``, a step farther than that from the
  current position gets NACK OUT_OF_RANGE;
* injects faults: drop or corrupt (one flipped bit, always detected) a fraction of the frames
  received (``--drop-rx``, ``--corrupt-rx``) or sent (``--drop-tx``, ``--corrupt-tx``); delay
  acknowledgements; close the port for ``--close-for`` seconds ``--close-after`` seconds after
  the start (a pty then vanishes for the other side, like a pulled USB adapter);
* at the end (``--duration``, Ctrl-C or SIGTERM) prints a summary, and writes it as JSON with
  ``--summary``. ``pose.age_ms_*`` are the POSE's own ``age_us`` (capture to sending, by PC2's
  clock); ``pose.transit_ms_*`` are reception time minus ``capture_time_us``, counted only
  when that difference is plausible (0-10 s), i.e. when PC2 runs on the same machine and uses
  the same monotonic clock (over a pty).
"""

from __future__ import annotations

import argparse
import collections
import errno
import json
import math
import os
import random
import select
import signal
import sys
import time
import tty
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from dozervision.commands.argtypes import number
from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.serial_link import FrameLog, message_fields, open_port

# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


_fraction = number("a fraction 0..1", low=0, high=1)
_seconds = number("a time in s", low=0)
_positive = number("a positive number", low=0, low_open=True)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "sim-pc1", help="emulate PC1 (the control computer) on a serial port or a pty",
        description="PC1 emulator: heartbeats, a stepper model that acknowledges STEP_REQ, "
                    "counters of everything received, and fault injection.",
    )
    where = s.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial device or pyserial URL to open "
                                      "(e.g. /dev/ttyUSB1, socket://host:7000)")
    where.add_argument("--pty", nargs="?", const="", metavar="LINK",
                       help="create a pseudo-terminal pair and print the path the tracker "
                            "opens; with LINK also keep a symlink LINK to it")
    s.add_argument("--baud", type=int, default=p.BAUD, help="bit/s (default 115200)")
    s.add_argument("--heartbeat-hz", type=_positive, default=5.0,
                   help="PC1 heartbeat rate, Hz (default 5)")
    s.add_argument("--peer-heartbeat-hz", type=_positive, default=None,
                   help="PC2's heartbeat rate, Hz, for its link-lost time (default: the same)")
    s.add_argument("--move-time", type=_seconds, default=0.02, metavar="S",
                   help="stepper move time per STEP_REQ, s (default 0.02)")
    s.add_argument("--ack-delay", type=_seconds, default=0.0, metavar="S",
                   help="extra delay before each STEP_DONE, s")
    s.add_argument("--max-step", type=int, default=None, metavar="USTEPS",
                   help="refuse (NACK OUT_OF_RANGE) a STEP_REQ moving farther than this")
    for name, what in (("drop-rx", "drop"), ("drop-tx", "drop"), ("corrupt-rx", "corrupt"),
                       ("corrupt-tx", "corrupt")):
        way = "received" if name.endswith("rx") else "sent"
        s.add_argument(f"--{name}", type=_fraction, default=0.0, metavar="F",
                       help=f"{what} this fraction of the frames {way}")
    s.add_argument("--close-after", type=_seconds, metavar="S",
                   help="close the port S seconds after the start (with --close-for)")
    s.add_argument("--close-for", type=_seconds, metavar="S",
                   help="keep the port closed S seconds, then open it again")
    s.add_argument("--duration", type=_seconds, metavar="S",
                   help="stop after S seconds (default: at Ctrl-C or SIGTERM)")
    s.add_argument("--seed", type=int, default=1, help="seed of the fault injection")
    s.add_argument("--log", type=Path, metavar="FILE.jsonl",
                   help="JSON-lines log of every frame received and sent")
    s.add_argument("--summary", type=Path, metavar="FILE.json",
                   help="write the end-of-run summary as JSON")
    s.add_argument("--print-rate", type=_positive, default=5.0, metavar="HZ",
                   help="print at most this many received poses per second (default 5)")
    s.add_argument("--quiet", action="store_true", help="print only the summary")
    s.set_defaults(func=run_sim_pc1)


def run_sim_pc1(args: argparse.Namespace) -> int:
    if (args.close_after is None) != (args.close_for is None):
        raise UserError("--close-after and --close-for go together")
    if args.baud <= 0:
        raise UserError(f"--baud must be positive, got {args.baud}")
    if args.max_step is not None and args.max_step < 0:
        raise UserError(f"--max-step must be >= 0 usteps, got {args.max_step}")
    if args.pty == "" and args.close_for is not None:
        raise UserError("--close-for with --pty needs a LINK path (--pty /tmp/pc1) so that "
                        "the tracker finds the new pty")
    opts = SimOptions(
        baud=args.baud, heartbeat_hz=args.heartbeat_hz,
        peer_heartbeat_hz=args.peer_heartbeat_hz or args.heartbeat_hz,
        move_time_s=args.move_time, ack_delay_s=args.ack_delay, max_step=args.max_step,
        drop_rx=args.drop_rx,
        drop_tx=args.drop_tx, corrupt_rx=args.corrupt_rx, corrupt_tx=args.corrupt_tx,
        close_after_s=args.close_after, close_for_s=args.close_for, duration_s=args.duration,
        seed=args.seed, print_rate_hz=args.print_rate, quiet=args.quiet,
    )
    port: _Port
    if args.port is not None:
        port = _SerialPort(args.port, args.baud)
    else:
        port = _PtyPort(Path(args.pty) if args.pty else None)
    log = FrameLog(args.log) if args.log else None
    sim = Pc1Sim(port, opts, log=log)
    try:
        summary = sim.run()
    finally:
        port.close()
        if log is not None:
            log.close()
    print_summary(summary)
    if args.summary:
        try:
            args.summary.parent.mkdir(parents=True, exist_ok=True)
            args.summary.write_text(json.dumps(summary, indent=2) + "\n")
        except OSError as exc:
            raise UserError(f"cannot write {args.summary}: {exc.strerror or exc}") from None
    return 0


# --------------------------------------------------------------------------------------------
# Ports
# --------------------------------------------------------------------------------------------


class _Port:
    """What the emulator needs of a port."""

    path: str

    def read(self, timeout_s: float) -> bytes:  # pragma: no cover - interface
        raise NotImplementedError

    def write(self, data: bytes) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def reopen(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> str:
        return self.path


class _PtyPort(_Port):
    """A pseudo-terminal pair owned by the emulator; the other program opens the slave end.

    The emulator keeps its own descriptor of the slave (raw mode) so that the pty survives the
    other program closing and reopening it. Closing this port closes both ends and removes the
    symlink: the other side's reads and writes then fail, as with a pulled USB adapter.
    """

    def __init__(self, link: Path | None) -> None:
        self.link = link
        if link is not None and (link.exists() or link.is_symlink()) and not link.is_symlink():
            raise UserError(f"{link} exists and is not a symlink; choose another --pty LINK")
        self.master = self.slave = -1
        self._open()

    def _open(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        if self.link is not None:
            tmp = self.link.with_name(f".{self.link.name}.{os.getpid()}.tmp")
            try:
                tmp.unlink(missing_ok=True)
                os.symlink(self.path, tmp)
                os.replace(tmp, self.link)
            except OSError as exc:
                self.close()
                raise UserError(f"cannot create the symlink {self.link}: "
                                f"{exc.strerror or exc}") from None

    def describe(self) -> str:
        return f"{self.link} -> {self.path}" if self.link is not None else self.path

    def read(self, timeout_s: float) -> bytes:
        if self.master < 0:
            time.sleep(timeout_s)
            return b""
        ready, _, _ = select.select([self.master], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:  # EIO: no slave open (cannot happen while we hold one)
            if exc.errno == errno.EIO:
                time.sleep(timeout_s)
                return b""
            raise

    def write(self, data: bytes) -> bool:
        try:
            return os.write(self.master, data) == len(data)
        except (BlockingIOError, OSError):
            return False  # the other side is not reading: the pty buffer is full

    def close(self) -> None:
        if self.link is not None and self.link.is_symlink():
            try:
                if os.readlink(self.link) == self.path:
                    self.link.unlink()
            except OSError:
                pass
        for fd in (self.master, self.slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.master = self.slave = -1

    def reopen(self) -> None:
        self._open()


class _SerialPort(_Port):
    """A serial device or pyserial URL, opened 8N1 for exclusive use."""

    def __init__(self, port: str, baud: int) -> None:
        self.path = port
        self.baud = baud
        self.ser: Any = None
        self.reopen()

    def reopen(self) -> None:
        self.ser = open_port(self.path, self.baud, read_timeout_s=0.05, write_timeout_s=0.2)

    def read(self, timeout_s: float) -> bytes:
        if self.ser is None:
            time.sleep(timeout_s)
            return b""
        self.ser.timeout = timeout_s
        n = self.ser.in_waiting
        return self.ser.read(n if n > 0 else 1)

    def write(self, data: bytes) -> bool:
        try:
            self.ser.write(data)
            return True
        except Exception:  # noqa: BLE001 - a timeout or a vanished peer: count it, go on
            return False

    def close(self) -> None:
        if self.ser is not None:
            try:
                self.ser.close()
            except Exception:  # noqa: BLE001
                pass
            self.ser = None


# --------------------------------------------------------------------------------------------
# The emulator
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimOptions:
    """Settings of :class:`Pc1Sim`; times in s, rates in Hz, fractions 0..1."""

    baud: int = p.BAUD
    heartbeat_hz: float = 5.0
    peer_heartbeat_hz: float = 5.0
    move_time_s: float = 0.02
    ack_delay_s: float = 0.0
    max_step: int | None = None
    drop_rx: float = 0.0
    drop_tx: float = 0.0
    corrupt_rx: float = 0.0
    corrupt_tx: float = 0.0
    close_after_s: float | None = None
    close_for_s: float | None = None
    duration_s: float | None = None
    seed: int = 1
    print_rate_hz: float = 5.0
    quiet: bool = False


@dataclass
class _Move:
    key: tuple[int, int]
    target: int
    done_at: float


class Pc1Sim:
    """The emulator's state machine; :meth:`run` is its loop (one thread)."""

    def __init__(self, port: _Port, opts: SimOptions, *, log: FrameLog | None = None,
                 out: TextIO | None = None) -> None:
        self.port = port
        self.opts = opts
        self.log = log
        self.out = out or sys.stdout
        self.rng = random.Random(opts.seed)
        self.enc = p.Encoder()
        self.dec = p.Decoder(validate=True)
        self.dec.feed(b"\x00")  # every chunk below is fed with its delimiter
        self._rxbuf = b""
        self.t0 = time.monotonic()
        self.stop = False
        self.port_is_open = True
        # stepper and scan state
        self.position = 0
        self.last_done: tuple[int, int] | None = None
        self.moving: _Move | None = None
        self.acks: list[tuple[float, p.StepDone]] = []
        self.scanning = False
        self.scan_id: int | None = None
        self.laser_on = False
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

    # ---- output -------------------------------------------------------------------------

    def say(self, text: str, always: bool = False) -> None:
        if always or not self.opts.quiet:
            print(f"sim-pc1 {time.monotonic() - self.t0:8.3f} s  {text}", file=self.out,
                  flush=True)

    # ---- main loop ----------------------------------------------------------------------

    def run(self) -> dict[str, Any]:
        """Run until ``duration_s``, SIGTERM or Ctrl-C; return the summary dict."""
        o = self.opts
        hb_period = 1.0 / o.heartbeat_hz
        self.t0 = now = time.monotonic()
        end = now + o.duration_s if o.duration_s is not None else math.inf
        next_hb = now
        close_at = now + o.close_after_s if o.close_after_s is not None else None
        reopen_at: float | None = None
        closed_t = 0.0
        print(f"sim-pc1: PC1 emulator on {self.port.describe()} ({o.baud} baud); "
              "open that port on PC2", file=self.out, flush=True)
        old_term = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, self._on_sigterm)
        except ValueError:  # not the main thread
            old_term = None
        try:
            while not self.stop:
                now = time.monotonic()
                if now >= end:
                    break
                if self.moving is not None and now >= self.moving.done_at:
                    self._finish_move(now)
                if self.acks:
                    due = [a for a in self.acks if a[0] <= now]
                    if due:
                        self.acks = [a for a in self.acks if a[0] > now]
                        for _, ack in due:
                            self._send(ack)
                if self.port_is_open and now >= next_hb:
                    self._send(self._heartbeat(now))
                    next_hb += hb_period
                    if next_hb < now:
                        next_hb = now + hb_period
                self._check_pc2(now)
                if close_at is not None and now >= close_at:
                    close_at = None
                    self.port.close()
                    self.port_is_open = False
                    closed_t = now
                    reopen_at = now + (o.close_for_s or 0.0)
                    self.say(f"fault: port closed for {o.close_for_s:g} s", always=True)
                if reopen_at is not None and now >= reopen_at:
                    try:
                        self.port.reopen()
                    except (UserError, OSError) as exc:
                        self.say(f"reopening failed ({exc}); retrying", always=True)
                        reopen_at = now + 0.1
                    else:
                        reopen_at = None
                        self.port_is_open = True
                        self._rxbuf = b""
                        self.closed.append({"at_s": round(closed_t - self.t0, 3),
                                            "for_s": round(now - closed_t, 3)})
                        self.say(f"port open again: {self.port.describe()}", always=True)
                nxt = [end, next_hb]
                if self.moving is not None:
                    nxt.append(self.moving.done_at)
                nxt.extend(a[0] for a in self.acks)
                for t in (close_at, reopen_at):
                    if t is not None:
                        nxt.append(t)
                timeout = min(max(min(nxt) - time.monotonic(), 0.0), 0.05)
                if self.port_is_open:
                    try:
                        data = self.port.read(timeout)
                    except Exception as exc:  # noqa: BLE001 - e.g. the device went away
                        self.say(f"read failed: {exc}", always=True)
                        time.sleep(0.1)
                        data = b""
                    if data:
                        self._rx(data, time.monotonic())
                else:
                    time.sleep(timeout)
        except KeyboardInterrupt:
            pass
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        return self.summary(time.monotonic())

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self.stop = True

    # ---- receiving ----------------------------------------------------------------------

    def _rx(self, data: bytes, now: float) -> None:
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
                chunk = _flip_bit(chunk, rng)
                self.rx_corrupted += 1
            frames.extend(self.dec.feed_frames(chunk + b"\x00"))
        for fr in frames:
            self._on_frame(fr, now)

    def _on_frame(self, fr: p.Frame, now: float) -> None:
        msg = fr.msg
        name = msg.NAME
        self.rx_frames[name] += 1
        if self.last_rx_t is not None:
            self.longest_silence_s = max(self.longest_silence_s, now - self.last_rx_t)
        self.last_rx_t = now
        if self.log is not None:
            self.log.frame("rx", msg, fr.seq)
        if isinstance(msg, p.Pose):
            self._on_pose(msg, now)
        elif isinstance(msg, p.Profile):
            if msg.valid_mask:
                self.profiles_known += 1
        elif isinstance(msg, p.Heartbeat):
            if msg.sender != p.Node.PC2:
                self.rx_unexpected += 1
                return
            self.pc2_hb, self.pc2_t = msg, now
            self.pc2_heartbeats += 1
            self._check_pc2(now)
        elif isinstance(msg, p.StepReq):
            self._on_step(msg, fr.seq, now)
        elif isinstance(msg, p.ScanCtrl):
            self._on_scan_ctrl(msg)
        elif isinstance(msg, p.Nack):
            self.nacks_received += 1
            self.say(f"NACK from PC2: {message_fields(msg)}")
        else:
            self.rx_unexpected += 1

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
        if 0 <= transit < 10_000_000:  # same monotonic clock: PC2 on this machine (a pty)
            self.pose_transit_us.append(transit)
        self.last_pose_t = now
        if not self.opts.quiet and now >= self._next_print:
            self._next_print = now + 1.0 / self.opts.print_rate_hz
            st = pose.status.name if isinstance(pose.status, p.PoseStatus) else pose.status
            self.say(f"POSE frame {f} x_c {pose.x_c_mm:.1f} y_c {pose.y_c_mm:.1f} x_b "
                     f"{pose.x_b_mm:.1f} y_b {pose.y_b_mm:.1f} mm heading "
                     f"{pose.heading_deg:.2f} deg v_b {pose.v_b_mm_s:.1f} mm/s {st} "
                     f"age {pose.age_us / 1000:.2f} ms")

    def _on_step(self, req: p.StepReq, seq: int, now: float) -> None:
        key = (req.scan_id, req.frame_index)
        self.steps["requests"] += 1
        o = self.opts
        if self.moving is not None and self.moving.key == key:
            self.steps["repeat_while_moving"] += 1
            return
        if key == self.last_done:
            self.steps["duplicate"] += 1
            self._ack(now, p.StepDone(req.scan_id, req.frame_index, p.StepStatus.DUPLICATE,
                                      self.position))
            self.say(f"STEP_REQ scan {key[0]} frame {key[1]} again: DUPLICATE, not moved")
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
            self.say(f"STEP_REQ scan {key[0]} frame {key[1]}: OUT_OF_SEQ (last done "
                     f"{self.last_done[1]}), not moved")
            return
        if o.max_step is not None and abs(req.target_position_usteps - self.position) > o.max_step:
            self.steps["out_of_range"] += 1
            self._send(p.Nack(p.StepReq.MSG_ID, seq, p.NackReason.OUT_OF_RANGE))
            self.say(f"STEP_REQ scan {key[0]} frame {key[1]} to {req.target_position_usteps}: "
                     f"farther than --max-step {o.max_step}, refused")
            return
        self.moving = _Move(key, req.target_position_usteps, now + o.move_time_s)
        if o.move_time_s == 0:
            self._finish_move(now)

    def _finish_move(self, now: float) -> None:
        m = self.moving
        assert m is not None
        self.moving = None
        self.position = m.target
        self.last_done = m.key
        self.steps["ok"] += 1
        self._ack(now, p.StepDone(m.key[0], m.key[1], p.StepStatus.OK, self.position))
        self.say(f"STEP_REQ scan {m.key[0]} frame {m.key[1]}: moved to {self.position} usteps")

    def _ack(self, now: float, ack: p.StepDone) -> None:
        if self.opts.ack_delay_s > 0:
            self.acks.append((now + self.opts.ack_delay_s, ack))
        else:
            self._send(ack)

    def _on_scan_ctrl(self, msg: p.ScanCtrl) -> None:
        cmd = msg.command
        if cmd == p.ScanCommand.START:
            self.scanning, self.scan_id = True, msg.scan_id
            self.scans["started"] += 1
        elif cmd in (p.ScanCommand.END, p.ScanCommand.ABORT):
            self.scanning = False
            self.scans["ended" if cmd == p.ScanCommand.END else "aborted"] += 1
        elif cmd == p.ScanCommand.LASER_ON:
            self.laser_on = True
        elif cmd == p.ScanCommand.LASER_OFF:
            self.laser_on = False
        name = cmd.name if isinstance(cmd, p.ScanCommand) else str(cmd)
        self.say(f"SCAN_CTRL scan {msg.scan_id} {name}")

    def _check_pc2(self, now: float) -> None:
        up = self.pc2_t is not None and now - self.pc2_t < 3.0 / self.opts.peer_heartbeat_hz
        if up != self.pc2_up:
            self.pc2_up = up
            if up:
                self.say("link to PC2 up (heartbeat received)")
            else:
                self.pc2_link_lost += 1
                self.say("link to PC2 LOST (3 heartbeats missed)", always=True)

    # ---- sending ------------------------------------------------------------------------

    def _state(self, now: float) -> p.RigState:
        if self.scanning:
            return p.RigState.SCANNING
        if now - self.last_pose_t < 1.0:
            return p.RigState.TRACKING
        return p.RigState.IDLE

    def _heartbeat(self, now: float) -> p.Heartbeat:
        return p.Heartbeat.from_stats(
            self.dec.stats(), state=self._state(now), uptime_ms=int((now - self.t0) * 1000),
            sender=p.Node.PC1, stepper_position_usteps=self.position,
            last_scan_frame=self.last_done[1] if self.last_done is not None else -1,
        )

    def _send(self, msg: p.Message) -> None:
        if not self.port_is_open:
            return
        seq = self.enc.next_seq(type(msg))
        data = self.enc.encode(msg)
        o, rng = self.opts, self.rng
        fault = None
        if o.drop_tx and rng.random() < o.drop_tx:
            self.tx_dropped[msg.NAME] += 1
            fault = "dropped"
        elif o.corrupt_tx and rng.random() < o.corrupt_tx:
            data = data[:1] + _flip_bit(data[1:-1], rng) + data[-1:]
            self.tx_corrupted[msg.NAME] += 1
            fault = "corrupted"
        if self.log is not None:
            self.log.frame("tx", msg, seq, fault)
        if fault == "dropped":
            return
        if self.port.write(data):
            self.tx_frames[msg.NAME] += 1
        else:
            self.tx_blocked += 1

    # ---- summary ------------------------------------------------------------------------

    def summary(self, now: float) -> dict[str, Any]:
        """Counters of the run as a JSON-friendly dict."""
        s = self.dec.stats()
        ages = sorted(self.pose_ages_us)
        transit = sorted(self.pose_transit_us)

        def pct(q: float, values: list[int] = ages) -> float | None:
            if not values:
                return None
            return round(values[min(len(values) - 1, int(q / 100 * len(values)))] / 1000, 3)

        return {
            "port": self.port.describe(),
            "duration_s": round(now - self.t0, 3),
            "rx": {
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
                "injected_drops": self.rx_dropped,
                "injected_corruptions": self.rx_corrupted,
                "longest_silence_s": round(self.longest_silence_s, 3),
            },
            "tx": {
                "frames": dict(sorted(self.tx_frames.items())),
                "injected_drops": dict(sorted(self.tx_dropped.items())),
                "injected_corruptions": dict(sorted(self.tx_corrupted.items())),
                "blocked": self.tx_blocked,
            },
            "pose": {
                "received": self.rx_frames.get("POSE", 0),
                "first_frame": self.pose_first,
                "last_frame": self.pose_last,
                "frames_skipped": self.pose_skipped,
                "max_frame_jump": self.pose_max_jump,
                "backwards": self.pose_backwards,
                "age_ms_median": pct(50),
                "age_ms_p99": pct(99),
                "transit_ms_median": pct(50, transit),
                "transit_ms_p99": pct(99, transit),
                "transit_samples": len(transit),
            },
            "profile": {"received": self.rx_frames.get("PROFILE", 0),
                        "with_known_values": self.profiles_known},
            "steps": {k: self.steps.get(k, 0) for k in
                      ("requests", "ok", "duplicate", "out_of_seq", "busy", "out_of_range",
                       "repeat_while_moving")},
            "stepper_position_usteps": self.position,
            "last_scan_frame": self.last_done[1] if self.last_done is not None else -1,
            "scans": {k: self.scans.get(k, 0) for k in ("started", "ended", "aborted")},
            "laser_on": self.laser_on,
            "pc2": {
                "heartbeats": self.pc2_heartbeats,
                "link_lost": self.pc2_link_lost,
                "last_heartbeat": message_fields(self.pc2_hb) if self.pc2_hb else None,
            },
            "nacks_received": self.nacks_received,
            "port_closed": list(self.closed),
        }


def _flip_bit(chunk: bytes, rng: random.Random) -> bytes:
    """``chunk`` with one random bit flipped."""
    i = rng.randrange(len(chunk))
    b = bytearray(chunk)
    b[i] ^= 1 << rng.randrange(8)
    return bytes(b)


def print_summary(s: dict[str, Any], out: TextIO | None = None) -> None:
    """The summary as a few lines of text."""
    out = out or sys.stdout
    rx, tx, pose, steps = s["rx"], s["tx"], s["pose"], s["steps"]

    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in d.items()) or "none"

    lines = [
        f"sim-pc1 summary ({s['duration_s']:.1f} s on {s['port']}):",
        f"  received {counts(rx['frames'])}; {rx['bytes']} B",
        f"  errors: crc {rx['crc_errors']}, length {rx['length_errors']}, unknown id "
        f"{rx['unknown_ids']}, cobs {rx['cobs_errors']}, invalid fields {rx['invalid_fields']};"
        f" seq gaps (losses) {rx['seq_gaps']}, resets {rx['seq_resets']}",
        f"  injected: rx dropped {rx['injected_drops']}, rx corrupted "
        f"{rx['injected_corruptions']}, tx dropped {sum(tx['injected_drops'].values())}, "
        f"tx corrupted {sum(tx['injected_corruptions'].values())}",
        f"  sent {counts(tx['frames'])}; blocked {tx['blocked']}",
        f"  poses: frames {pose['first_frame']}..{pose['last_frame']}, skipped "
        f"{pose['frames_skipped']} (max jump {pose['max_frame_jump']}), backwards "
        f"{pose['backwards']}, age median {pose['age_ms_median']} ms p99 {pose['age_ms_p99']} "
        f"ms; longest silence {rx['longest_silence_s']:.3f} s",
        f"  steps: {counts(steps)}; stepper at {s['stepper_position_usteps']} usteps, last "
        f"scan frame {s['last_scan_frame']}",
        f"  PC2 heartbeats {s['pc2']['heartbeats']}, link lost {s['pc2']['link_lost']}; "
        f"port closed {len(s['port_closed'])} time(s)",
    ]
    print("\n".join(lines), file=out, flush=True)


__all__ = ["Pc1Sim", "SimOptions", "add_parsers", "print_summary", "run_sim_pc1"]
