"""The serial link from PC2 (this package) to PC1, the real-time control computer.

:class:`Link` owns one serial port and two threads:

* the **writer** sends, in this order of priority, the *reliable queue* (STEP_REQ, SCAN_CTRL,
  NACK and anything else given to :meth:`Link.send`; never dropped, kept across reconnects),
  then the latest POSE and the latest PROFILE. POSE and PROFILE are *latest-wins*: each has a
  one-slot outbox, and a newer one replaces one not yet sent (counted as *superseded*), so the
  caller never waits for the port and PC1 never gets a stale pose out of a queue. The writer
  also sends PC2's own HEARTBEAT at a fixed rate (riding along with the next POSE when one is
  due within a quarter of a period). It never puts bytes on the port faster than the line
  carries them (``pace``): after each write it waits the bytes' transmission time at the baud
  rate (10 bits per byte, 8N1), which a real UART does by itself in ``flush()`` (tcdrain) but a
  pseudo-terminal, ``socket://`` or ``loop://`` does not.
* **direct writes** (``direct_write``, device ports only): when the line is idle and nothing
  else is waiting, :meth:`Link.publish_pose` writes the POSE itself, with one non-blocking
  ``os.write`` that cannot wait for the port (whatever does not fit goes to the writer). The
  pose then does not wait for the writer thread to get the GIL, which in a process busy in
  Python code can take several switch intervals (5 ms each by default).
* the **reader** feeds every received byte to a validating :class:`~dozervision.link.protocol.
  Decoder`, keeps PC1's last HEARTBEAT (its state, stepper position, last completed scan frame)
  and hands STEP_DONE and NACK to :meth:`Link.request_step`. When the port vanishes (USB
  adapter pulled, pty closed: ``SerialException``/``OSError``) it reopens it with exponential
  back-off while the caller carries on; after a reconnect PC1's state is forgotten and relearned
  from its next heartbeat.

The link to PC1 is *up* while PC1's last HEARTBEAT (of this protocol version) is younger than
``pc1_lost_s`` (the rig's ``[serial] pc1_lost_after``, 0.6 s by default: three of PC1's 200 ms
heartbeat periods); each transition from up to lost is counted (``link_lost``). A PC1 heartbeat
of another protocol version never brings the link up: it is counted (``version_mismatches``)
and every other frame from PC1 is ignored until a heartbeat of this version arrives.
:attr:`Link.ever_up`, :attr:`Link.port_ever_open` and :meth:`LinkStats.trouble` say whether
the link ever worked, for a one-line report at the end of a run.

Times are ``time.monotonic()`` seconds unless a name says otherwise; POSE capture times are in
microseconds of the same clock (:func:`monotonic_us`), so the link can fill in the POSE's
``age_us`` at the moment it is sent.

Typical use by the tracker::

    with Link("/dev/ttyUSB0") as link:             # or Link.from_config(rig.serial)
        for frame in frames:
            arrival = time.monotonic()              # when the image arrived
            ...
            link.publish_pose(pose, arrival_s=arrival)
    print(link.stats().summary())                   # after close()
"""

from __future__ import annotations

import collections
import os
import termios
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, fields, replace
from enum import IntEnum
from typing import Any

import serial

from dozervision.config import SerialConfig
from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.frame_log import FrameLog, message_fields

__all__ = [
    "DEFAULT_HEARTBEAT_HZ",
    "DEFAULT_PC1_LOST_S",
    "FrameLog",
    "Link",
    "LinkCounters",
    "LinkError",
    "LinkStats",
    "PoseWrite",
    "StepRefused",
    "StepTimeout",
    "message_fields",
    "monotonic_us",
    "open_port",
    "tx_time_s",
]

#: Default rate of PC2's HEARTBEAT, Hz (the protocol's: one at least every 200 ms).
DEFAULT_HEARTBEAT_HZ = p.HEARTBEAT_HZ
#: Default time without a PC1 HEARTBEAT after which the link counts as lost, s (the rig's
#: ``[serial] pc1_lost_after``).
DEFAULT_PC1_LOST_S = p.LINK_LOST_S
_PORT_ERRORS = (serial.SerialException, OSError, termios.error)
_U32 = 0xFFFF_FFFF


class LinkError(UserError):
    """The serial port cannot be opened (a one-line message for the user)."""


class StepTimeout(TimeoutError):
    """No STEP_DONE for a STEP_REQ within the time allowed (all retries used)."""


class StepRefused(RuntimeError):
    """PC1 answered a STEP_REQ with a NACK (other than BUSY)."""

    def __init__(self, nack: p.Nack, request: p.StepReq) -> None:
        reason = nack.reason.name if isinstance(nack.reason, IntEnum) else str(nack.reason)
        super().__init__(
            f"PC1 refused STEP_REQ scan {request.scan_id} frame {request.frame_index}: {reason}"
        )
        self.nack = nack
        self.request = request


def monotonic_us() -> int:
    """``time.monotonic()`` in integer microseconds: the clock of POSE ``capture_time_us``."""
    return time.monotonic_ns() // 1000


def tx_time_s(n_bytes: int, baud: int = p.BAUD) -> float:
    """Time ``n_bytes`` take on an 8N1 line of ``baud`` bit/s (10 bits per byte), s."""
    return n_bytes * p.BITS_PER_BYTE_8N1 / baud


def open_port(
    port: str,
    baud: int = p.BAUD,
    *,
    read_timeout_s: float = 0.05,
    write_timeout_s: float = 0.5,
    exclusive: bool = True,
) -> serial.SerialBase:
    """Open ``port`` 8N1 without flow control: a device path or any pyserial URL.

    Device paths (``/dev/ttyUSB0``, ``/dev/serial/by-id/...``, a pty) are locked for exclusive
    use (``flock``) when ``exclusive``; URLs (``socket://host:port``, ``loop://``, ``rfc2217://``)
    are opened as they are. Raises :class:`LinkError` with a one-line reason.
    """
    kwargs: dict[str, Any] = dict(
        baudrate=baud, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
        stopbits=serial.STOPBITS_ONE, timeout=read_timeout_s, write_timeout=write_timeout_s,
        xonxoff=False, rtscts=False, dsrdtr=False,
    )
    if exclusive and "://" not in port:
        kwargs["exclusive"] = True
    try:
        return serial.serial_for_url(port, **kwargs)
    except (serial.SerialException, OSError, ValueError) as exc:
        text = str(exc)
        if "exclusively lock" in text:
            raise LinkError(f"serial port {port} is in use by another program") from None
        raise LinkError(f"cannot open serial port {port}: {_strip_errno(text)}") from None


def _strip_errno(text: str) -> str:
    # pyserial: "[Errno 2] could not open port X: [Errno 2] No such file or directory: 'X'"
    return text.rsplit("] ", 1)[-1] if text.startswith("[Errno") else text


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseWrite:
    """When one POSE went out: for the latency from frame arrival to last byte written."""

    frame: int  #: the POSE's frame number
    arrival_s: float  #: the caller's frame-arrival time, time.monotonic() s
    written_s: float  #: write() and flush() of the bytes returned, time.monotonic() s
    batch_bytes: int  #: bytes of that write (the POSE is its last frame, or followed by a
    #: heartbeat that rides along), bytes
    direct: bool = False  #: written by publish_pose itself (write() only: no flush(), which
    #: on a real UART would wait for the transmission)

    @property
    def latency_s(self) -> float:
        """Frame arrival -> last byte handed to the port and drained, s."""
        return self.written_s - self.arrival_s

    def tx_time_s(self, baud: int = p.BAUD) -> float:
        """Transmission time of the batch at ``baud`` bit/s, 8N1, s."""
        return tx_time_s(self.batch_bytes, baud)


@dataclass
class LinkCounters:
    """The cumulative counters of a :class:`Link`, mutated with the link's lock held.

    Each has the name and meaning of the :class:`LinkStats` field it becomes (see there);
    :meth:`snapshot` hands them over by name, so the order of the fields does not matter.
    """

    sent: collections.Counter[str] = field(default_factory=collections.Counter)
    bytes_sent: int = 0
    poses_published: int = 0
    poses_superseded: int = 0
    profiles_published: int = 0
    profiles_superseded: int = 0
    frames_unsent: int = 0
    write_errors: int = 0
    write_timeouts: int = 0
    retransmits: int = 0
    reconnects: int = 0
    open_failures: int = 0
    port_lost: int = 0
    link_lost: int = 0
    received: collections.Counter[str] = field(default_factory=collections.Counter)
    rx_unexpected: int = 0
    rx_bytes: int = 0
    step_requests: int = 0
    step_retries: int = 0
    step_timeouts: int = 0
    late_acks: int = 0
    nacks: int = 0
    scan_frames: int = 0
    version_mismatches: int = 0

    def snapshot(self) -> dict[str, Any]:
        """The counters by field name; the per-message counts as plain dicts (copies)."""
        return {f.name: dict(v) if isinstance(v := getattr(self, f.name), dict) else v
                for f in fields(self)}


@dataclass(frozen=True)
class LinkStats:
    """Counters of a :class:`Link` (a snapshot; cumulative over reconnects)."""

    port: str
    baud: int
    port_open: bool  #: the port is open now
    link_up: bool  #: PC1's last heartbeat is younger than pc1_lost_s
    port_ever_open: bool  #: the port was open at some time since start()
    ever_up: bool  #: a PC1 heartbeat of this protocol version arrived at some time
    last_open_error: str | None  #: why the port could not be opened, the last time it failed
    log_error: str | None  #: why the JSON-lines log stopped (it is then closed), or None
    pc1_protocol_version: int | None  #: protocol_version of PC1's last heartbeat
    sent: dict[str, int]  #: frames written, by message name
    bytes_sent: int
    poses_published: int  #: publish_pose() calls
    poses_superseded: int  #: replaced in the outbox by a newer pose before being sent
    profiles_published: int
    profiles_superseded: int
    frames_unsent: int  #: encoded but not written (port lost during the write): seq gaps at PC1
    write_errors: int  #: writes that failed because the port vanished
    write_timeouts: int  #: writes not finished within write_timeout_s
    retransmits: int  #: reliable frames written again after a failed write
    reconnects: int  #: successful reopenings after the port vanished
    open_failures: int  #: failed attempts to reopen
    port_lost: int  #: times the port vanished
    link_lost: int  #: transitions link up -> lost
    received: dict[str, int]  #: valid frames received, by message name
    rx_unexpected: int  #: valid frames PC1 never sends (wrong direction, PC2 heartbeats)
    rx_bytes: int
    decoder: p.DecoderStats  #: the validating decoder's counters (errors, seq gaps)
    step_requests: int  #: request_step() calls
    step_retries: int  #: STEP_REQ sent again after an acknowledgement timeout
    step_timeouts: int  #: request_step() calls that ran out of time
    late_acks: int  #: STEP_DONE nobody was waiting for (e.g. answer to an earlier retry)
    nacks: int  #: NACK frames received
    scan_frames: int  #: STEP_DONE reports of a HW_TRIGGER scan (see Link.take_scan_frames)
    version_mismatches: int  #: PC1 heartbeats of another protocol version
    pc1: p.Heartbeat | None  #: PC1's last heartbeat since the last (re)connect
    pc1_heartbeat_age_s: float | None  #: its age, s
    pose_latency_median_s: float | None  #: frame arrival -> last byte written, s
    pose_latency_p99_s: float | None

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        d = asdict(self)
        d["pc1"] = message_fields(self.pc1) if self.pc1 is not None else None
        return d

    def trouble(self) -> str | None:
        """One line saying why the link to PC1 never worked or stopped logging, or None."""
        where = f"serial link {self.port}"
        if not self.port_ever_open:
            why = self.last_open_error or "it could not be opened"
            return f"{where}: the port never opened ({why})"
        if self.pc1_protocol_version not in (None, p.PROTOCOL_VERSION) and not self.link_up:
            return (f"{where}: PC1 speaks protocol version {self.pc1_protocol_version}, PC2 "
                    f"version {p.PROTOCOL_VERSION}: nothing from PC1 was used")
        if not self.ever_up:
            d = self.decoder
            heard = (f"; {d.frame_errors} frames rejected ({d.crc_errors} CRC errors: another "
                     "baud rate or protocol version?)" if d.frame_errors else "")
            return (f"{where}: no heartbeat from PC1 ever arrived ({self.rx_bytes} B "
                    f"received{heard})")
        if self.log_error:
            return f"{where}: the frame log stopped: {self.log_error}"
        return None

    def summary(self) -> str:
        """A few human-readable lines."""
        d = self.decoder
        lat = ""
        if self.pose_latency_median_s is not None:
            lat = (f"; pose latency median {self.pose_latency_median_s * 1e3:.2f} ms, "
                   f"p99 {self.pose_latency_p99_s * 1e3:.2f} ms (arrival -> written)")
        return "\n".join([
            f"link {self.port} @ {self.baud}: sent {_counts(self.sent)}, {self.bytes_sent} B",
            f"  poses published {self.poses_published}, superseded {self.poses_superseded}; "
            f"profiles published {self.profiles_published}, superseded "
            f"{self.profiles_superseded}{lat}",
            f"  received {_counts(self.received)}; errors crc {d.crc_errors} length "
            f"{d.length_errors} unknown-id {d.unknown_ids} cobs {d.cobs_errors} invalid "
            f"{d.invalid_fields}; seq gaps {d.seq_gaps}; unexpected {self.rx_unexpected}",
            f"  port lost {self.port_lost}, reconnects {self.reconnects}, link lost "
            f"{self.link_lost}; write errors {self.write_errors}, timeouts "
            f"{self.write_timeouts}, unsent {self.frames_unsent}",
            f"  steps requested {self.step_requests}, retries {self.step_retries}, timeouts "
            f"{self.step_timeouts}, late acks {self.late_acks}, nacks {self.nacks}; "
            f"hardware-triggered frames {self.scan_frames}; PC1 heartbeats of another "
            f"protocol version {self.version_mismatches}",
        ])


def _counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "nothing"


def _percentile(sorted_values: list[float], q: float) -> float:
    """Percentile ``q`` (0..100) of sorted values, linear interpolation."""
    if len(sorted_values) == 1:
        return sorted_values[0]
    x = (len(sorted_values) - 1) * q / 100.0
    i = int(x)
    j = min(i + 1, len(sorted_values) - 1)
    return sorted_values[i] + (sorted_values[j] - sorted_values[i]) * (x - i)


# --------------------------------------------------------------------------------------------
# The link
# --------------------------------------------------------------------------------------------


@dataclass
class _Out:
    """A reliable frame: encoded once (its seq is kept if it has to be written again)."""

    msg: p.Message
    seq: int
    data: bytes
    tries: int = 0


@dataclass
class _Slot:
    msg: p.Message
    arrival_s: float


@dataclass
class _Carry:
    """The unwritten rest of a direct write (the port's buffer was full): the writer's next."""

    data: bytes
    frames: list[tuple[p.Message, int, bytes]]
    poses: list[tuple[int, float]]  # (frame, arrival_s)


@dataclass
class _Batch:
    """One write of the writer thread, and when it started and ended (time.monotonic() s)."""

    ser: serial.SerialBase
    reliable: list[_Out]  #: the reliable frames in it (requeued if the write fails)
    frames: list[tuple[p.Message, int, bytes]]  #: every frame in it, in order
    poses: list[tuple[int, float]]  #: (frame, arrival_s) of its POSEs
    data: bytes
    t0: float = 0.0
    t1: float = 0.0


@dataclass
class _Waiter:
    request: p.StepReq
    seqs: set[int] = field(default_factory=set)
    ack: p.StepDone | None = None
    nack: p.Nack | None = None


class Link:
    """Publisher of PC2's messages to PC1 over one serial port (see the module docstring).

    ``port``: device path or pyserial URL; ``baud``: bit/s (8N1). ``heartbeat_hz``: rate of
    PC2's HEARTBEAT; ``pc1_lost_s``: time without a PC1 HEARTBEAT after which the link counts
    as lost, s (the rig's ``[serial] pc1_lost_after``). ``ack_timeout_s``: how long
    :meth:`request_step` waits for a STEP_DONE before sending the request again.
    ``write_timeout_s``: longest a single write may block.
    ``log``: path of a JSON-lines log of every frame (:class:`FrameLog`), or None.
    ``pace``: never write faster than the baud rate (see the module docstring).
    ``stamp_age``: set each POSE's ``age_us`` when it is sent, from its ``capture_time_us``
    (which must then be :func:`monotonic_us` clock; a capture time in the future is left alone).
    ``direct_write``: let :meth:`publish_pose` write an idle line itself (see the module doc).
    ``wait_for_port``: if the port cannot be opened at :meth:`start`, keep trying in the
    background instead of raising :class:`LinkError`. ``reconnect_backoff_s``: first and
    longest wait between two attempts to reopen a vanished port, s (doubling in between).
    ``on_message``: called in the reader thread with every valid frame received and its seq
    (keep it short).
    """

    def __init__(
        self,
        port: str,
        baud: int = p.BAUD,
        *,
        heartbeat_hz: float = DEFAULT_HEARTBEAT_HZ,
        pc1_lost_s: float = DEFAULT_PC1_LOST_S,
        ack_timeout_s: float = 1.0,
        write_timeout_s: float = 0.5,
        log: str | os.PathLike[str] | None = None,
        exclusive: bool = True,
        pace: bool = True,
        stamp_age: bool = True,
        direct_write: bool = True,
        state: p.RigState = p.RigState.TRACKING,
        wait_for_port: bool = False,
        reconnect_backoff_s: tuple[float, float] = (0.05, 0.5),
        latency_history: int = 200_000,
        on_message: Callable[[p.Message, int], None] | None = None,
    ) -> None:
        if heartbeat_hz <= 0 or pc1_lost_s <= 0:
            raise ValueError("heartbeat_hz and pc1_lost_s must be positive")
        if baud <= 0 or ack_timeout_s <= 0 or write_timeout_s <= 0:
            raise ValueError("baud, ack_timeout_s and write_timeout_s must be positive")
        self.port = port
        self.baud = baud
        self.heartbeat_period_s = 1.0 / heartbeat_hz
        self.pc1_lost_s = pc1_lost_s
        self.ack_timeout_s = ack_timeout_s
        self.write_timeout_s = write_timeout_s
        self.exclusive = exclusive
        self.pace = pace
        self.stamp_age = stamp_age
        self.direct_write = direct_write
        self.state = p.RigState(state)
        self.wait_for_port = wait_for_port
        self.reconnect_backoff_s = reconnect_backoff_s
        self.on_message = on_message
        self._log_path = log
        self._log: FrameLog | None = None

        self._cv = threading.Condition()
        self._io_lock = threading.Lock()  # held while a write is in progress or a port closes
        self._stop = threading.Event()
        self._ser: serial.SerialBase | None = None
        self._encoder = p.Encoder()
        self._decoder = p.Decoder(validate=True)
        self._reliable: collections.deque[_Out] = collections.deque()
        self._pose: _Slot | None = None
        self._profile: _Slot | None = None
        self._carry: _Carry | None = None
        self._waiters: dict[tuple[int, int], _Waiter] = {}
        self._started = self._closing = self._closed = False
        self._t0 = time.monotonic()
        self._next_hb = self._t0
        self._line_free_at = 0.0
        self._pc1: p.Heartbeat | None = None
        self._pc1_t: float | None = None
        self._was_up = False
        self._ever_up = self._ever_open = False
        self._open_error: str | None = None
        self._log_error: str | None = None
        self._pc1_version: int | None = None
        self._hw_scans: set[int] = set()  # scan ids of the HW_TRIGGER scans under way
        self._scan_frames: collections.deque[p.StepDone] = collections.deque(maxlen=65536)
        self._writes: collections.deque[PoseWrite] = collections.deque(maxlen=latency_history)
        self._writer: threading.Thread | None = None
        self._reader: threading.Thread | None = None
        self._counters = LinkCounters()  # mutated with self._cv held

    @classmethod
    def from_config(cls, cfg: SerialConfig, port: str | None = None, **kwargs: Any) -> Link:
        """Link from the rig's ``[serial]`` section (``port`` overrides its port)."""
        kwargs.setdefault("ack_timeout_s", cfg.ack_timeout_s)
        kwargs.setdefault("pc1_lost_s", getattr(cfg, "pc1_lost_s", DEFAULT_PC1_LOST_S))
        return cls(port or cfg.port, cfg.baud, **kwargs)

    # ---- life cycle ---------------------------------------------------------------------

    def start(self) -> Link:
        """Open the port and start the threads (raises :class:`LinkError` unless
        ``wait_for_port``). Returns self."""
        if self._started:
            return self
        if self._log_path is not None:
            self._log = FrameLog(self._log_path)
        try:
            self._ser = self._open()
        except LinkError as exc:
            if not self.wait_for_port:
                self._close_log()
                raise
            with self._cv:
                self._counters.open_failures += 1
                self._open_error = str(exc)
            self._event("open_failed", str(exc))
        else:
            self._ever_open = True
            self._event("port_open", self.port)
        self._started = True
        self._t0 = self._next_hb = time.monotonic()
        self._writer = threading.Thread(target=self._writer_loop, name="link-writer",
                                        daemon=True)
        self._reader = threading.Thread(target=self._reader_loop, name="link-reader",
                                        daemon=True)
        self._writer.start()
        self._reader.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued (up to ``timeout_s``), stop the threads, close the port and log.

        Frames still unsent then (port down) are counted in ``frames_unsent``.
        """
        if self._closed:
            return
        self._closed = True
        if self._started:
            with self._cv:
                self._closing = True
                self._cv.notify_all()
            assert self._writer is not None and self._reader is not None
            self._writer.join(timeout_s)
            self._stop.set()
            with self._cv:
                left = len(self._reliable) + (self._pose is not None) + (
                    self._profile is not None) + (len(self._carry.frames) if self._carry else 0)
                self._counters.frames_unsent += left
                self._reliable.clear()
                self._pose = self._profile = self._carry = None
                self._cv.notify_all()
                ser = self._ser
            if ser is not None:
                with self._io_lock:
                    _cancel_read(ser)
            self._reader.join(2.0)
            self._writer.join(1.0)
            with self._io_lock, self._cv:
                if self._ser is not None:
                    _close_quietly(self._ser)
                    self._ser = None
        self._close_log()

    def __enter__(self) -> Link:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- publishing ---------------------------------------------------------------------

    def publish_pose(self, pose: p.Pose, arrival_s: float | None = None) -> None:
        """Hand the latest POSE to the writer; never blocks on the port.

        ``arrival_s``: when the frame the pose was measured from arrived (time.monotonic()
        seconds; default: now), for the latency record (:meth:`pose_writes`). A pose not yet
        sent is replaced (counted as superseded). Raises ValueError if a field does not fit
        or is impossible (:func:`~.protocol.field_error`), since PC1 would reject it.
        """
        self._check(pose, p.Pose)
        arrival = time.monotonic() if arrival_s is None else arrival_s
        with self._cv:
            self._counters.poses_published += 1
            ser = self._ser
            fd = getattr(ser, "fd", None) if isinstance(ser, serial.Serial) else None
            if (self.direct_write and isinstance(fd, int) and not self._busy
                    and not self._has_data_locked() and not self._closing
                    and time.monotonic() >= self._line_free_at):
                frames = [self._encode_locked(self._stamped(pose))]
                if time.monotonic() >= self._next_hb:
                    frames.append(self._encode_locked(self._heartbeat()))
                    self._advance_hb(time.monotonic())
                self._busy = True
            else:
                if self._pose is not None:
                    self._counters.poses_superseded += 1
                self._pose = _Slot(pose, arrival)
                self._cv.notify()
                return
        self._write_direct(ser, fd, frames, pose.frame, arrival)

    def publish_profile(self, profile: p.Profile, arrival_s: float | None = None) -> None:
        """Hand the latest PROFILE to the writer (latest-wins like :meth:`publish_pose`)."""
        self._check(profile, p.Profile)
        slot = _Slot(profile, time.monotonic() if arrival_s is None else arrival_s)
        with self._cv:
            self._counters.profiles_published += 1
            if self._profile is not None:
                self._counters.profiles_superseded += 1
            self._profile = slot
            self._cv.notify()

    def send(self, msg: p.Message) -> int:
        """Queue ``msg`` reliably (never dropped; resent after a failed write). Returns its seq.

        POSE and PROFILE go to their latest-wins outboxes instead (returns -1); HEARTBEATs are
        the link's own and are refused.
        """
        if isinstance(msg, p.Pose):
            self.publish_pose(msg)
            return -1
        if isinstance(msg, p.Profile):
            self.publish_profile(msg)
            return -1
        if isinstance(msg, p.Heartbeat):
            raise ValueError("the link sends its own HEARTBEATs")
        self._check(msg, type(msg))
        with self._cv:
            return self._enqueue_locked(msg)

    def scan_ctrl(self, scan_id: int, command: p.ScanCommand) -> int:
        """Queue a SCAN_CTRL (start of a STEPPED scan, end, abort, laser on/off). Returns its
        seq. A hardware-triggered scan starts with :meth:`send` of
        :meth:`~.protocol.ScanCtrl.hw_trigger_start`."""
        return self.send(p.ScanCtrl(scan_id, p.ScanCommand(command)))

    def take_scan_frames(self) -> list[p.StepDone]:
        """The STEP_DONE reports of HW_TRIGGER scans received since the last call, in order
        (one per frame PC1 triggered: its scan id, frame index and stepper position)."""
        with self._cv:
            out = list(self._scan_frames)
            self._scan_frames.clear()
            return out

    def request_step(
        self,
        scan_id: int,
        frame_index: int,
        target_position_usteps: int,
        timeout_s: float | None = None,
        *,
        attempt_timeout_s: float | None = None,
    ) -> p.StepDone:
        """Ask PC1 to move the stepper and wait for its STEP_DONE; returns it.

        The STEP_REQ is sent again after each ``attempt_timeout_s`` (default ``ack_timeout_s``)
        without an answer: PC1 is idempotent, so a repeat of a step it has done is answered
        DUPLICATE without moving. Returns the first STEP_DONE for (scan_id, frame_index),
        whatever its status (OK, DUPLICATE, OUT_OF_SEQ, FAULT: the caller decides). A NACK BUSY
        waits for the next attempt; any other NACK raises :class:`StepRefused`. Raises
        :class:`StepTimeout` after ``timeout_s`` (default 3 attempts).
        """
        req = p.StepReq(scan_id, frame_index, target_position_usteps)
        self._check(req, p.StepReq)
        per = self.ack_timeout_s if attempt_timeout_s is None else attempt_timeout_s
        total = 3 * per if timeout_s is None else timeout_s
        key = (scan_id, frame_index)
        t_end = time.monotonic() + total
        w = _Waiter(req)
        with self._cv:
            if key in self._waiters:
                raise RuntimeError(f"a request for scan {scan_id} frame {frame_index} "
                                   "is already waiting")
            if not self._started or self._closing:
                raise RuntimeError("the link is not running")
            self._waiters[key] = w
            self._counters.step_requests += 1
            try:
                attempt = 0
                while True:
                    if not any(o.msg == req for o in self._reliable):  # not still queued
                        w.seqs.add(self._enqueue_locked(req))
                    attempt += 1
                    now = time.monotonic()
                    t_attempt = min(t_end, now + per)
                    while w.ack is None and now < t_attempt and not self._closing:
                        if w.nack is not None:
                            if w.nack.reason != p.NackReason.BUSY:
                                raise StepRefused(w.nack, req)
                            w.nack = None
                        self._cv.wait(t_attempt - now)
                        now = time.monotonic()
                    if w.ack is not None:
                        return w.ack
                    if now >= t_end or self._closing:
                        self._counters.step_timeouts += 1
                        raise StepTimeout(
                            f"no STEP_DONE from PC1 for scan {scan_id} frame {frame_index} "
                            f"after {attempt} attempt(s) in {total:.2f} s")
                    self._counters.step_retries += 1
            finally:
                del self._waiters[key]

    def set_state(self, state: p.RigState) -> None:
        """The state PC2 reports in its heartbeats (IDLE, TRACKING, SCANNING, FAULT)."""
        self.state = p.RigState(state)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until everything queued so far is written; False on timeout."""
        t_end = time.monotonic() + timeout_s
        with self._cv:
            while self._busy or self._has_data_locked():
                left = t_end - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    # ---- state --------------------------------------------------------------------------

    @property
    def link_up(self) -> bool:
        """PC1's last heartbeat (since the last reconnect) is younger than ``pc1_lost_s``."""
        t = self._pc1_t
        return t is not None and time.monotonic() - t < self.pc1_lost_s

    @property
    def ever_up(self) -> bool:
        """A PC1 heartbeat of this protocol version arrived at some time since :meth:`start`."""
        return self._ever_up

    @property
    def port_open(self) -> bool:
        """The port is open now (False while it is being reopened)."""
        return self._ser is not None

    @property
    def port_ever_open(self) -> bool:
        """The port was open at some time since :meth:`start`."""
        return self._ever_open

    @property
    def pc1(self) -> p.Heartbeat | None:
        """PC1's last HEARTBEAT since the last (re)connect: state, stepper position, counters."""
        return self._pc1

    def wait_for_pc1(self, timeout_s: float) -> p.Heartbeat | None:
        """Wait until the link is up (a PC1 heartbeat arrived); return it, None on timeout."""
        t_end = time.monotonic() + timeout_s
        with self._cv:
            while not self.link_up:
                left = t_end - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(min(left, 0.05))
            return self._pc1

    def pose_writes(self) -> list[PoseWrite]:
        """One record per POSE written (the latest ``latency_history`` of them)."""
        with self._cv:
            return list(self._writes)

    def stats(self) -> LinkStats:
        """Snapshot of the counters."""
        lat = sorted(w.latency_s for w in self.pose_writes())
        with self._cv:
            age = None if self._pc1_t is None else time.monotonic() - self._pc1_t
            return LinkStats(
                port=self.port, baud=self.baud, port_open=self._ser is not None,
                link_up=self.link_up, port_ever_open=self._ever_open, ever_up=self._ever_up,
                last_open_error=self._open_error, log_error=self._log_error,
                pc1_protocol_version=self._pc1_version, decoder=self._decoder.stats(),
                pc1=self._pc1,
                pc1_heartbeat_age_s=age,
                pose_latency_median_s=_percentile(lat, 50) if lat else None,
                pose_latency_p99_s=_percentile(lat, 99) if lat else None,
                **self._counters.snapshot(),
            )

    # ---- internals: both threads --------------------------------------------------------

    _busy = False  # a write (by the writer thread or a direct one) is in progress

    def _check(self, msg: p.Message, cls: type[p.Message]) -> None:
        if not isinstance(msg, cls):
            raise TypeError(f"expected a {cls.__name__}, got {type(msg).__name__}")
        try:
            p.encode_payload(msg)
        except ValueError as exc:
            raise ValueError(f"cannot send {msg.NAME}: {exc}") from None
        reason = p.field_error(msg)
        if reason is not None:
            raise ValueError(f"cannot send {msg.NAME}: {reason}")

    def _enqueue_locked(self, msg: p.Message) -> int:
        if isinstance(msg, p.ScanCtrl):  # a HW_TRIGGER scan's STEP_DONEs are its frames
            if msg.command == p.ScanCommand.START and msg.mode == p.ScanMode.HW_TRIGGER:
                self._hw_scans.add(msg.scan_id)
            elif msg.command in (p.ScanCommand.END, p.ScanCommand.ABORT):
                self._hw_scans.discard(msg.scan_id)
        seq = self._encoder.next_seq(type(msg))
        self._reliable.append(_Out(msg, seq, self._encoder.encode(msg)))
        self._cv.notify()
        return seq

    def _open(self) -> serial.SerialBase:
        return open_port(self.port, self.baud, read_timeout_s=0.05,
                         write_timeout_s=self.write_timeout_s, exclusive=self.exclusive)

    def _event(self, name: str, detail: str = "") -> None:
        log = self._log
        if log is not None:
            try:
                log.event(name, detail)
            except UserError as exc:
                self._log_failed(exc)

    def _log_frame(self, direction: str, msg: p.Message, seq: int) -> None:
        log = self._log
        if log is not None:
            try:
                log.frame(direction, msg, seq)
            except UserError as exc:
                self._log_failed(exc)

    def _log_failed(self, exc: UserError) -> None:
        """The log cannot be written (disk full, file gone): stop logging, never the link."""
        self._log_error = str(exc)  # names the file and why
        self._close_log()

    def _close_log(self) -> None:
        log, self._log = self._log, None
        if log is not None:
            log.close()

    def _lose_port(self, ser: serial.SerialBase, why: str) -> None:
        """Mark ``ser`` as gone (called with self._cv held); the reader closes and reopens."""
        if self._ser is ser:
            self._ser = None
            self._counters.port_lost += 1
            self._pc1 = None  # relearned from PC1's next heartbeat after the reconnect
            self._pc1_t = None
            self._event("port_lost", why)
            self._update_link_locked(time.monotonic(), "port lost")
            self._cv.notify_all()

    def _update_link_locked(self, now: float, why: str = "") -> None:
        up = self._pc1_t is not None and now - self._pc1_t < self.pc1_lost_s
        if up != self._was_up:
            self._was_up = up
            if up:
                self._ever_up = True
                self._event("link_up", "PC1 heartbeat received")
            else:
                self._counters.link_lost += 1
                self._event("link_lost", why or f"no PC1 heartbeat for {self.pc1_lost_s:g} s")

    # ---- internals: writer --------------------------------------------------------------

    def _writer_loop(self) -> None:
        """The writer thread: wait until a write is due, take everything queued, write it."""
        while True:
            with self._cv:
                now = self._wait_for_work_locked()
                if now is None:
                    return
                batch = self._take_batch_locked(now)
            failure = self._write_batch(batch)
            with self._cv:
                self._busy = False
                self._account_write_locked(batch, failure)
                self._cv.notify_all()
            if self._log is not None and failure is None:
                for m, seq, _ in batch.frames:
                    self._log_frame("tx", m, seq)

    def _has_data_locked(self) -> bool:
        """Something waits for the writer: reliable frames, a POSE, a PROFILE or a carry."""
        return bool(self._reliable) or self._pose is not None or (
            self._profile is not None) or self._carry is not None

    def _wait_for_work_locked(self) -> float | None:
        """Wait (``self._cv`` held) until a write is due; return the time, None when closing.

        A write is due when the port is open, no direct write is in progress, the line is free
        (``pace``) and either something is queued or PC2's heartbeat is a quarter period
        overdue (until then it waits for a POSE to ride along with).
        """
        cv = self._cv
        defer = self.heartbeat_period_s / 4
        while True:
            now = time.monotonic()
            self._update_link_locked(now)
            has_data = self._has_data_locked()
            if self._closing and (not has_data or self._ser is None or self._stop.is_set()):
                return None
            if self._ser is None or self._busy:  # no port, or a direct write
                cv.wait(0.1 if self._ser is None else 0.01)
                continue
            hb_due = now >= self._next_hb
            if now < self._line_free_at:
                wake = self._line_free_at
            elif has_data or (hb_due and now >= self._next_hb + defer):
                return now
            else:
                wake = self._next_hb + (defer if hb_due else 0.0)
            # wake at least three times per link-lost time to notice a lost link
            wake = min(wake, now + self.pc1_lost_s / 3)
            cv.wait(max(wake - now, 0.0))

    def _take_batch_locked(self, now: float) -> _Batch:
        """Empty the queue and the outboxes into one write (``self._cv`` held); marks busy.

        Order: the unwritten rest of a direct write, the reliable frames, the POSE (its age
        stamped now), the PROFILE, PC2's heartbeat if due.
        """
        assert self._ser is not None
        carry, self._carry = self._carry, None
        reliable = list(self._reliable)
        self._reliable.clear()
        pose, self._pose = self._pose, None
        profile, self._profile = self._profile, None
        self._busy = True
        frames = [(o.msg, o.seq, o.data) for o in reliable]
        poses: list[tuple[int, float]] = []
        if pose is not None:
            msg = self._stamped(pose.msg)  # type: ignore[arg-type]
            frames.append(self._encode_locked(msg))
            poses.append((msg.frame, pose.arrival_s))
        if profile is not None:
            frames.append(self._encode_locked(profile.msg))
        if time.monotonic() >= self._next_hb:
            frames.append(self._encode_locked(self._heartbeat()))
            self._advance_hb(now)
        data = b"".join(f[2] for f in frames)
        if carry is not None:
            data = carry.data + data
            frames = carry.frames + frames
            poses = carry.poses + poses
        return _Batch(self._ser, reliable, frames, poses, data)

    def _write_batch(self, batch: _Batch) -> str | None:
        """Write and drain ``batch`` (sets its times); None, "timeout" or the port error."""
        ser = batch.ser
        batch.t0 = time.monotonic()
        failure = None
        with self._io_lock:
            try:
                ser.write(batch.data)
                ser.flush()
            except serial.SerialTimeoutException:
                failure = "timeout"
            except _PORT_ERRORS as exc:
                failure = f"{type(exc).__name__}: {exc}"
                _cancel_read(ser)  # wake the reader, which closes and reopens the port
        batch.t1 = time.monotonic()
        return failure

    def _account_write_locked(self, batch: _Batch, failure: str | None) -> None:
        """Count a finished write (``self._cv`` held); after a failure, requeue its reliable
        frames first, with their seq (the rest is lost: counted unsent)."""
        if failure is None:
            self._written_locked(batch.frames, len(batch.data), batch.t0, batch.t1, batch.poses,
                                 direct=False)
            return
        if failure == "timeout":
            self._counters.write_timeouts += 1
        else:
            self._counters.write_errors += 1
            self._lose_port(batch.ser, failure)
        for o in reversed(batch.reliable):
            o.tries += 1
            self._counters.retransmits += 1
            self._reliable.appendleft(o)
        self._counters.frames_unsent += len(batch.frames) - len(batch.reliable)

    def _write_direct(self, ser: serial.SerialBase, fd: int,
                      frames: list[tuple[p.Message, int, bytes]], frame: int,
                      arrival_s: float) -> None:
        """Write ``frames`` from the caller's thread: one non-blocking write, never waits."""
        data = b"".join(f[2] for f in frames)
        failure = None
        n = 0
        t0 = time.monotonic()
        if self._io_lock.acquire(blocking=False):  # (not while the reader closes the port)
            try:
                n = os.write(fd, data)  # pyserial opens ports O_NONBLOCK
            except BlockingIOError:
                n = 0
            except OSError as exc:
                failure = f"{type(exc).__name__}: {exc}"
                _cancel_read(ser)
            finally:
                self._io_lock.release()
        t1 = time.monotonic()
        with self._cv:
            self._busy = False
            if failure is not None:
                self._counters.write_errors += 1
                self._counters.frames_unsent += len(frames)
                self._lose_port(ser, failure)
            elif n < len(data):  # buffer full (or port closing): the writer sends the rest
                self._carry = _Carry(data[n:], frames, [(frame, arrival_s)])
            else:
                self._written_locked(frames, n, t0, t1, [(frame, arrival_s)], direct=True)
            self._cv.notify_all()
        if self._log is not None and failure is None and n == len(data):
            for m, seq, _ in frames:
                self._log_frame("tx", m, seq)

    def _written_locked(self, frames: list[tuple[p.Message, int, bytes]], n_bytes: int,
                        t0: float, t1: float, poses: list[tuple[int, float]],
                        direct: bool) -> None:
        self._counters.bytes_sent += n_bytes
        for m, _, _ in frames:
            self._counters.sent[m.NAME] += 1
        if self.pace:
            self._line_free_at = t0 + tx_time_s(n_bytes, self.baud)
        for frame, arrival in poses:
            self._writes.append(PoseWrite(frame, arrival, t1, n_bytes, direct))

    def _stamped(self, pose: p.Pose) -> p.Pose:
        """``pose`` with ``age_us`` = now - capture_time_us (if stamp_age and plausible)."""
        if self.stamp_age:
            now_us = monotonic_us()
            cap = pose.capture_time_us
            if 0 < cap <= now_us:
                return replace(pose, age_us=min(now_us - cap, _U32))
        return pose

    def _advance_hb(self, now: float) -> None:
        self._next_hb += self.heartbeat_period_s
        if self._next_hb < now:  # fell behind (port was down): restart the grid
            self._next_hb = now + self.heartbeat_period_s

    def _encode_locked(self, msg: p.Message) -> tuple[p.Message, int, bytes]:
        seq = self._encoder.next_seq(type(msg))
        return msg, seq, self._encoder.encode(msg)

    def _heartbeat(self) -> p.Heartbeat:
        uptime_ms = int((time.monotonic() - self._t0) * 1000)
        return p.Heartbeat.from_stats(self._decoder.stats(), state=self.state,
                                      uptime_ms=uptime_ms, sender=p.Node.PC2)

    # ---- internals: reader --------------------------------------------------------------

    def _reader_loop(self) -> None:
        lo, hi = self.reconnect_backoff_s
        backoff = lo
        while not self._stop.is_set():
            ser = self._ser
            if ser is None:
                if self._stop.wait(backoff):
                    break
                try:
                    new = self._open()
                except LinkError as exc:
                    with self._cv:
                        self._counters.open_failures += 1
                        self._open_error = str(exc)
                    self._event("open_failed", str(exc))
                    backoff = min(backoff * 2, hi)
                    continue
                backoff = lo
                with self._cv:
                    if self._stop.is_set():
                        _close_quietly(new)
                        break
                    self._ser = new
                    self._ever_open = True
                    self._counters.reconnects += 1
                    self._line_free_at = 0.0
                    self._cv.notify_all()
                self._event("port_open", f"{self.port} (reconnect {self._counters.reconnects})")
                continue
            try:
                n = ser.in_waiting
                data = ser.read(n if n > 0 else 1)
            except _PORT_ERRORS as exc:
                with self._cv:
                    self._lose_port(ser, f"{type(exc).__name__}: {exc}")
                data = b""
            if self._ser is not ser:  # lost (here or in the writer): close it, reopen above
                with self._io_lock:
                    _close_quietly(ser)
                continue
            if data:
                with self._cv:
                    self._counters.rx_bytes += len(data)
                self._handle(self._decoder.feed_frames(data))
        with self._io_lock, self._cv:
            if self._ser is not None:
                _close_quietly(self._ser)
                self._ser = None

    def _handle(self, frames: Iterable[p.Frame]) -> None:
        for fr in frames:
            msg = fr.msg
            self._log_frame("rx", msg, fr.seq)
            with self._cv:
                self._counters.received[msg.NAME] += 1
                if isinstance(msg, p.Heartbeat):
                    self._on_heartbeat_locked(msg)
                    if msg.protocol_version != p.PROTOCOL_VERSION:
                        continue
                elif self._pc1_version not in (None, p.PROTOCOL_VERSION):
                    continue  # PC1 speaks another version: nothing it sends is used
                elif isinstance(msg, p.StepDone):
                    self._on_step_done_locked(msg)
                elif isinstance(msg, p.Nack):
                    self._counters.nacks += 1
                    for w in self._waiters.values():
                        if msg.refused_msg_id == p.StepReq.MSG_ID and msg.refused_seq in w.seqs:
                            w.nack = msg
                            self._cv.notify_all()
                elif msg.DIRECTION == "PC2->PC1":
                    self._counters.rx_unexpected += 1
            if self.on_message is not None:
                self.on_message(msg, fr.seq)

    def _on_heartbeat_locked(self, msg: p.Heartbeat) -> None:
        """PC1's heartbeat: the link is up (this version), or PC1 is incompatible."""
        if msg.sender != p.Node.PC1:
            self._counters.rx_unexpected += 1
            return
        now = time.monotonic()
        self._pc1_version = msg.protocol_version
        if msg.protocol_version != p.PROTOCOL_VERSION:
            self._counters.version_mismatches += 1
            if self._pc1_t is not None or self._counters.version_mismatches == 1:
                self._event("version_mismatch", f"PC1 speaks protocol version "
                            f"{msg.protocol_version}, PC2 {p.PROTOCOL_VERSION}")
            self._pc1 = None
            self._pc1_t = None
            self._update_link_locked(now, "PC1 speaks another protocol version")
            return
        self._pc1 = msg
        self._pc1_t = now
        self._update_link_locked(now)
        self._cv.notify_all()

    def _on_step_done_locked(self, msg: p.StepDone) -> None:
        """A STEP_DONE: the answer a request_step waits for, a HW_TRIGGER scan's frame report,
        or a late answer (to an earlier attempt)."""
        w = self._waiters.get((msg.scan_id, msg.frame_index))
        if w is not None and w.ack is None:
            w.ack = msg
            self._cv.notify_all()
        elif msg.scan_id in self._hw_scans:
            self._counters.scan_frames += 1
            self._scan_frames.append(msg)
            self._cv.notify_all()
        else:
            self._counters.late_acks += 1


def _cancel_read(ser: serial.SerialBase) -> None:
    cancel = getattr(ser, "cancel_read", None)
    if cancel is not None:
        try:
            cancel()
        except (OSError, serial.SerialException, AttributeError):
            pass


def _close_quietly(ser: serial.SerialBase) -> None:
    try:
        ser.close()
    except (OSError, serial.SerialException, termios.error):
        pass
