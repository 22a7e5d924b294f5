"""Frame sources for the tracker: a camera, a video file, an image sequence or the synthetic rig.

:func:`open_source` turns the ``--source`` string into a :class:`FrameSource`, an iterator of
:class:`Frame` (grey uint8 image, 0-based index, capture time in s, a name for messages):

``"0"``, ``"1"``, ...
    Camera device (``cv2.VideoCapture(int)``, driver buffer of one frame where supported).
    ``t_s`` is ``time.monotonic()`` just after the frame is grabbed. A camera that stops
    delivering frames is released and reopened with exponential back-off (0.1 s doubling to
    2 s) until ``reopen_timeout_s`` of continuous failure; meanwhile the iterator simply
    blocks, so the caller's loop (and its open log) carries on when frames come back. Every
    outage is reported through ``warn`` when it starts and when it ends, and recorded in
    :attr:`FrameSource.gaps`; frame indices keep counting delivered frames, so the outage shows
    as a jump in ``t_s``, not in ``index``. When the timeout is reached the source ends (the
    iterator stops, no exception): :attr:`FrameSource.failed` is True and
    :attr:`FrameSource.end_reason` says why, so the caller can still write its summary and
    then choose its exit status. A device that cannot be opened at all at start is a
    :class:`UserError` (a wrong index should not wait 30 s).
``"pass3.mp4"``, ``"run.avi"``, ...
    Video file. ``t_s`` is the decoder's position (``CAP_PROP_POS_MSEC``); if that stops
    increasing (some containers report nothing), frame number / frame rate takes over,
    continuing from the last good time. An explicit ``fps`` replaces the file's times by
    ``index / fps`` (for a recording written with a wrong nominal rate).
``"frames/*.png"``, ``"frames/"``
    Image sequence: the image files matched by the glob, or every image file in the directory,
    in natural order (``frame_2`` before ``frame_10``), decoded with
    ``cv2.imread(..., IMREAD_GRAYSCALE)``. ``t_s`` is ``index / fps``, or comes from a CSV
    sidecar with header ``file,t_s`` (``timestamps=``, or ``timestamps.csv`` next to the
    frames, found automatically unless ``fps`` is given). By default the next image is decoded
    in a worker thread while the caller works on the current one (``read_ahead``).
``"synth"``, ``"synth:SCENE"``
    The synthetic rig (:func:`dozervision.synth.tracking.live_frames`) rendering a moving
    robot; ``t_s`` is the scene's time, and :attr:`Frame.truth` is the true robot state.
``"synth-scan:SCENE@STATE.json"``
    The synthetic laser-scan camera (:class:`dozervision.synth.live_camera.LiveScanCamera`),
    for ``dozervision scan`` only: it renders the stripe where the PC1 emulator's motor really
    is, read from the state file ``sim-pc1 --motor-state`` keeps
    (:func:`dozervision.synth.live_camera.open_live_camera`).

Camera settings (:class:`CameraSettings`): exposure, gain and white balance fixed for a whole
run (a scan's laser-off and laser-on frames must match), set through the driver where it
allows (``cv2.CAP_PROP_*``, auto exposure and auto white balance off) and read back
(:func:`apply_camera_settings`); the values read back are :attr:`CameraSource.settings`.

Choices that matter to the user:

* **Corrupt image in a sequence** (``bad_frames="mark"``, the default): reprocessing a recorded
  pass should process the whole pass and keep every frame in its place, because the frame's
  index is its identity in the pose log and, with ``--fps``, its time. So an unreadable file (or
  a damaged one: the decoder reported damaged data, e.g. a truncated JPEG, or FFmpeg concealed
  errors in a video frame) is not skipped and does not abort the run: it is delivered as a
  :class:`Frame` in its place, with its index and time, :attr:`Frame.error` naming the file and
  an all-zero image (on which no target can be found, so a tracker that ignores ``error`` still
  logs the frame as lost, never a stale pose); it is counted in :attr:`FrameSource.read_errors`
  and reported through ``warn``. ``bad_frames="raise"`` makes it a :class:`UserError` naming the
  file instead. A sequence in which no file decodes is always an error.
* **Frame of another size**: always a :class:`UserError` naming the frame (it is a file from
  another camera or a reconfigured device, and every later pixel -> world mapping would be
  wrong).
* **Colour**: every frame is converted to 8-bit grey (``cv2.cvtColor``; image files are read
  directly as grey by the decoder).

Counters on every source: :attr:`FrameSource.frames` (delivered), :attr:`FrameSource.reopens`
(reopen attempts, camera only), :attr:`FrameSource.read_errors` (failed reads: corrupt files,
camera reads that failed). What the native decoders print is captured
(:mod:`dozervision.native`) and said in these messages, naming the file; a camera's driver
complaints are counted in ``CameraSource.decoder_warnings`` (the first one is reported).
"""

from __future__ import annotations

import contextlib
import csv
import glob
import math
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from dozervision.errors import UserError
from dozervision.images import decode_image
from dozervision.native import captured, damage_report, plain

if TYPE_CHECKING:
    from concurrent.futures import Future, ThreadPoolExecutor

DEFAULT_FPS = 16.0  # the reference rig's tracker rate, Hz
SIDECAR_NAME = "timestamps.csv"
READ_AHEAD = 2  # image files decoded ahead of the caller by default (benchmarks/bench_sources)
IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp"})
VIDEO_SUFFIXES = frozenset(
    {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm", ".mpg", ".mpeg", ".wmv", ".flv",
     ".mjpeg", ".mjpg", ".ts", ".ogv"})
ACCEPTED_FORMS = (
    "a camera index (e.g. 0), a video file (.mp4, .avi, .mkv, ...), an image glob or directory"
    " (e.g. 'frames/*.png' or frames/), or synth[:SCENE]")

BadFrames = Literal["mark", "raise"]
Warn = Callable[[str], None]


@dataclass(frozen=True)
class CameraSettings:
    """Exposure, gain and white balance fixed for a run; None: leave the driver's value.

    ``exposure_us``: exposure time, us; ``gain_db``: sensor gain, dB; ``white_balance_k``:
    white balance colour temperature, K. Drivers take CAP_PROP_EXPOSURE in their own units
    (V4L2: 100 us steps); :func:`apply_camera_settings` converts for V4L2 and records what the
    driver reports back.
    """

    exposure_us: float | None = None
    gain_db: float | None = None
    white_balance_k: float | None = None

    def to_json(self) -> dict[str, float | None]:
        return {"exposure_us": self.exposure_us, "gain_db": self.gain_db,
                "white_balance_k": self.white_balance_k}

    def any_fixed(self) -> bool:
        """Whether any of the three is given (not left to the driver)."""
        return any(v is not None for v in (self.exposure_us, self.gain_db,
                                           self.white_balance_k))


def apply_camera_settings(cap: cv2.VideoCapture, wanted: CameraSettings) -> CameraSettings:
    """Fix ``wanted`` on an open capture (automatic exposure and white balance off first, where
    the driver has them) and return what it reports back (None where it reports nothing)."""
    v4l2 = cap.getBackendName() == "V4L2" if hasattr(cap, "getBackendName") else False
    unit_us = 100.0 if v4l2 else 1.0  # V4L2 exposure_absolute is in 100 us
    if wanted.exposure_us is not None:
        cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 1 if v4l2 else 0.25)  # 1 / 0.25: manual
        cap.set(cv2.CAP_PROP_EXPOSURE, wanted.exposure_us / unit_us)
    if wanted.gain_db is not None:
        cap.set(cv2.CAP_PROP_GAIN, wanted.gain_db)
    if wanted.white_balance_k is not None:
        cap.set(cv2.CAP_PROP_AUTO_WB, 0)
        cap.set(cv2.CAP_PROP_WB_TEMPERATURE, wanted.white_balance_k)

    def read(prop: int, scale: float = 1.0) -> float | None:
        v = cap.get(prop)
        return None if v is None or not math.isfinite(v) or v <= 0 else float(v) * scale

    return CameraSettings(read(cv2.CAP_PROP_EXPOSURE, unit_us), read(cv2.CAP_PROP_GAIN),
                          read(cv2.CAP_PROP_WB_TEMPERATURE))


def print_warning(message: str) -> None:
    """Default ``warn`` callback: one ``warning: ...`` line on stderr."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Frame:
    """One image from a source.

    ``index`` is 0-based and counts every frame the source delivered (including frames flagged
    with ``error``); ``t_s`` is the capture time in s, increasing within a source (camera:
    ``time.monotonic()``; files: the recording's time; synth: the scene's time); ``image`` is
    grey uint8, H x W, C-contiguous; ``name`` is for messages and logs (the file name,
    ``pass3.mp4:12``, ``cam0:123``, ``synth:path:7``). ``truth`` is the synthetic rig's true
    state for this frame (None for real sources). ``error`` is None for a good frame; for a
    file that could not be decoded it says why, and ``image`` is then all zeros.
    ``exposed_s``: a camera's own timestamp of the frame (the driver's buffer time on the
    ``time.monotonic()`` clock, V4L2), when it gives a plausible one; None otherwise.
    """

    index: int
    t_s: float
    image: np.ndarray
    name: str
    truth: object | None = None
    error: str | None = None
    exposed_s: float | None = None


@dataclass
class Gap:
    """A camera outage: no frame from ``start_s`` (first failed read) to ``end_s``.

    Times are on the frames' clock (``time.monotonic()``, s). ``end_s`` is None while the
    outage lasts, and stays None if the source gave up. ``after_frame`` is the index of the last
    frame before the outage (-1 if none had arrived); ``attempts`` counts reopen attempts.
    """

    start_s: float
    end_s: float | None = None
    after_frame: int = -1
    attempts: int = 0

    @property
    def duration_s(self) -> float | None:
        """Length of the outage, s (None while it lasts)."""
        return None if self.end_s is None else self.end_s - self.start_s


# ------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------


def natural_key(text: str) -> tuple:
    """Sort key that orders digit runs by value: ``frame_2`` before ``frame_10``.

    ``re.split`` with a capturing group alternates text and digit runs, so items at the same
    position always have the same type; the original string breaks ties (``f01`` vs ``f1``).
    """
    parts = re.split(r"(\d+)", text)
    return (tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts)), text)


def to_grey(image: np.ndarray) -> np.ndarray:
    """Any decoded frame -> grey uint8, H x W, C-contiguous (colour via ``cv2.cvtColor``)."""
    if image.ndim == 3:
        channels = image.shape[2]
        if channels == 1:
            image = image[:, :, 0]
        elif channels == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif channels == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
        else:
            raise ValueError(f"frame with {channels} channels")
    if image.dtype != np.uint8:
        if image.dtype == np.uint16:
            image = (image >> 8).astype(np.uint8)
        else:
            image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def _check_rate(fps: float, what: str) -> float:
    if not (isinstance(fps, int | float) and math.isfinite(fps) and fps > 0):
        raise UserError(f"{what} must be a positive number of frames per second, not {fps!r}")
    return float(fps)


def _decode(path: Path) -> tuple[np.ndarray | None, str | None]:
    """Decode one image file as grey uint8: (image, None), or (None, why) if it cannot be read
    or the decoder reported damaged data (a truncated JPEG is not used as a whole frame)."""
    img, damage = decode_image(path)
    if img is None:
        return None, f"{path}: cannot read image (corrupt or not an image)"
    if damage is not None:
        return None, f"{path}: damaged image, the decoder reported '{damage}'"
    return (img if img.flags.c_contiguous else np.ascontiguousarray(img)), None


# ------------------------------------------------------------------------------------------
# the base class
# ------------------------------------------------------------------------------------------


class FrameSource:
    """An iterator of :class:`Frame` with counters; close it (or use it as a context manager).

    Attributes: ``description`` (for logs), ``size`` (width, height) px once known (None
    before the first frame of a camera), ``length`` (number of frames if known in advance),
    ``live`` (True for a camera: frames come at the device's pace and are not replayable),
    ``frames``, ``reopens``, ``read_errors`` (counters), ``gaps`` (camera outages),
    ``end_reason`` (why the source ended, once it has), ``failed`` (it ended abnormally).

    ``realtime`` paces delivery: each frame is held back until ``t_s`` minus the first frame's
    ``t_s`` has elapsed since the first frame was delivered. Frames are never dropped; a
    consumer late by more than one frame interval re-anchors the schedule (no burst to catch
    up). Cameras are paced by the device and ignore it.
    """

    live = False

    def __init__(self, description: str, *, realtime: bool = False,
                 warn: Warn | None = None) -> None:
        self.description = description
        self.size: tuple[int, int] | None = None
        self.length: int | None = None
        self.realtime = realtime
        self.warn: Warn = warn or print_warning
        self.frames = 0
        self.reopens = 0
        self.read_errors = 0
        self.gaps: list[Gap] = []
        self.end_reason: str | None = None
        self.failed = False
        self._first_name: str | None = None
        self._done = False
        self._clock_offset: float | None = None  # wall time - t_s of the pacing schedule, s
        self._last_t: float | None = None

    # --- iterator protocol ---------------------------------------------------------------

    def __iter__(self) -> FrameSource:
        return self

    def __next__(self) -> Frame:
        if self._done:
            raise StopIteration
        try:
            frame = self._next_frame()
        except BaseException:
            self._finish("error")
            raise
        if frame is None:
            self._finish(self.end_reason or "end of source")
            raise StopIteration
        return frame

    def close(self) -> None:
        """Release the device, file or worker thread. Idempotent."""
        if not self._done:
            self._finish("closed")

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # --- for subclasses ------------------------------------------------------------------

    def _next_frame(self) -> Frame | None:
        """The next frame, or None at the end. Subclasses implement this."""
        raise NotImplementedError

    def _release(self) -> None:
        """Free resources. Subclasses override."""

    def _finish(self, reason: str) -> None:
        self._done = True
        if self.end_reason is None:
            self.end_reason = reason
        self._release()

    def _make(self, image: np.ndarray, t_s: float, name: str, *, truth: object | None = None,
              error: str | None = None, exposed_s: float | None = None) -> Frame:
        """Check the size, pace, count and wrap one decoded image."""
        h, w = image.shape[:2]
        if self.size is None:
            self.size = (w, h)
            self._first_name = name
        elif (w, h) != self.size:
            raise UserError(
                f"{name}: frame is {w}x{h} px, but {self._first_name} is "
                f"{self.size[0]}x{self.size[1]} px; all frames of a source must have one size")
        if self.realtime:
            self._pace(t_s)
        self._last_t = t_s
        frame = Frame(self.frames, t_s, image, name, truth, error, exposed_s)
        self.frames += 1
        return frame

    def _pace(self, t_s: float) -> None:
        now = time.monotonic()
        if self._clock_offset is None:
            self._clock_offset = now - t_s
            return
        due = t_s + self._clock_offset
        if due > now:
            time.sleep(due - now)
        elif self._last_t is not None and now - due > t_s - self._last_t:
            self._clock_offset = now - t_s  # more than a frame late: re-anchor, no burst


# ------------------------------------------------------------------------------------------
# camera
# ------------------------------------------------------------------------------------------


def camera_opener(index: int, fps: float | None = None,
                  settings: CameraSettings | None = None) -> Callable[[], cv2.VideoCapture]:
    """A function that opens camera ``index`` (one-frame driver buffer, optional rate, fixed
    :class:`CameraSettings` applied at every open)."""

    def open_camera() -> cv2.VideoCapture:
        cap = cv2.VideoCapture(index)
        if cap.isOpened():
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # newest frame, not a stale queue; may be no-op
            if fps is not None:
                cap.set(cv2.CAP_PROP_FPS, fps)
            if settings is not None:
                apply_camera_settings(cap, settings)
        return cap

    return open_camera


class CameraSource(FrameSource):
    """A live capture, reopened with back-off when it stops delivering frames.

    ``opener`` returns a new ``cv2.VideoCapture`` each call (injectable, so the back-off can be
    driven by any capture). After a failed read the capture is released; reopen attempts wait
    ``backoff_start_s``, doubling up to ``backoff_max_s``, until the outage has lasted
    ``reopen_timeout_s`` (all in s), then the source ends with ``failed`` set.
    """

    live = True

    def __init__(self, opener: Callable[[], cv2.VideoCapture], label: str = "cam0", *,
                 reopen_timeout_s: float = 30.0, backoff_start_s: float = 0.1,
                 backoff_max_s: float = 2.0, description: str | None = None,
                 warn: Warn | None = None) -> None:
        super().__init__(description or f"camera {label}", warn=warn)
        self.label = label
        self.reopen_timeout_s = float(reopen_timeout_s)
        self.backoff_start_s = float(backoff_start_s)
        self.backoff_max_s = float(backoff_max_s)
        self._opener = opener
        self._cap: cv2.VideoCapture | None = self._open()
        if self._cap is None:
            raise UserError(f"{self.description}: cannot open the device"
                            " (not connected, in use by another program, or a wrong index)")
        #: the exposure, gain and white balance the driver reports (see CameraSettings)
        self.settings = CameraSettings(
            *(v if v > 0 else None for v in (self._cap.get(cv2.CAP_PROP_EXPOSURE),
                                              self._cap.get(cv2.CAP_PROP_GAIN),
                                              self._cap.get(cv2.CAP_PROP_WB_TEMPERATURE))))
        w = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self.requested_size = (w, h) if w > 0 and h > 0 else None  # what the driver says, px
        self.decoder_warnings = 0  # frames with a complaint of the driver or the decoder
        self._exposed: float | None = None
        self._gap: Gap | None = None
        self._delay_s = self.backoff_start_s

    def _open(self) -> cv2.VideoCapture | None:
        with captured():
            cap = self._opener()
        if cap is not None and cap.isOpened():
            return cap
        if cap is not None:
            cap.release()
        return None

    def _read(self) -> tuple[np.ndarray | None, float]:
        assert self._cap is not None
        with captured() as noise:  # the driver's and the MJPEG decoder's complaints
            ok = self._cap.grab()
            t = time.monotonic()
            stamp = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if ok else 0.0
            # the driver's buffer time, if on this clock (V4L2: CLOCK_MONOTONIC) and plausible
            self._exposed = stamp if t - 2.0 < stamp <= t else None
            ok, img = self._cap.retrieve() if ok else (False, None)
        if noise:
            self.decoder_warnings += 1
            if self.decoder_warnings == 1:
                self.warn(f"{self.description}: the driver reported '{plain(noise[0])}' at frame "
                          f"{self.frames}; further reports are counted in the summary")
        return (img if ok and img is not None and img.size else None), t

    def _next_frame(self) -> Frame | None:
        while True:
            if self._cap is not None:
                img, t = self._read()
                if img is not None:
                    if self._gap is not None:
                        self._gap.end_s = t
                        self.warn(f"{self.description}: frames again after an outage of"
                                  f" {self._gap.duration_s:.1f} s ({self._gap.attempts}"
                                  " reopen attempts)")
                        self._gap = None
                        self._delay_s = self.backoff_start_s
                    return self._make(to_grey(img), t, f"{self.label}:{self.frames}",
                                      exposed_s=self._exposed)
                self.read_errors += 1
                self._cap.release()
                self._cap = None
                if self._gap is None:
                    self._gap = Gap(start_s=t, after_frame=self.frames - 1)
                    self.gaps.append(self._gap)
                    self.warn(f"{self.description}: no frame after frame {self.frames - 1};"
                              f" reopening with back-off (giving up after"
                              f" {self.reopen_timeout_s:g} s)")
            gap = self._gap
            assert gap is not None
            left = gap.start_s + self.reopen_timeout_s - time.monotonic()
            if left <= 0:
                self.failed = True
                self.end_reason = (f"{self.description}: no frame for "
                                   f"{time.monotonic() - gap.start_s:.1f} s ({gap.attempts}"
                                   " reopen attempts); giving up")
                self.warn(self.end_reason)
                return None
            time.sleep(min(self._delay_s, left))
            self._delay_s = min(2 * self._delay_s, self.backoff_max_s)
            gap.attempts += 1
            self.reopens += 1
            self._cap = self._open()

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# ------------------------------------------------------------------------------------------
# video file
# ------------------------------------------------------------------------------------------


class VideoSource(FrameSource):
    """A video file, frame by frame, to its end. Times from the decoder (see module doc)."""

    def __init__(self, path: Path, *, fps: float | None = None,
                 default_fps: float = DEFAULT_FPS, realtime: bool = False,
                 warn: Warn | None = None) -> None:
        super().__init__(f"video {path}", realtime=realtime, warn=warn)
        self.path = path
        if not path.exists():
            raise UserError(f"{path}: no such file")
        if not path.is_file():
            raise UserError(f"{path}: is not a file")
        with captured() as noise:
            cap = cv2.VideoCapture(str(path))
            opened = cap.isOpened()
            ok, img = cap.read() if opened else (False, None)
        if not opened or not ok or img is None:
            cap.release()
            why = f" ({plain(noise[-1])})" if noise else ""
            raise UserError(f"{path}: cannot read as a video{why}")
        self._cap: cv2.VideoCapture | None = cap
        self._pending: np.ndarray | None = img
        # FFmpeg's notes on opening a file cannot be told from a complaint about the first
        # frame, read with it: the first frame is taken as it comes
        self._first_damage: str | None = None
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.length = n if n > 0 else None
        self._fixed_fps = fps
        file_fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = fps or (file_fps if file_fps and math.isfinite(file_fps) and file_fps > 0
                           else default_fps)  # frames per second, for the fallback times
        self._t_offset: float | None = None  # set once the container's times are unusable
        h, w = img.shape[:2]
        self.size = (w, h)
        self._first_name = f"{path.name}:0"
        self.description = f"video {path} ({w}x{h} px, {self.fps:g} fps" + (
            f", {self.length} frames)" if self.length else ")")

    def _time(self, index: int) -> float:
        if self._fixed_fps:
            return index / self._fixed_fps
        if self._t_offset is None:
            assert self._cap is not None
            t = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if math.isfinite(t) and (self._last_t is None or t > self._last_t):
                return t
            # the container stopped giving times: continue from the last one at the file rate
            last = self._last_t if self._last_t is not None else -1.0 / self.fps
            self._t_offset = last - (index - 1) / self.fps
        return self._t_offset + index / self.fps

    def _next_frame(self) -> Frame | None:
        if self._cap is None:
            return None
        damage = None
        if self._pending is not None:
            img, self._pending = self._pending, None
            damage = self._first_damage
        else:
            with captured() as noise:
                ok, img = self._cap.read()
            damage = damage_report(noise)
            if not ok or img is None:
                if self.length and self.frames < self.length - 1:
                    self.warn(f"{self.path}: ended after {self.frames} frames, but the file"
                              f" says {self.length}; the rest could not be decoded")
                self.end_reason = "end of file"
                return None
        t = self._time(self.frames)
        name = f"{self.path.name}:{self.frames}"
        if damage is not None:
            # the decoder concealed damaged data: the frame is not used as if it were whole
            msg = f"{self.path}: frame {self.frames} is damaged, the decoder reported '{damage}'"
            self.read_errors += 1
            self.warn(f"{msg}; delivered blank and flagged")
            return self._make(np.zeros_like(to_grey(img)), t, name, error=msg)
        return self._make(to_grey(img), t, name)

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


# ------------------------------------------------------------------------------------------
# image sequence
# ------------------------------------------------------------------------------------------


def sequence_files(spec: str) -> list[Path]:
    """The image files of a glob or a directory, in natural order. None is an error."""
    path = Path(spec)
    if glob.has_magic(spec) and not path.exists():
        matches = [Path(m) for m in glob.glob(spec, recursive=True)]
        files = [p for p in matches if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
        if not files:
            other = f" ({len(matches)} other files or directories match)" if matches else ""
            raise UserError(f"{spec}: no image file matches this pattern{other}")
    elif path.is_dir():
        files = [p for p in path.iterdir()
                 if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
        if not files:
            raise UserError(f"{path}: directory holds no image files"
                            f" ({', '.join(sorted(IMAGE_SUFFIXES))})")
    elif path.is_file():
        files = [path]
    else:
        raise UserError(f"{path}: no such file or directory")
    files.sort(key=lambda p: natural_key(str(p)))
    return files


def read_sidecar(sidecar: Path, files: list[Path], warn: Warn | None = None) -> list[float]:
    """Times in s of ``files`` from a CSV with header ``file,t_s``; one error per bad line.

    ``file`` is a file name, or a path relative to the sidecar's directory. Every file must be
    listed, once, with a finite time, and times must increase in the files' (natural) order.
    Rows for files not in the sequence are allowed (a glob may pick a subset) but reported.
    """
    if not sidecar.is_file():
        raise UserError(f"{sidecar}: no such timestamps file")
    rows: dict[str, tuple[float, int]] = {}
    try:
        with open(sidecar, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            if "file" not in header or "t_s" not in header:
                raise UserError(f"{sidecar}:1: header must name the columns file,t_s"
                                f" (found {','.join(header) or 'nothing'})")
            i_file, i_t = header.index("file"), header.index("t_s")
            for row in reader:
                line = reader.line_num
                if not any(c.strip() for c in row):
                    continue
                if len(row) <= max(i_file, i_t):
                    raise UserError(f"{sidecar}:{line}: expected columns file,t_s, got"
                                    f" {','.join(row)!r}")
                name, raw = row[i_file].strip(), row[i_t].strip()
                try:
                    t = float(raw)
                except ValueError:
                    t = math.nan
                if not math.isfinite(t):
                    raise UserError(f"{sidecar}:{line}: t_s {raw!r} for {name} is not a number"
                                    " of seconds")
                key = PurePosixPath(name.replace("\\", "/")).as_posix()
                if key in rows:
                    raise UserError(f"{sidecar}:{line}: {name} is listed twice (first on line"
                                    f" {rows[key][1]})")
                rows[key] = (t, line)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise UserError(f"{sidecar}: cannot read timestamps ({exc})") from exc
    base = sidecar.parent.resolve()
    times: list[float] = []
    used: set[str] = set()
    prev: tuple[float, int, Path] | None = None
    for f in files:
        try:
            rel = f.resolve().relative_to(base).as_posix()
        except ValueError:
            rel = None
        key = rel if rel in rows else f.name
        if key not in rows:
            raise UserError(f"{sidecar}: no time for {f} (every frame needs a row file,t_s)")
        t, line = rows[key]
        if prev is not None and t <= prev[0]:
            raise UserError(f"{sidecar}:{line}: t_s {t:g} for {f.name} is not after {prev[0]:g}"
                            f" for {prev[2].name} (line {prev[1]}); times must increase in"
                            " file order")
        used.add(key)
        times.append(t)
        prev = (t, line, f)
    extra = [k for k in rows if k not in used]
    if extra:
        (warn or print_warning)(f"{sidecar}: {len(extra)} listed files are not in the"
                                f" sequence (first: {extra[0]})")
    return times


class ImageSequence(FrameSource):
    """Image files decoded as grey in order, optionally ahead in a worker thread.

    ``times`` (s, one per file) or ``fps`` (t_s = index / fps) give the times. ``read_ahead``
    is how many files one worker thread decodes ahead of the caller (0: decode in the caller's
    thread); ``cv2.imread`` releases the GIL, so decoding overlaps the caller's work on the
    current frame when a second core is free. ``bad_frames`` is ``"mark"`` or ``"raise"``
    (see the module doc).
    """

    def __init__(self, files: list[Path], *, times: list[float] | None = None,
                 fps: float = DEFAULT_FPS, read_ahead: int = READ_AHEAD,
                 bad_frames: BadFrames = "mark", realtime: bool = False,
                 description: str | None = None, warn: Warn | None = None) -> None:
        super().__init__(description or f"{len(files)} images", realtime=realtime, warn=warn)
        if not files:
            raise UserError("no image files given")
        if bad_frames not in ("mark", "raise"):
            raise ValueError(f"bad_frames must be 'mark' or 'raise', not {bad_frames!r}")
        if times is not None and len(times) != len(files):
            raise ValueError("one time per file")
        self.files = files
        self.length = len(files)
        self.fps = fps
        self.bad_frames = bad_frames
        self._times = times
        self._i = 0
        self.read_ahead = max(0, int(read_ahead))
        self._pool: ThreadPoolExecutor | None = None
        if self.read_ahead and len(files) > 1:
            # imported when needed: concurrent.futures (logging with it) is ~4 ms of start-up
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, "dozervision-readahead")
        self._ahead: deque[Future] = deque()  # decodes of files _i .. _i + len - 1
        # the first decodable file gives the size before iteration (and proves the set usable)
        first = _decode(files[0])
        probe, probe_name = first[0], files[0].name
        if probe is None:
            for f in files[1:]:
                probe, probe_name = _decode(f)[0], f.name
                if probe is not None:
                    break
            else:
                raise UserError(str(first[1]) + ("; no file of the sequence can be read"
                                                 if len(files) > 1 else ""))
        assert probe is not None
        self.size = (probe.shape[1], probe.shape[0])
        self._first_name = probe_name
        self._first = first
        self._submitted = 1  # files before this one are decoded or being decoded
        self._top_up()

    def _top_up(self) -> None:
        if self._pool is None:
            return
        end = min(len(self.files), self._i + 1 + self.read_ahead)
        while self._submitted < end:
            self._ahead.append(self._pool.submit(_decode, self.files[self._submitted]))
            self._submitted += 1

    def _next_frame(self) -> Frame | None:
        i = self._i
        n = len(self.files)
        if i >= n:
            return None
        if i == 0:
            img, msg = self._first
            self._first = (None, None)
        elif self._ahead:
            img, msg = self._ahead.popleft().result()
        else:
            img, msg = _decode(self.files[i])
        self._i = i + 1
        self._top_up()
        path = self.files[i]
        t = self._times[i] if self._times is not None else i / self.fps
        if img is None:
            msg = msg or f"{path}: cannot read image (corrupt or not an image)"
            if self.bad_frames == "raise":
                raise UserError(msg)
            self.read_errors += 1
            assert self.size is not None  # known: some file decoded in __init__
            self.warn(f"{msg}; frame {self.frames} delivered blank and flagged")
            return self._make(np.zeros(self.size[::-1], np.uint8), t, path.name, error=msg)
        return self._make(img, t, path.name)

    def _release(self) -> None:
        for fut in self._ahead:
            fut.cancel()
        self._ahead.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# ------------------------------------------------------------------------------------------
# synthetic rig
# ------------------------------------------------------------------------------------------


class SynthSource(FrameSource):
    """The synthetic rig's robot on a path, rendered frame by frame with its true state.

    ``frames_iter`` yields ``(state, image)`` with ``state.t_s`` in s; the scene's time is
    the frame's ``t_s`` (kept increasing across loops of the path) and ``state`` is
    :attr:`Frame.truth`. ``fps`` is the scene's frame rate, Hz (for the description).
    """

    def __init__(self, frames_iter: Iterator[tuple[object, np.ndarray]], scene: str, *,
                 fps: float = DEFAULT_FPS, realtime: bool = True,
                 warn: Warn | None = None) -> None:
        pace = "real time" if realtime else "as fast as possible"
        super().__init__(f"synthetic rig, scene {scene!r}, {fps:g} fps, {pace}",
                         realtime=realtime, warn=warn)
        self.scene = scene
        self.fps = fps
        self._it = frames_iter
        self._loop_offset = 0.0  # added to the scene's time after it restarts, s
        self._prev_scene_t: float | None = None
        self._pending: tuple[object, np.ndarray] | None = None
        try:
            self._pending = next(self._it)
        except StopIteration:
            self._pending = None
        except (ValueError, KeyError) as exc:
            raise UserError(f"synth:{scene}: {exc}") from exc

    def _next_frame(self) -> Frame | None:
        if self._pending is not None:
            item, self._pending = self._pending, None
        else:
            item = next(self._it, None)
        if item is None:
            self.end_reason = "end of the synthetic path"
            return None
        state, image = item
        t_scene = float(state.t_s)  # type: ignore[attr-defined]
        if self._prev_scene_t is not None and t_scene <= self._prev_scene_t:
            # the path started again: continue the clock one frame after the last time
            self._loop_offset += self._prev_scene_t + 1.0 / self.fps - t_scene
        self._prev_scene_t = t_scene
        idx = getattr(state, "frame", self.frames)
        return self._make(to_grey(np.asarray(image)), t_scene + self._loop_offset,
                          f"synth:{self.scene}:{idx}", truth=state)

    def _release(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()


# ------------------------------------------------------------------------------------------
# the --source string
# ------------------------------------------------------------------------------------------


def open_source(spec: str, *, fps: float | None = None, default_fps: float = DEFAULT_FPS,
                timestamps: Path | None = None, reopen_timeout_s: float = 30.0,
                realtime: bool | None = None, read_ahead: int = READ_AHEAD,
                bad_frames: BadFrames = "mark", seed: int = 0, loop: bool = True,
                warn: Warn | None = None,
                settings: CameraSettings | None = None) -> FrameSource:
    """Open the frame source named by ``spec`` (the ``--source`` string; forms in the module doc).

    ``fps`` (Hz) is the user's explicit rate: image sequences get t_s = index / fps (and no
    sidecar is looked for), video files get it instead of their own times, a camera is asked
    for it, the synthetic rig renders at it. ``default_fps`` (Hz; pass the rig's
    ``frame_rate_hz``) is used when neither ``fps`` nor a sidecar gives times.
    ``timestamps`` is a ``file,t_s`` CSV for an image sequence (not with ``fps``).
    ``reopen_timeout_s`` (s) is how long a camera may deliver nothing before the source ends.
    ``realtime`` paces delivery at the frames' times; None means on for ``synth`` only.
    ``read_ahead`` is how many images a worker thread decodes ahead (0: none);
    ``bad_frames`` says what a corrupt image does (``"mark"`` or ``"raise"``). ``seed`` and
    ``loop`` are for the synthetic rig. ``warn`` receives one-line reports (camera outages,
    corrupt frames); the default prints them to stderr. ``settings``: a camera's fixed
    exposure, gain and white balance (:class:`CameraSettings`). Bad input is a
    :class:`UserError` naming the file (and line).
    """
    if fps is not None:
        fps = _check_rate(fps, "--fps")
    default_fps = _check_rate(default_fps, "the default frame rate")
    spec = spec.strip()
    if not spec:
        raise UserError(f"empty frame source; use {ACCEPTED_FORMS}")
    is_sequence = _names_a_sequence(spec)
    if timestamps is not None and not is_sequence:
        raise UserError(f"{timestamps}: a timestamps file applies to image sequences only,"
                        f" not to {spec}")
    if settings is not None and settings.any_fixed() and not re.fullmatch(r"\d+", spec):
        raise UserError(f"{spec}: --exposure, --gain and --white-balance fix a camera's "
                        "settings (a camera index such as 0), not a recording's")
    if re.fullmatch(r"\d+", spec):
        index = int(spec)
        return CameraSource(camera_opener(index, fps, settings), f"cam{index}",
                            reopen_timeout_s=reopen_timeout_s, description=f"camera {index}",
                            warn=warn)
    if spec.startswith("synth-scan"):
        raise UserError(f"{spec}: a synthetic scan camera is a source of `dozervision scan` "
                        "only")
    if spec == "synth" or spec.startswith("synth:"):
        paced = True if realtime is None else realtime
        return _open_synth(spec, fps or default_fps, realtime=paced, seed=seed, loop=loop,
                           warn=warn)
    if is_sequence:
        return _open_sequence(spec, fps, default_fps, timestamps, realtime=bool(realtime),
                              read_ahead=read_ahead, bad_frames=bad_frames, warn=warn)
    return _open_video(spec, fps, default_fps, realtime=bool(realtime), warn=warn)


def _names_a_sequence(spec: str) -> bool:
    """A glob that names no existing file, a directory, or one image file."""
    path = Path(spec)
    return (glob.has_magic(spec) and not path.exists()) or path.is_dir() or (
        path.suffix.lower() in IMAGE_SUFFIXES)


def _open_synth(spec: str, fps: float, *, realtime: bool, seed: int, loop: bool,
                warn: Warn | None) -> SynthSource:
    """``synth[:SCENE]`` rendered at ``fps`` (Hz); the scene defaults to ``path``."""
    scene = spec.partition(":")[2] or "path"
    try:
        from dozervision.synth.tracking import live_frames
    except ModuleNotFoundError as exc:
        if exc.name != "dozervision.synth.tracking":
            raise
        raise UserError(f"{spec}: the synthetic tracking rig is not installed"
                        " (dozervision.synth.tracking)") from exc
    return SynthSource(live_frames(scene, seed=seed, fps=fps, loop=loop), scene, fps=fps,
                       realtime=realtime, warn=warn)


def _open_sequence(spec: str, fps: float | None, default_fps: float, timestamps: Path | None,
                   *, realtime: bool, read_ahead: int, bad_frames: BadFrames,
                   warn: Warn | None) -> ImageSequence:
    """An image glob, directory or file; times from ``timestamps``, the sidecar found next to
    the frames (unless ``fps`` is given), or index / (``fps`` or ``default_fps``)."""
    files = sequence_files(spec)
    if timestamps is not None and fps is not None:
        raise UserError(f"{timestamps}: give either --fps or a timestamps file, not both")
    sidecar = timestamps
    if sidecar is None and fps is None:
        auto = files[0].parent / SIDECAR_NAME
        sidecar = auto if auto.is_file() else None
    times = read_sidecar(Path(sidecar), files, warn) if sidecar is not None else None
    rate = fps or default_fps
    clock = f"times from {sidecar}" if sidecar is not None else f"{rate:g} fps"
    return ImageSequence(files, times=times, fps=rate, read_ahead=read_ahead,
                         bad_frames=bad_frames, realtime=realtime,
                         description=f"images {spec} ({len(files)} files, {clock})", warn=warn)


def _open_video(spec: str, fps: float | None, default_fps: float, *, realtime: bool,
                warn: Warn | None) -> VideoSource:
    """A video file: by its suffix, or any other file the decoder can read."""
    path = Path(spec)
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return VideoSource(path, fps=fps, default_fps=default_fps, realtime=realtime, warn=warn)
    if path.is_file():
        try:
            return VideoSource(path, fps=fps, default_fps=default_fps, realtime=realtime,
                               warn=warn)
        except UserError:
            raise UserError(f"{spec}: not a frame source; use {ACCEPTED_FORMS}") from None
    raise UserError(f"{spec}: no such file, directory or device; use {ACCEPTED_FORMS}")
