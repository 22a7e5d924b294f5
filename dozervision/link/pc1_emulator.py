"""An emulator of PC1: :class:`~.pc1_model.Pc1Model` in a loop on a serial port or a pty.

For the tests, the demo, and for trying a set-up before PC1 exists (``dozervision sim-pc1``).
The emulator runs the model over a port: a serial device or pyserial URL (:class:`SerialPort`)
or a pseudo-terminal pair it creates (:class:`PtyPort`: the tracker opens its other end, through
a symlink if one is given, so that the path stays the same when the emulator closes the pty
and makes a new one). It prints the model's notes (at most ``print_rate_hz`` received poses per
second), logs every frame received and sent (JSON lines, :class:`~.frame_log.FrameLog`), can
close the port for ``close_for_s`` seconds ``close_after_s`` seconds after the start (a pty then
vanishes for the other side, like a pulled USB adapter), and stops after ``duration_s``, on
SIGTERM (in the main thread), Ctrl-C or :meth:`Pc1Emulator.request_stop`. The frames of a
hardware-triggered scan are printed (and handed to ``on_trigger``, where a synthetic scan camera
can take its picture) instead of pulsing a trigger line.

A ``--pty LINK`` whose symlink points at a pty that is open (another emulator runs on it) is
refused: taking it over would cut the other emulator's PC2 off and delete the link on exit. A
symlink to a pty that no longer exists (an emulator that was killed) is taken over. A log that
cannot be written, at the start or later (disk full), stops the emulator with a one-line
:class:`~dozervision.errors.UserError`.

For simulation only, the emulator offers the motor's true state (its moves, slips included, the
laser's switching and the HW_TRIGGER frames) through a side channel that is not the wire:
:class:`MotorTruth`, an object a synthetic scan camera in the same process reads, which also
writes the state to a small JSON file (``--motor-state FILE``) for a camera in another process
(:meth:`MotorTruth.follow` reads it back). All times there are ``time.monotonic()`` s, one clock
for every process of the machine.
"""

from __future__ import annotations

import errno
import json
import math
import os
import select
import signal
import stat
import sys
import time
import tty
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.frame_log import FrameLog
from dozervision.link.pc1_model import Motion, Note, Pc1Model, Pc1Options, Sent, Trigger

__all__ = ["MotorTruth", "Pc1Emulator", "Port", "PtyPort", "SerialPort", "run_pc1_emulator",
           "summary_text"]

#: Longest wait for bytes in one turn of the loop, s.
_MAX_READ_WAIT_S = 0.05


# --------------------------------------------------------------------------------------------
# Ports
# --------------------------------------------------------------------------------------------


class Port:
    """What the emulator needs of a port."""

    path: str

    def read(self, timeout_s: float) -> bytes:  # pragma: no cover - interface
        """Bytes received within ``timeout_s`` (b"" if none)."""
        raise NotImplementedError

    def write(self, data: bytes) -> bool:  # pragma: no cover - interface
        """Write ``data`` without waiting; False if the port did not take it all."""
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def reopen(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def describe(self) -> str:
        return self.path


class PtyPort(Port):
    """A pseudo-terminal pair owned by the emulator; the other program opens the slave end.

    The emulator keeps its own descriptor of the slave (raw mode) so that the pty survives the
    other program closing and reopening it. Closing this port closes both ends and removes the
    symlink: the other side's reads and writes then fail, as with a pulled USB adapter.
    """

    def __init__(self, link: Path | None) -> None:
        self.link = link
        if link is not None:
            _check_link_free(link)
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


def _check_link_free(link: Path) -> None:
    """Refuse a ``--pty LINK`` that is not a symlink, or points at a pty that is open."""
    if not link.is_symlink():
        if link.exists():
            raise UserError(f"{link} exists and is not a symlink; choose another --pty LINK")
        return
    target = os.readlink(link)
    try:
        mode = os.stat(link).st_mode  # follows the link: the pty, while its master is open
    except OSError:
        return  # a stale link (its emulator was killed): taken over
    if stat.S_ISCHR(mode):
        raise UserError(f"{link} is in use: it points at {target}, an open pty (another "
                        "sim-pc1?); stop that one, remove the link, or choose another --pty LINK")
    raise UserError(f"{link} points at {target}, which is not a pty; choose another --pty LINK")


class SerialPort(Port):
    """A serial device or pyserial URL, opened 8N1 for exclusive use."""

    def __init__(self, port: str, baud: int) -> None:
        self.path = port
        self.baud = baud
        self.ser: Any = None
        self.reopen()

    def reopen(self) -> None:
        from dozervision.link.serial_link import open_port  # pyserial: only for a real port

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
# The motor's true state, for a simulated camera
# --------------------------------------------------------------------------------------------


class MotorTruth:
    """The motor's true state (moves, laser switches, HW_TRIGGER frames), thread-safe.

    The emulator calls :meth:`update` from its loop whenever the model's truth changed (and
    writes ``path``, if given, atomically but not fsynced: a JSON object ``{"motions":
    [[t0_s, t1_s, start, end], ...], "laser": [[t_s, on], ...], "triggers": [[t_s,
    frame_index, motor_usteps, laser_on], ...]}``, times ``time.monotonic()`` s, positions
    usteps). A camera calls :meth:`position_at`, :meth:`laser_at` and
    :meth:`triggers_after`; one made by :meth:`follow` re-reads the file when it changed.
    """

    def __init__(self, path: Path | None = None) -> None:
        import threading

        self.path = path
        self._lock = threading.Lock()
        self._motions: list[Motion] = []
        self._laser: list[tuple[float, bool]] = []
        self._triggers: list[tuple[float, int, int, bool]] = []
        self._follow: Path | None = None
        self._stamp: tuple[int, int] | None = None

    @classmethod
    def follow(cls, path: Path) -> MotorTruth:
        """A reader of the state file another process's emulator writes."""
        truth = cls()
        truth._follow = Path(path)
        return truth

    def update(self, model: Pc1Model) -> None:
        """Take the model's truth (and write the file)."""
        with self._lock:
            self._motions = list(model.motions)
            self._laser = list(model.laser_events)
            self._triggers = [(x.t_s, x.frame_index, x.motor_usteps if x.motor_usteps is not None
                               else x.position_usteps, x.laser_on) for x in model.trigger_log]
        if self.path is not None:
            # a simulation's channel between processes, not a result: replaced atomically but
            # not fsynced (an fsync per move would put the disk's flushes into PC1's timing)
            tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(self.to_json()) + "\n", encoding="utf-8")
            os.replace(tmp, self.path)

    def to_json(self) -> dict[str, Any]:
        with self._lock:
            return {"motions": [[m.t0_s, m.t1_s, m.start, m.end] for m in self._motions],
                    "laser": [[t, on] for t, on in self._laser],
                    "triggers": [list(x) for x in self._triggers]}

    def _refresh(self) -> None:
        if self._follow is None:
            return
        try:
            st = os.stat(self._follow)
        except OSError:
            return
        stamp = (st.st_mtime_ns, st.st_ino)
        if stamp == self._stamp:
            return
        try:
            doc = json.loads(self._follow.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return  # replaced while being read: the next call reads it
        with self._lock:
            self._stamp = stamp
            self._motions = [Motion(float(a), float(b), int(c), int(d))
                             for a, b, c, d in doc.get("motions", [])]
            self._laser = [(float(t), bool(on)) for t, on in doc.get("laser", [])]
            self._triggers = [(float(t), int(k), int(m), bool(on))
                              for t, k, m, on in doc.get("triggers", [])]

    @property
    def known(self) -> bool:
        """Whether any state has arrived (the emulator runs)."""
        self._refresh()
        with self._lock:
            return bool(self._laser or self._motions)

    def position_at(self, t_s: float) -> int:
        """The motor's true position at ``t_s`` (monotonic s), usteps (0 before any move)."""
        self._refresh()
        with self._lock:
            pos = 0
            for m in self._motions:
                if m.t0_s > t_s:
                    break
                pos = m.position_at(t_s)
            return pos

    def laser_at(self, t_s: float) -> bool:
        """Whether the laser was on at ``t_s`` (monotonic s)."""
        self._refresh()
        with self._lock:
            on = False
            for t, state in self._laser:
                if t > t_s:
                    break
                on = state
            return on

    def triggers_after(self, t_s: float) -> list[tuple[float, int, int, bool]]:
        """HW_TRIGGER frames after ``t_s``: (time s, frame index, motor usteps, laser on)."""
        self._refresh()
        with self._lock:
            return [x for x in self._triggers if x[0] > t_s]


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


class Pc1Emulator:
    """:class:`~.pc1_model.Pc1Model` on ``port``; :meth:`run` is its loop (one thread).

    ``log``: where to log every frame received and sent; ``out``: where to print (default
    stdout); ``on_trigger``: called with every frame of a HW_TRIGGER scan, in the loop;
    ``truth``: where to publish the motor's true state (:class:`MotorTruth`).
    """

    def __init__(self, port: Port, opts: Pc1Options, *, log: FrameLog | None = None,
                 out: TextIO | None = None,
                 on_trigger: Callable[[Trigger], None] | None = None,
                 truth: MotorTruth | None = None) -> None:
        self.truth = truth
        self._truth_version = -1
        self.port = port
        self.opts = opts
        self.log = log
        self.out = out or sys.stdout
        self.on_trigger = on_trigger
        self.log_error: str | None = None  #: why the log could not be written (run stopped)
        self.model = Pc1Model(opts, time.monotonic())
        self._stop = False
        self._close_at: float | None = None
        self._reopen_at: float | None = None

    def request_stop(self) -> None:
        """End :meth:`run` at its next turn (from another thread or a signal handler)."""
        self._stop = True

    def run(self) -> dict[str, Any]:
        """Run until ``duration_s``, SIGTERM, Ctrl-C or :meth:`request_stop`; the summary."""
        o = self.opts
        t0 = time.monotonic()
        self.model = Pc1Model(o, t0)
        self._truth_version = -1
        self._publish()
        end = t0 + o.duration_s if o.duration_s is not None else math.inf
        self._close_at = t0 + o.close_after_s if o.close_after_s is not None else None
        print(f"sim-pc1: PC1 emulator on {self.port.describe()} ({o.baud} baud); "
              "open that port on PC2", file=self.out, flush=True)
        old_term = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, self._on_sigterm)
        except ValueError:  # not the main thread
            old_term = None
        try:
            while not self._stop:
                now = time.monotonic()
                if now >= end:
                    break
                self._emit(self.model.tick(now))
                self._close_or_reopen(now)
                wake = min(end, self.model.next_event_s(),
                           *(t for t in (self._close_at, self._reopen_at) if t is not None))
                self._read(min(max(wake - time.monotonic(), 0.0), _MAX_READ_WAIT_S))
        except KeyboardInterrupt:
            pass
        finally:
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
        return self.model.summary(time.monotonic(), self.port.describe())

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        self._stop = True

    def _close_or_reopen(self, now: float) -> None:
        """The port fault: close the port at ``close_at``, reopen it ``close_for_s`` later."""
        o = self.opts
        if self._close_at is not None and now >= self._close_at:
            self._close_at = None
            self.port.close()
            self.model.port_closed(now)
            self._reopen_at = now + (o.close_for_s or 0.0)
            self._say(f"fault: port closed for {o.close_for_s:g} s")
        if self._reopen_at is not None and now >= self._reopen_at:
            try:
                self.port.reopen()
            except (UserError, OSError) as exc:
                self._say(f"reopening failed ({exc}); retrying")
                self._reopen_at = now + 0.1
            else:
                self._reopen_at = None
                self.model.port_reopened(now)
                self._say(f"port open again: {self.port.describe()}")

    def _read(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for bytes and give them to the model (sleep while closed)."""
        if not self.model.port_open:
            time.sleep(timeout_s)
            return
        try:
            data = self.port.read(timeout_s)
        except Exception as exc:  # noqa: BLE001 - e.g. the device went away
            self._say(f"read failed: {exc}")
            time.sleep(0.1)
            data = b""
        if data:
            self._emit(self.model.receive(data, time.monotonic()))

    def _publish(self) -> None:
        """Hand the motor's true state to :attr:`truth` when it changed."""
        if self.truth is not None and self.model.truth_version != self._truth_version:
            self._truth_version = self.model.truth_version
            self.truth.update(self.model)

    def _emit(self, outputs: list[p.Frame | Sent | Note | Trigger]) -> None:
        """Log, write and print what the model did, in order."""
        self._publish()  # before the STEP_DONE goes out: a camera sees the move first
        for x in outputs:
            if isinstance(x, Sent):
                self._log("tx", x.msg, x.seq, x.fault)
                if x.fault != "dropped":
                    self.model.written(x, self.port.write(x.data))
            elif isinstance(x, Note):
                if x.always or not self.opts.quiet:
                    self._print(x.t_s, x.text)
            elif isinstance(x, Trigger):
                if not self.opts.quiet:
                    self._print(x.t_s, f"trigger scan {x.scan_id} frame {x.frame_index} at "
                                       f"{x.position_usteps} usteps, laser "
                                       f"{'on' if x.laser_on else 'off'}")
                if self.on_trigger is not None:
                    self.on_trigger(x)
            else:
                self._log("rx", x.msg, x.seq)

    def _log(self, direction: str, msg: p.Message, seq: int, fault: str | None = None) -> None:
        """One frame to the log; a log that cannot be written stops the run."""
        if self.log is None:
            return
        try:
            self.log.frame(direction, msg, seq, fault)
        except UserError as exc:
            self.log_error = str(exc)  # names the file and why
            bad, self.log = self.log, None
            self._stop = True
            bad.close()

    def _say(self, text: str) -> None:
        """A line about the port (printed even when quiet)."""
        self._print(time.monotonic() - self.model.t0, text)

    def _print(self, t_s: float, text: str) -> None:
        print(f"sim-pc1 {t_s:8.3f} s  {text}", file=self.out, flush=True)


# --------------------------------------------------------------------------------------------
# One run, and its summary
# --------------------------------------------------------------------------------------------


def run_pc1_emulator(
    opts: Pc1Options,
    *,
    port: str | None = None,
    pty_link: Path | None = None,
    log_path: Path | None = None,
    summary_path: Path | None = None,
    out: TextIO | None = None,
    on_trigger: Callable[[Trigger], None] | None = None,
    motor_state_path: Path | None = None,
) -> dict[str, Any]:
    """Run the emulator on serial ``port``, or (None) on a new pty (symlinked at ``pty_link``).

    Prints to ``out`` (default stdout) as it goes and the summary at the end; logs frames to
    ``log_path`` and writes the summary as JSON to ``summary_path`` if given; with
    ``motor_state_path`` it keeps the motor's true state there (:class:`MotorTruth`). Returns the
    summary. Raises :class:`~dozervision.errors.UserError` for a port, log or summary file that
    cannot be opened or written (a log that fails during the run ends it, after the summary).
    """
    from dozervision.outputs import check_outputs

    out = out or sys.stdout
    check_outputs([log_path, summary_path, motor_state_path])  # before the port is taken
    log = _open_log(log_path) if log_path else None
    try:
        where: Port = SerialPort(port, opts.baud) if port is not None else PtyPort(pty_link)
    except UserError:
        _close_log(log)
        raise
    truth = MotorTruth(motor_state_path) if motor_state_path is not None else None
    emulator = Pc1Emulator(where, opts, log=log, out=out, on_trigger=on_trigger, truth=truth)
    try:
        summary = emulator.run()
    finally:
        where.close()
        _close_log(emulator.log)
    print(summary_text(summary), file=out, flush=True)
    if emulator.log_error:
        raise UserError(emulator.log_error)
    if summary_path:
        from dozervision.outputs import write_text

        write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    return summary


def _open_log(path: Path) -> FrameLog:
    """The frame log at ``path``, its first line (the ``log_open`` event) written: it can be
    written."""
    log = FrameLog(path)
    try:  # a full disk accepts the open and fails the first write: find out now
        log.event("log_open", "sim-pc1")
    except UserError:
        log.close()
        raise
    return log


def _close_log(log: FrameLog | None) -> None:
    """Close ``log`` (every line it took is in the file already: nothing can fail here)."""
    if log is not None:
        log.close()


def summary_text(s: dict[str, Any]) -> str:
    """The summary (:meth:`~.pc1_model.Pc1Model.summary`) as a few lines of text."""
    rx, tx, pose, steps = s["rx"], s["tx"], s["pose"], s["steps"]

    def counts(d: dict[str, int]) -> str:
        return ", ".join(f"{k} {v}" for k, v in d.items()) or "none"

    return "\n".join([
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
        f"scan frame {s['last_scan_frame']}; scans: {counts(s['scans'])}, frames triggered "
        f"{s['frames_triggered']}" + (f"; motor slips {s['motor_slips']}, motor at "
                                      f"{s['motor_position_usteps']} usteps"
                                      if s.get("motor_slips") else ""),
        f"  PC2 heartbeats {s['pc2']['heartbeats']}, link lost {s['pc2']['link_lost']}, "
        f"other protocol version {s['pc2']['version_mismatches']}; port closed "
        f"{len(s['port_closed'])} time(s)",
    ])
