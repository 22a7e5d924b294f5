"""The live laser scan, synchronised with PC1's stepper: the engine of ``dozervision scan``.

The session (SPEC pipeline 7, thesis A.6.2), stepped mode:

1. checks before the first step: the output directory (another scan there is refused unless
   resuming; an unwritable directory or too little free space for every image is refused
   before anything is written), the camera's image size against the camera file, the laser
   file, PC1's heartbeat (absent: an error after ``pc1_timeout_s``);
2. SCAN_CTRL START, confirmed by a PC1 heartbeat in state SCANNING with ``last_scan_frame`` -1
   (a START begins PC1's step sequence afresh), resent if none comes;
3. laser off; STEP_REQ index 0 to ``approach_usteps`` before the first frame (so that every
   frame is approached from the scan's direction, against backlash); the laser-off image;
   laser on;
4. for every laser-on frame ``i`` (STEP_REQ index ``i + 1``: index 0 is the laser-off image,
   as in a HW_TRIGGER scan): wait for the STEP_DONE of its step, drop the frames the camera
   exposed before that acknowledgement arrived (by their timestamps: drivers buffer a few),
   capture; hand the image to the writer thread and at once send the STEP_REQ of the next
   frame's absolute position; the writer encodes and writes the PNG atomically while the
   stepper moves, and only then adds the frame to ``manifest.json`` (rewritten atomically,
   ``complete: false``);
5. SCAN_CTRL END, ``complete: true``, and the height map (:mod:`.scan_pipeline`, unless
   ``process`` is off).

A lost acknowledgement is resent by :meth:`~dozervision.link.serial_link.Link.request_step`
(same frame index and target: PC1 answers DUPLICATE without moving) every ``ack_timeout_s``,
``max_retries`` times; then the scan stops (:class:`ScanStopped`, one line) with the manifest
listing exactly the frames on disk. PC1 refusing a step (NACK), answering OUT_OF_SEQ or FAULT,
or reporting a position other than the target stops it the same way. SCAN_CTRL has no answer
on the wire: LASER_ON, LASER_OFF and END are idempotent and sent :data:`CTRL_COPIES` times.

``resume``: continues the scan in the directory from the first frame not in the manifest: it
reads PC1's position from its heartbeat, starts the scan again (same scan id), approaches that
frame's position from ``approach_usteps`` below, and goes on. Every frame taken in a session is
recorded with the session in the manifest's ``live`` entry.

Hardware-trigger mode (``hw_trigger``): SCAN_CTRL START HW_TRIGGER with the rig's schedule;
PC1 steps and triggers the camera; this side only records: each triggered frame is saved with
its expected position (laser-off first), and at the end the count is checked against PC1's
heartbeat (``last_scan_frame`` = frames, the stepper at the last position).

The height map is extracted while the scan runs, :data:`WARM_CHUNK` frames at a time, by one
worker process (:class:`_WarmMap`); at the end only the last chunk, the merge and the files
remain. A camera is a :class:`ScanCamera` (exposure times and images on demand): the synthetic
one (:mod:`dozervision.synth.live_camera`) or a device through :class:`SourceCamera`.

Everything here is bookkeeping on the session's own objects; :func:`run_live_scan` is the thin
loop, :class:`ScanSummary` its result. Times are ``time.monotonic()`` s.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import queue
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from dozervision.config import RigConfig
from dozervision.errors import UserError
from dozervision.laser.scandir import (
    LASER_OFF_NAME,
    MANIFEST_NAME,
    frame_name,
    new_scan_id,
    read_scan,
    rig_metadata,
    write_manifest,
)
from dozervision.link import protocol as p

__all__ = [
    "CTRL_COPIES",
    "AckClock",
    "LiveScanOptions",
    "ScanCamera",
    "ScanStopped",
    "ScanSummary",
    "SourceCamera",
    "frame_positions",
    "needed_bytes",
    "resume_point",
    "run_live_scan",
    "step_index",
]

#: Copies of each unanswered SCAN_CTRL (LASER_ON, LASER_OFF, END; all idempotent).
CTRL_COPIES = 3
#: Bytes per pixel reserved for each image of the scan before it starts (8-bit PNG <= raw).
BYTES_PER_PX = 1.05
#: Frames waiting for the writer before the loop waits for it (a slow disk for a while does
#: not hold the scan up; 32 images of 1024x768 are 25 MB).
WRITE_QUEUE = 32
#: Frames per chunk of the height map extracted while the scan runs.
WARM_CHUNK = 20
#: Nice increment of its worker process (it has the stepper's move time of every frame).
WARM_NICE = 5


class ScanStopped(UserError):
    """The scan stopped (PC1 silent, refusing or misplaced): one line; the manifest is
    consistent and ``--resume`` continues."""


class ScanCamera(Protocol):
    """What the live scan needs of a camera: exposure start times and images on demand."""

    size: tuple[int, int] | None
    description: str

    def grab(self, timeout_s: float = 5.0) -> float:
        """Dequeue the next frame; its exposure start, ``time.monotonic()`` s."""

    def retrieve(self, frame_index: int) -> np.ndarray:
        """The 8-bit grey image of the frame grabbed last (``frame_index``: the scan's)."""

    def close(self) -> None: ...


class SourceCamera:
    """A :class:`~dozervision.tracking.sources.FrameSource` (a camera device) as a
    :class:`ScanCamera`. A frame's time is the driver's own timestamp (``Frame.exposed_s``)
    when it gives one; otherwise its arrival (``t_s``, ``time.monotonic()``) minus
    ``buffered`` frame periods at ``fps``, as if the driver had held it that long (a
    conservative guess: fresh frames may be dropped, stale ones are not kept)."""

    def __init__(self, source: Any, fps: float = 30.0, buffered: int = 4) -> None:
        self.lag_s = buffered / fps
        self.source = source
        self.description = source.description
        self.settings = getattr(source, "settings", None)
        self._frame: Any = None
        self._frame = next(source, None)  # the first frame gives the size
        self.size = source.size
        self._first = True

    def grab(self, timeout_s: float = 5.0) -> float:
        if not self._first or self._frame is None:
            self._frame = next(self.source, None)
        self._first = False
        if self._frame is None:
            raise UserError(f"{self.description}: the camera stopped delivering frames"
                            + (f" ({self.source.end_reason})" if self.source.end_reason else ""))
        exposed = getattr(self._frame, "exposed_s", None)
        return float(exposed) if exposed is not None else float(self._frame.t_s) - self.lag_s

    def retrieve(self, frame_index: int) -> np.ndarray:
        return self._frame.image

    def close(self) -> None:
        self.source.close()


@dataclass(frozen=True)
class LiveScanOptions:
    """How to scan (the options of ``dozervision scan``); times in s, positions in usteps.

    ``out``: the scan directory; ``rig``: the rig (schedule, grid), ``rig_path`` its file (None:
    packaged); ``camera_file``, ``laser_file``: calibration files (checked first; for the height
    map); ``resume``: continue the scan in ``out``; ``process``: make the height map at the
    end; ``hw_trigger``: PC1 triggers the camera; ``max_retries``: resends of an unanswered
    STEP_REQ; ``ack_timeout_s``: wait per attempt; ``approach_usteps``: how far before a frame's
    position the stepper starts (backlash); ``start_usteps``: absolute position of frame 0;
    ``pc1_timeout_s``: wait for PC1's first heartbeat; ``frame_period_ms``/``exposure_us``:
    HW_TRIGGER timing; ``jobs``: worker processes of the height map; ``port``: for the record;
    ``cloud``: write ``cloud.ply`` with the height map too (slower: not by default).
    """

    out: Path
    rig: RigConfig
    rig_path: Path | None = None
    camera_file: Path | None = None
    laser_file: Path | None = None
    resume: bool = False
    process: bool = True
    hw_trigger: bool = False
    max_retries: int = 5
    ack_timeout_s: float = 1.0
    approach_usteps: int = 4
    start_usteps: int = 0
    pc1_timeout_s: float = 3.0
    frame_period_ms: int = 100
    exposure_us: int = 4000
    jobs: int = 1
    port: str = ""
    cloud: bool = False


@dataclass(frozen=True)
class ScanSummary:
    """The result of a run: frames in the scan and taken now, retries (resent STEP_REQs),
    DUPLICATE answers, stale frames dropped, the time per frame (s, this session's laser-on
    frames), the bookkeeping on the critical path per frame (image in memory to STEP_REQ,
    median, ms), the time from one image in memory to the next capture (the step: protocol,
    bookkeeping and the stepper's move; median, ms), the height map and its time (s)."""

    out: Path
    frames: int
    new_frames: int
    first_frame: int
    retries: int
    duplicates: int
    stale_dropped: int
    elapsed_s: float
    per_frame_s: float | None
    critical_ms: float | None
    between_ms: float | None = None
    heightmap: Path | None = None
    heightmap_s: float | None = None
    ready_s: float | None = None  #: last image in memory -> height map written, s
    mode: str = "stepped"

    def line(self) -> str:
        per = f"{self.per_frame_s * 1000:.1f} ms/frame" if self.per_frame_s else "-"
        crit = f", bookkeeping {self.critical_ms:.2f} ms/frame" if self.critical_ms else ""
        hm = (f"; height map {self.heightmap} ({self.ready_s or self.heightmap_s:.2f} s after "
              "the last frame)" if self.heightmap is not None else "")
        resumed = f" (resumed at frame {self.first_frame})" if self.first_frame else ""
        return (f"scan {self.out}: {self.frames} frames{resumed}, {self.new_frames} taken now "
                f"in {self.elapsed_s:.1f} s ({per}{crit}); retries {self.retries}, duplicates "
                f"{self.duplicates}, stale frames dropped {self.stale_dropped}{hm}")


# --------------------------------------------------------------------------------------------
# Pure bookkeeping
# --------------------------------------------------------------------------------------------


def frame_positions(rig: RigConfig, start_usteps: int = 0) -> tuple[int, ...]:
    """Absolute stepper position of every laser-on frame (the rig's ``[laser]`` schedule:
    ``coarse_frames`` x ``coarse_step`` then ``fine_step``; thesis A.6.2), usteps."""
    return tuple(start_usteps + m for m in rig.laser.frame_microsteps())


def step_index(frame: int) -> int:
    """STEP_REQ frame index of laser-on frame ``frame``: index 0 is the laser-off image."""
    return frame + 1


def needed_bytes(size: tuple[int, int], frames: int) -> int:
    """Disk space reserved for ``frames`` images of ``size`` (w, h px) and the manifest, B."""
    return int(frames * size[0] * size[1] * BYTES_PER_PX) + (1 << 20)


def resume_point(rows: list[dict], positions: tuple[int, ...], where: Path) -> int:
    """The first frame not in a manifest's ``rows``, after checking they are the schedule's."""
    got = [int(r["microstep"]) for r in rows]
    if got != list(positions[:len(got)]):
        raise UserError(f"{where}: its frames are not this rig's schedule (microsteps "
                        f"{got[:4]}... vs {list(positions[:4])}...); resume with the rig file "
                        "the scan was started with")
    if len(got) > len(positions):
        raise UserError(f"{where}: {len(got)} frames, more than the schedule's {len(positions)}")
    return len(got)


class AckClock:
    """When each STEP_DONE and PC1 heartbeat arrived (the Link's ``on_message``, called in its
    reader thread); the stale-frame rule compares exposure times with these."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._acks: dict[tuple[int, int], float] = {}
        self.heartbeat: p.Heartbeat | None = None
        self.heartbeat_t = -1.0

    def on_message(self, msg: p.Message, seq: int) -> None:
        now = time.monotonic()
        if isinstance(msg, p.StepDone):
            with self._lock:
                self._acks.setdefault((msg.scan_id, msg.frame_index), now)
        elif isinstance(msg, p.Heartbeat) and msg.sender == p.Node.PC1:
            with self._lock:
                self.heartbeat, self.heartbeat_t = msg, now

    def arrival(self, scan_id: int, index: int, default: float) -> float:
        with self._lock:
            return self._acks.get((scan_id, index), default)

    def forget(self, scan_id: int, index: int) -> None:
        with self._lock:
            self._acks.pop((scan_id, index), None)

    def wait_heartbeat(self, after_s: float, cond: Callable[[p.Heartbeat], bool],
                       timeout_s: float) -> p.Heartbeat | None:
        """The first PC1 heartbeat received after ``after_s`` meeting ``cond``, or None."""
        t_end = time.monotonic() + timeout_s
        while True:
            with self._lock:
                hb, t = self.heartbeat, self.heartbeat_t
            if hb is not None and t > after_s and cond(hb):
                return hb
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.01)


# --------------------------------------------------------------------------------------------
# The writer thread and the manifest
# --------------------------------------------------------------------------------------------


@dataclass
class _Book:
    """The manifest as it is being written: its header and the frames on disk."""

    directory: Path
    scan_id: int
    start_time: str
    camera: str | None
    rig: dict | None
    image_size: tuple[int, int]
    rows: list[dict] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    laser_off: bool = False
    laser_off_t_s: float = 0.0

    def write(self, complete: bool = False) -> None:
        write_manifest(self.directory, self.rows, scan_id=self.scan_id,
                       start_time=self.start_time, complete=complete, camera=self.camera,
                       rig=self.rig, image_size=self.image_size,
                       laser_off=LASER_OFF_NAME if self.laser_off else None,
                       laser_off_t_s=self.laser_off_t_s, extra=self.extra)


class _Writer:
    """Encodes and writes images in its own thread; a frame enters the manifest only once its
    image is on disk. An error stops it and is raised by the next :meth:`put` or
    :meth:`finish`."""

    def __init__(self, book: _Book, t0_wall: float,
                 on_listed: Callable[[int], None] | None = None) -> None:
        self.book = book
        self.on_listed = on_listed  # called with the number of frames listed
        self.t0 = t0_wall  # time.monotonic() of the manifest's start_time
        self.error: BaseException | None = None
        self.q: queue.Queue[tuple[int, np.ndarray, float, int] | None] = queue.Queue(WRITE_QUEUE)
        self.thread = threading.Thread(target=self._run, name="scan-writer", daemon=True)
        self.thread.start()

    def put(self, index: int, image: np.ndarray, t_s: float, microstep: int) -> None:
        """Queue frame ``index`` (-1: the laser-off image) taken at ``t_s`` at ``microstep``."""
        if self.error is not None:
            raise self.error
        self.q.put((index, image, t_s, microstep))

    def finish(self) -> None:
        """Wait until everything queued is written (raises the writer's error)."""
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error

    def _run(self) -> None:
        import cv2

        from dozervision.outputs import write_bytes


        while (item := self.q.get()) is not None:
            if self.error is not None:
                continue
            index, image, t_s, microstep = item
            try:
                ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    raise UserError(f"{self.book.directory}: cannot encode frame {index}")
                name = LASER_OFF_NAME if index < 0 else frame_name(index)
                write_bytes(self.book.directory / name, data.tobytes())
                if index < 0:
                    self.book.laser_off = True
                    self.book.laser_off_t_s = round(t_s - self.t0, 6)
                else:
                    self.book.rows.append({"file": name, "microstep": int(microstep),
                                           "t_s": round(t_s - self.t0, 6)})
                self.book.write()
                if index >= 0 and self.on_listed is not None:
                    self.on_listed(len(self.book.rows))
            except BaseException as exc:  # noqa: BLE001 - handed to the scan loop
                self.error = exc


# --------------------------------------------------------------------------------------------
# Checks before the first step
# --------------------------------------------------------------------------------------------


def _existing(out: Path, resume: bool) -> dict | None:
    """The manifest of the scan in ``out`` to resume (None: a new scan); refusals in one line."""
    has = (out / MANIFEST_NAME).is_file()
    if has and not resume:
        raise UserError(f"{out}: holds another scan ({MANIFEST_NAME}); choose another --out, "
                        "or --resume to continue it")
    if not resume:
        return None
    if not has:
        raise UserError(f"{out}: no scan to resume (no {MANIFEST_NAME})")
    scan = read_scan(out)
    doc = scan.manifest
    if "live" not in doc:
        raise UserError(f"{out / MANIFEST_NAME}: not a live scan (no 'live' entry); cannot "
                        "resume it")
    if scan.complete:
        raise UserError(f"{out}: the scan is complete ({len(scan.frames)} frames); nothing to "
                        "resume")
    if scan.missing:
        raise UserError(f"{scan.problems()}; cannot resume")
    return doc


def _check_space(where: Path, size: tuple[int, int], frames: int, out: Path) -> None:
    """Refuse a directory ``where`` (``out`` or its parent) without room for ``frames`` images
    of ``size`` (w, h px), or not writable (a probe file, fsynced and removed)."""
    st = os.statvfs(where)
    free = st.f_bavail * st.f_frsize
    need = needed_bytes(size, frames)
    if free < need:
        raise UserError(f"{out}: {free / 1e6:.1f} MB free, the scan needs about "
                        f"{need / 1e6:.1f} MB ({frames} images of {size[0]}x{size[1]} px)")
    probe = where / f".{out.name}.probe.{os.getpid()}"
    try:
        with open(probe, "wb") as fh:
            fh.write(b"\0" * 4096)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as exc:
        raise UserError(f"{out}: cannot write: {exc.strerror or exc}") from None
    finally:
        probe.unlink(missing_ok=True)


def _check_inputs(opts: LiveScanOptions, camera: ScanCamera) -> None:
    """The camera file (its image size against the camera's) and the laser file."""
    if opts.camera_file is not None:
        from dozervision.camera.files import load_camera

        cal = load_camera(opts.camera_file)
        if camera.size is not None and tuple(cal.image_size) != tuple(camera.size):
            w, h = camera.size
            cw, ch = cal.image_size
            raise UserError(f"{opts.camera_file}: calibrated for {cw}x{ch} px, but "
                            f"{camera.description} gives {w}x{h} px")
    if opts.process:
        if opts.laser_file is None:
            from dozervision.laser.laser_files import DEFAULT_LASER_FILE

            if not DEFAULT_LASER_FILE.is_file():
                raise UserError(f"no laser calibration for the height map: pass --laser FILE "
                                f"(or --no-process), or put it at {DEFAULT_LASER_FILE}")
        else:
            from dozervision.laser.laser_files import load_laser

            load_laser(opts.laser_file, opts.rig)
        if opts.camera_file is None:
            raise UserError("the height map needs the scan camera's file: pass --camera FILE "
                            "(or --no-process)")


def _check_dir(opts: LiveScanOptions, camera: ScanCamera, frames_left: int) -> None:
    """``out`` (or, before it exists, its parent) is writable with room for the images."""
    from dozervision.outputs import check_parent

    out = opts.out
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: not a directory")
    if not out.exists():
        check_parent(out)
    if camera.size is None:
        raise UserError(f"{camera.description}: no image size (no frame yet)")
    _check_space(out if out.exists() else out.parent, camera.size, frames_left + 1, out)


def _prepare_dir(out: Path) -> None:
    """Create ``out`` if needed; remove what an interrupted run left (temporary files)."""
    from dozervision.outputs import remove_stale_temporaries

    out.mkdir(exist_ok=True)
    remove_stale_temporaries(out)


# --------------------------------------------------------------------------------------------
# The session
# --------------------------------------------------------------------------------------------


@dataclass
class _Session:
    """One run: the link, the camera, the manifest, the counters."""

    opts: LiveScanOptions
    link: Any
    camera: ScanCamera
    clock: AckClock
    book: _Book
    writer: _Writer
    positions: tuple[int, ...]
    first_frame: int
    on_progress: Callable[[int, int, int], None] | None
    duplicates: int = 0
    stale: int = 0
    critical_s: list[float] = field(default_factory=list)  # image in memory -> STEP_REQ, s
    between_s: list[float] = field(default_factory=list)  # image in memory -> next capture, s
    t_first: float | None = None
    t_last: float | None = None
    t_last_mem: float | None = None  # when the last image was in memory, s

    @property
    def scan_id(self) -> int:
        return self.book.scan_id

    def ctrl(self, command: p.ScanCommand, copies: int = CTRL_COPIES) -> None:
        for _ in range(copies):
            self.link.scan_ctrl(self.scan_id, command)

    def start(self) -> p.Heartbeat:
        """SCAN_CTRL START until a heartbeat confirms it (SCANNING, last_scan_frame -1)."""
        period = max(self.link.heartbeat_period_s, 0.2)
        for _ in range(self.opts.max_retries + 1):
            t = time.monotonic()
            self.link.scan_ctrl(self.scan_id, p.ScanCommand.START)
            hb = self.clock.wait_heartbeat(
                t, lambda h: h.state == p.RigState.SCANNING and h.last_scan_frame == -1,
                3 * period + 0.2)
            if hb is not None:
                return hb
        raise ScanStopped(f"PC1 on {self.opts.port} did not confirm SCAN_CTRL START of scan "
                          f"{self.scan_id} (no heartbeat in state SCANNING) after "
                          f"{self.opts.max_retries + 1} attempts")

    def step(self, index: int, target: int) -> float:
        """STEP_REQ ``index`` to ``target`` and its STEP_DONE; when the answer arrived, s."""
        from dozervision.link.serial_link import StepRefused, StepTimeout

        per = self.opts.ack_timeout_s
        tries = self.opts.max_retries + 1
        what = f"step {index} (frame {index - 1}) to {target} usteps"
        try:
            ack = self.link.request_step(self.scan_id, index, target, timeout_s=tries * per,
                                         attempt_timeout_s=per)
        except StepTimeout:
            raise ScanStopped(f"no STEP_DONE from PC1 on {self.opts.port} for {what} after "
                              f"{tries} attempts ({tries * per:g} s)") from None
        except StepRefused as exc:
            raise ScanStopped(f"{exc} ({what})") from None
        now = time.monotonic()
        if ack.status == p.StepStatus.DUPLICATE:
            self.duplicates += 1
        elif ack.status != p.StepStatus.OK:
            name = getattr(ack.status, "name", ack.status)
            raise ScanStopped(f"PC1 answered {name} to {what} (stepper at "
                              f"{ack.actual_position_usteps} usteps)")
        if ack.actual_position_usteps != target:
            raise ScanStopped(f"PC1 reports the stepper at {ack.actual_position_usteps} usteps "
                              f"after {what}")
        return self.clock.arrival(self.scan_id, index, now)

    def capture(self, after_s: float, frame_index: int) -> tuple[float, np.ndarray]:
        """The first frame exposed at or after ``after_s`` (older ones dropped as stale)."""
        while True:
            t = self.camera.grab()
            if t >= after_s:
                return t, self.camera.retrieve(frame_index)
            self.stale += 1

    def run_stepped(self) -> None:
        """Steps 2-4 of the module docstring, from frame ``first_frame``."""
        pos, k = self.positions, self.first_frame
        self.start()
        self.ctrl(p.ScanCommand.LASER_OFF if k == 0 else p.ScanCommand.LASER_ON)
        t_ack = self.step(step_index(k - 1), pos[k] - self.opts.approach_usteps)
        if k == 0:
            t, img = self.capture(t_ack, -1)
            self.writer.put(-1, img, t, pos[0] - self.opts.approach_usteps)
            self.ctrl(p.ScanCommand.LASER_ON)
        t_ack = self.step(step_index(k), pos[k])
        n = len(pos)
        c_end = None
        for i in range(k, n):
            c_start = time.monotonic()
            if c_end is not None:
                self.between_s.append(c_start - c_end)
            t, img = self.capture(t_ack, i)
            c0 = c_end = self.t_last_mem = time.monotonic()
            if self.t_first is None:
                self.t_first = t
            self.t_last = t
            self.writer.put(i, img, t, pos[i])
            if self.on_progress is not None:
                self.on_progress(i + 1, n, self.duplicates)
            if i + 1 < n:
                c1 = time.monotonic()
                t_ack = self.step(step_index(i + 1), pos[i + 1])
                self.critical_s.append(c1 - c0)

    def _start_triggered(self, msg: p.ScanCtrl) -> float:
        """Send the HW_TRIGGER START until a heartbeat (SCANNING) or the first triggered
        frame confirms it; the first frame's time, s."""
        period = max(self.link.heartbeat_period_s, 0.2)
        timeout = 5.0 + 10 * self.opts.frame_period_ms / 1000
        for _ in range(self.opts.max_retries + 1):
            t = time.monotonic()
            self.link.send(msg)
            try:
                return self.camera.grab(3 * period + 0.2)
            except TimeoutError:
                pass
            if self.clock.wait_heartbeat(t, lambda h: h.state == p.RigState.SCANNING, 0.0):
                try:  # started: the stepper may still be on its way to the start
                    return self.camera.grab(timeout)
                except TimeoutError as exc:
                    raise ScanStopped(f"{exc} (none of the HW_TRIGGER scan's frames)") from None
        raise ScanStopped(f"PC1 on {self.opts.port} did not start the HW_TRIGGER scan "
                          f"{self.scan_id} after {self.opts.max_retries + 1} attempts")

    def run_triggered(self) -> None:
        """HW_TRIGGER: PC1 steps and triggers; record the frames, check the count at the end."""
        pos, las = self.positions, self.opts.rig.laser
        msg = p.ScanCtrl.hw_trigger_start(
            self.scan_id, start_position_usteps=pos[0], frames=len(pos),
            coarse_frames=las.coarse_frames, coarse_step_usteps=las.coarse_step_microsteps,
            fine_step_usteps=las.fine_step_microsteps, frame_period_ms=self.opts.frame_period_ms,
            exposure_us=self.opts.exposure_us, dark_frames=1)
        t0 = time.monotonic()
        t = self._start_triggered(msg)
        timeout = 5.0 + 10 * self.opts.frame_period_ms / 1000
        for j in range(len(pos) + 1):
            try:
                t = t if j == 0 else self.camera.grab(timeout)
            except TimeoutError as exc:
                raise ScanStopped(f"{exc} (after {j} of {len(pos) + 1} triggered frames)"
                                  ) from None
            img = self.camera.retrieve(j - 1)
            self.t_last_mem = time.monotonic()
            self.writer.put(j - 1, img, t, pos[max(j - 1, 0)])
            if j:
                self.t_first = self.t_first if self.t_first is not None else t
                self.t_last = t
                if self.on_progress is not None:
                    self.on_progress(j, len(pos), 0)
        hb = self.clock.wait_heartbeat(t0, lambda h: h.last_scan_frame == len(pos), 2.0)
        if hb is None or hb.stepper_position_usteps != pos[-1]:
            got = (f"last_scan_frame {hb.last_scan_frame}, stepper at "
                   f"{hb.stepper_position_usteps} usteps" if hb else "no heartbeat")
            raise ScanStopped(f"PC1 triggered a different scan: {got}; expected frame "
                              f"{len(pos)} at {pos[-1]} usteps")


def _book_for(opts: LiveScanOptions, camera: ScanCamera, doc: dict | None) -> _Book:
    """The manifest's header: new (with a new scan id), or the resumed scan's."""
    size = camera.size
    assert size is not None
    settings = getattr(camera, "settings", None)
    if doc is not None:
        book = _Book(opts.out, int(doc["scan_id"]), doc["start_time"], doc.get("camera"),
                     doc.get("rig"), size, list(doc["frames"]),
                     {k: v for k, v in doc.items() if k not in _CORE_KEYS}, True,
                     float((doc.get("laser_off") or {}).get("t_s") or 0.0))
        return book
    start = _dt.datetime.now(_dt.UTC)
    extra = {
        "source": camera.description,
        "camera_settings": settings.to_json() if settings is not None else None,
        "live": {"mode": "hw_trigger" if opts.hw_trigger else "stepped", "port": opts.port,
                 "approach_usteps": opts.approach_usteps, "start_usteps": opts.start_usteps,
                 "step_index": "laser-off image 0, laser-on frame i: i + 1", "sessions": []},
    }
    cam = None if opts.camera_file is None else os.fspath(opts.camera_file.resolve())
    return _Book(opts.out, new_scan_id(start), start.isoformat(timespec="milliseconds"), cam,
                 rig_metadata(opts.rig, opts.rig_path), size, extra=extra)


_CORE_KEYS = ("format", "version", "scan_id", "start_time", "complete", "camera", "rig",
              "image_size", "laser_off", "frames")


def _start_wall(book: _Book) -> float:
    """``time.monotonic()`` of the manifest's start time (frames' ``t_s`` count from it)."""
    start = _dt.datetime.fromisoformat(book.start_time)
    return time.monotonic() - (_dt.datetime.now(_dt.UTC) - start).total_seconds()


def run_live_scan(camera: ScanCamera, link: Any, clock: AckClock, opts: LiveScanOptions,
                  on_progress: Callable[[int, int, int], None] | None = None) -> ScanSummary:
    """Take (or resume) the scan of ``opts`` with ``camera`` over the started ``link`` (whose
    ``on_message`` is ``clock.on_message``); the height map unless ``opts.process`` is off.

    Raises :class:`UserError` before the first step for bad input, :class:`ScanStopped` when
    PC1 fails the scan (the manifest then lists exactly the frames on disk).
    """
    t_run = time.monotonic()
    positions = frame_positions(opts.rig, opts.start_usteps)
    if opts.approach_usteps < 0 or positions[0] - opts.approach_usteps < -(2**31):
        raise UserError(f"approach of {opts.approach_usteps} usteps is out of range")
    if opts.hw_trigger and opts.resume:
        raise UserError("a hardware-triggered scan cannot be resumed: start it again")
    doc = _existing(opts.out, opts.resume)
    first = resume_point(doc["frames"], positions, opts.out / MANIFEST_NAME) if doc else 0
    _check_inputs(opts, camera)
    if doc is not None and tuple(doc.get("image_size") or camera.size) != tuple(camera.size):
        raise UserError(f"{opts.out / MANIFEST_NAME}: images of {doc['image_size']} px, but "
                        f"{camera.description} gives {list(camera.size)} px")
    _check_dir(opts, camera, len(positions) - first)
    hb = link.wait_for_pc1(opts.pc1_timeout_s)
    if hb is None:
        why = link.stats().last_open_error if not link.port_ever_open else None
        raise UserError(f"PC1 absent: no heartbeat on {opts.port} within "
                        f"{opts.pc1_timeout_s:g} s ({why or 'is it running and connected?'})")
    _prepare_dir(opts.out)
    book = _book_for(opts, camera, doc)
    session_rec = {"started": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
                   "first_frame": first, "pc1_position_usteps": hb.stepper_position_usteps,
                   "pc1_last_scan_frame": hb.last_scan_frame}
    book.extra.setdefault("live", {}).setdefault("sessions", []).append(session_rec)
    warm = _WarmMap(opts, len(positions)) if opts.process and not opts.hw_trigger else None
    if warm is not None:
        warm.frames_on_disk(first)
    writer = _Writer(book, _start_wall(book), warm.frames_on_disk if warm else None)
    link.set_state(p.RigState.SCANNING)
    s = _Session(opts, link, camera, clock, book, writer, positions, first, on_progress)
    retries0 = link.stats().step_retries
    try:
        if opts.hw_trigger:
            s.run_triggered()
        else:
            s.run_stepped()
        writer.finish()
    except BaseException as exc:
        _stop(s, exc, retries0)
        if warm is not None:
            warm.stop()
        raise
    s.ctrl(p.ScanCommand.END)
    s.ctrl(p.ScanCommand.LASER_OFF)
    retries = link.stats().step_retries - retries0
    n_new = len(positions) - first
    per = ((s.t_last - s.t_first) / (n_new - 1) if s.t_first is not None and n_new > 1
           and s.t_last is not None else None)
    session_rec.update(frames=n_new, retries=retries, duplicates=s.duplicates,
                       stale_dropped=s.stale, ended="complete")
    book.write(complete=True)
    summary = ScanSummary(
        opts.out, len(book.rows), n_new, first, retries, s.duplicates, s.stale,
        time.monotonic() - t_run, per,
        statistics.median(s.critical_s) * 1000 if s.critical_s else None,
        statistics.median(s.between_s) * 1000 if s.between_s else None,
        mode="hw_trigger" if opts.hw_trigger else "stepped")
    if opts.process:
        summary = _process(opts, summary, warm)
        if s.t_last_mem is not None:
            summary = replace(summary, ready_s=time.monotonic() - s.t_last_mem)
    return summary


def _stop(s: _Session, exc: BaseException, retries0: int) -> None:
    """After a failure: the frames already queued are written, the manifest records why."""
    try:
        s.writer.finish()
    except BaseException:  # noqa: BLE001 - the first failure is the one reported
        pass
    rec = s.book.extra["live"]["sessions"][-1]
    reason = str(exc) or type(exc).__name__
    try:
        retries = s.link.stats().step_retries - retries0
    except Exception:  # noqa: BLE001
        retries = None
    rec.update(frames=len(s.book.rows) - s.first_frame, retries=retries,
               duplicates=s.duplicates, stale_dropped=s.stale,
               ended=f"stopped: {reason}" if not isinstance(exc, KeyboardInterrupt)
               else "interrupted")
    if s.book.laser_off:
        try:
            s.book.write()
        except BaseException:  # noqa: BLE001
            pass
    try:
        s.link.scan_ctrl(s.scan_id, p.ScanCommand.LASER_OFF)
    except Exception:  # noqa: BLE001
        pass


def _warm_worker_start() -> None:
    """The height-map worker: Ctrl-C left to the scan (which stops it), one OpenCV thread, the
    serial port's descriptor closed (a worker outliving a killed scan would keep the port
    locked), and killed with its parent (Linux: PR_SET_PDEATHSIG)."""
    import signal
    import stat

    import cv2

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)
    with contextlib.suppress(OSError):
        os.nice(WARM_NICE)  # the scan's critical path (capture, link) goes first
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    try:
        fds = [int(n) for n in os.listdir("/proc/self/fd")]
    except OSError:
        return
    for fd in fds:
        try:
            if fd > 2 and stat.S_ISCHR(os.fstat(fd).st_mode) and os.isatty(fd):
                os.close(fd)
        except OSError:
            pass


def _process(opts: LiveScanOptions, summary: ScanSummary, warm: _WarmMap | None
             ) -> ScanSummary:
    """The height map of the finished scan: from the chunks extracted while it ran
    (:class:`_WarmMap`), or, if that failed, :func:`.scan_pipeline.reprocess_scans`."""
    from contextlib import closing

    from dozervision.laser import scan_pipeline as sp

    t0 = time.monotonic()
    if warm is None or not warm.finish():
        ro = sp.ReprocessOptions(camera=opts.camera_file, laser=opts.laser_file,
                                 rig=opts.rig_path, jobs=opts.jobs, force=True, ply=opts.cloud)
        with closing(sp.reprocess_scans([opts.out], ro)) as events:
            for _ in events:
                pass
    return replace(summary, heightmap=opts.out / "heightmap.npz",
                   heightmap_s=time.monotonic() - t0)


class _WarmMap:
    """The height map extracted while the scan runs: every :data:`WARM_CHUNK` frames on disk
    are extracted, triangulated and gridded by one worker process (forked at the start, with
    everything imported, before the writer thread exists; it does not share this process's
    interpreter lock;
    :func:`.scan_pipeline.process_chunk`, the reprocess engine's own step, on the files as
    written); at the end only the last
    chunk, the merge, the bridges and the files remain (:meth:`finish`). Chunks start at
    multiples of :data:`WARM_CHUNK`, in a resumed session too, so a scan gives one map
    whatever its interruptions. Any failure falls back to a full reprocess."""

    def __init__(self, opts: LiveScanOptions, total: int) -> None:
        from dozervision.laser import scan_pipeline as sp

        self.sp = sp
        self.total = total  # frames of the whole scan
        self.out = opts.out
        self.ro = sp.ReprocessOptions(camera=opts.camera_file, laser=opts.laser_file,
                                      rig=opts.rig_path, jobs=1, force=True, ply=opts.cloud)
        self.st = sp.resolve_settings(self.ro)
        self.futures: dict[int, Any] = {}
        self.results: dict[int, Any] = {}
        self.failed: BaseException | None = None
        self.next_start = 0
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        import cv2

        cv2.setNumThreads(1)  # a child forked while OpenCV's pool runs hangs (scan_pipeline)
        methods = multiprocessing.get_all_start_methods()
        ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
        self.pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=_warm_worker_start)
        self.pool.submit(os.getpid).result()  # fork now, not while the writer runs

    def frames_on_disk(self, n: int) -> None:
        """``n`` frames are in the manifest: queue every whole chunk among them (and the last,
        shorter one once all are)."""
        while self.failed is None and (n - self.next_start >= WARM_CHUNK or (
                n == self.total and self.next_start < n)):
            try:
                self.futures[self.next_start] = self._submit(
                    self.next_start, min(n, self.next_start + WARM_CHUNK))
            except BaseException as exc:  # noqa: BLE001 - the end falls back to reprocess
                self.failed = exc
            self.next_start += WARM_CHUNK

    def _submit(self, start: int, stop: int | None = None) -> Any:
        sp, st, ro = self.sp, self.st, self.ro
        job = sp.plan_jobs([self.out], ro, st)[0]
        stop = min(len(job.scan.frames), start + WARM_CHUNK) if stop is None else stop
        kw = {"remove_outliers": ro.remove_outliers} if hasattr(ro, "remove_outliers") else {}
        return self.pool.submit(sp.process_chunk, job.scan, list(range(start, stop)),
                                job.camera, st.laser, st.grid, job.orientation, st.estimator,
                                st.extract_kw, ro.ply, **kw)

    def stop(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)

    def finish(self) -> bool:
        """Extract the rest, merge in frame order and write the files (True), or False."""
        from dozervision.laser.heightmap import PartialGrid

        if self.failed is not None:
            self.stop()
            return False
        sp, st, ro = self.sp, self.st, self.ro
        t0 = time.perf_counter()
        job = sp.plan_jobs([self.out], ro, st)[0]
        n = len(job.scan.frames)
        try:
            for start in range(0, n, WARM_CHUNK):
                if start not in self.futures:
                    self.futures[start] = self._submit(start, min(n, start + WARM_CHUNK))
            for start, fut in self.futures.items():
                self.results[start] = fut.result()
            t_wait = time.perf_counter() - t0
        except BaseException:  # noqa: BLE001 - a worker that failed: reprocess instead
            self.stop()
            return False
        self.pool.shutdown()
        sp.prepare_output(job)
        try:
            merged, counts, clouds, outliers = None, np.zeros(n, np.int64), [], 0
            for start in sorted(self.results):
                r = self.results[start]
                if merged is None:
                    merged = PartialGrid.empty(r.partial.grid, r.partial.frame_first is not None)
                merged.add_sparse(r.partial)
                counts[r.frames] = r.counts
                outliers += getattr(r, "outliers", 0)
                if r.points is not None:
                    clouds.append(r.points)
            pts = np.concatenate(clouds) if clouds else None
            sp.finish_scan(job, merged, counts, pts if ro.ply else None, st, ro, t0,
                           {"live_scan_last_chunks_s": t_wait}, outliers)
        finally:
            sp.release(job)
        return True
