"""A live tracking session: frames from a source -> :func:`track_frame` -> outputs -> a summary.

:func:`run_session` is what ``dozervision track`` does: it loads the rig and the tracking
camera, opens the frame source and the outputs, tracks every frame and returns a
:class:`SessionResult` (the counts and times of :class:`Summary`, and how the run ended).

Every frame's result goes, in order, to a list of outputs, each an object with
``write(arrived, result)`` and ``close()`` (:class:`Output`): the POSE message to PC1, the pose
log, the summary, then the recording of the frame and the preview. A further per-frame output
(the PROFILE message of the material variables) is one more object in that list. The summary
takes a frame's processing time when its turn comes, so the time runs from the frame's arrival
to its pose published and logged, and leaves out the recording and the preview's drawing.

Every output is checked before the first frame (docs/errors.md): a failure during the run
stops it, with the summary of what was done and one line (:class:`SessionStopped`).

Clocks: ``time.perf_counter()`` for processing times; ``time.monotonic()`` for the link (a
camera's ``t_s`` is on it too, so it is the POSE's capture time; a recorded frame's capture
time is its arrival).
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from dozervision.camera.files import BoardPlacement, load_camera, placement_warning, read_placement
from dozervision.camera.model import CameraModel
from dozervision.config import RigConfig, load_rig
from dozervision.errors import UserError
from dozervision.tracking.sources import (
    IMAGE_SUFFIXES,
    SIDECAR_NAME,
    VIDEO_SUFFIXES,
    CameraSettings,
    Frame,
    FrameSource,
    open_source,
    print_warning,
)
from dozervision.tracking.tracker import (
    LOST,
    REACQUIRED,
    STATUSES,
    TRACKED,
    FrameResult,
    TrackerModel,
    TrackerState,
    track_frame,
)

if TYPE_CHECKING:
    from dozervision.link import protocol
    from dozervision.link.serial_link import Link
    from dozervision.profile.variables import ProfileArrays

__all__ = [
    "Arrived",
    "Output",
    "SessionResult",
    "SessionStopped",
    "Summary",
    "load_tracking_camera",
    "pose_message",
    "run_session",
]


@dataclass(frozen=True)
class Arrived:
    """A frame as the session received it: ``perf_s`` = ``time.perf_counter()`` and
    ``monotonic_s`` = ``time.monotonic()`` at its arrival (s); ``capture_s`` its capture time
    on the ``time.monotonic()`` clock (a camera's ``t_s``, else the arrival)."""

    frame: Frame
    perf_s: float
    monotonic_s: float
    capture_s: float

    @classmethod
    def now(cls, frame: Frame, live: bool) -> Arrived:
        """Stamp ``frame`` on arrival; ``live``: it is a camera's (``t_s`` is monotonic)."""
        perf_s, monotonic_s = time.perf_counter(), time.monotonic()
        return cls(frame, perf_s, monotonic_s, frame.t_s if live else monotonic_s)


class Output(Protocol):
    """Something every frame's result goes to, in the session's order."""

    def write(self, arrived: Arrived, result: FrameResult) -> None: ...

    def close(self) -> None: ...


@dataclass
class Summary:
    """Counts and per-frame processing times (s) of a run; truth errors for the synthetic rig.

    An :class:`Output`: :meth:`write` records a frame's time from its arrival until then.
    """

    frames: int = 0
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STATUSES, 0))
    times_s: list[float] = field(default_factory=list)
    read_errors: int = 0
    wall_s: float = 0.0
    centre_err_px: list[float] = field(default_factory=list)
    world_err_mm: list[float] = field(default_factory=list)
    false_poses: int = 0

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        self.add(result, time.perf_counter() - arrived.perf_s)
        if arrived.frame.error is not None:
            self.read_errors += 1
        if arrived.frame.truth is not None:
            self.add_truth(result, arrived.frame.truth)

    def close(self) -> None:
        pass

    def add(self, result: FrameResult, seconds: float) -> None:
        self.frames += 1
        self.counts[result.status] += 1
        self.times_s.append(seconds)

    def add_truth(self, result: FrameResult, truth: object) -> None:
        """Compare with the synthetic rig's true state (a ``RobotState``)."""
        if result.pose is None:
            return
        from dozervision.synth.evaluate import FALSE_POSE_MM, pose_errors

        e_px, e_mm, _ = pose_errors(result.pose, truth)
        self.world_err_mm += e_mm
        self.centre_err_px += e_px
        if max(e_mm) > FALSE_POSE_MM:
            self.false_poses += 1

    def lines(self) -> list[str]:
        t = np.array(self.times_s or [math.nan]) * 1e3
        fps = self.frames / self.wall_s if self.wall_s > 0 else math.nan
        out = [
            f"frames {self.frames}: tracked {self.counts[TRACKED]}, reacquired "
            f"{self.counts[REACQUIRED]}, lost {self.counts[LOST]}"
            + (f" ({self.read_errors} unreadable)" if self.read_errors else ""),
            f"processing per frame: median {np.median(t):.2f} ms, 99th percentile "
            f"{np.percentile(t, 99):.2f} ms; {fps:.1f} frames/s overall",
        ]
        if self.centre_err_px:
            px, mm = np.array(self.centre_err_px), np.array(self.world_err_mm)
            out.append(
                f"against the synthetic truth: centre error median {np.median(px):.3f} px, "
                f"95th percentile {np.percentile(px, 95):.3f} px; world error median "
                f"{np.median(mm):.3f} mm; false poses {self.false_poses}")
        return out


#: more than this fraction of the frames lost: the summary warns (all lost: the run failed)
MOST_LOST = 0.5


@dataclass(frozen=True)
class SessionResult:
    """How a session ended: its :class:`Summary`; ``interrupted`` by Ctrl-C; ``failure`` why
    the source gave up (a camera that stopped delivering; None otherwise); ``error`` the
    one-line reason the run was stopped by an output or a frame (a full disk, a frame of
    another size; None otherwise); the pose log's path, the recording's directory and the
    link's counters line, if there were a log, a recording and a link; ``link_trouble`` why
    the link never worked (the port never opened, no heartbeat from PC1), None if it did."""

    summary: Summary
    interrupted: bool = False
    failure: str | None = None
    log_path: Path | None = None
    link_report: str | None = None
    error: str | None = None
    record_dir: Path | None = None
    link_trouble: str | None = None

    def lines(self) -> list[str]:
        """The report for the user, one line each."""
        out = ["interrupted"] if self.interrupted else []
        out += self.summary.lines()
        if self.log_path is not None:
            out.append(f"pose log: {self.log_path}")
        if self.record_dir is not None:
            out.append(f"recording: {self.record_dir} (frames and {SIDECAR_NAME})")
        if self.link_report is not None:
            out.append(self.link_report)
        if self.link_trouble is not None:
            out.append(self.link_trouble)
        return out

    @property
    def all_lost(self) -> bool:
        """Frames came, and the targets were found in none of them."""
        s = self.summary
        return s.frames > 0 and s.counts[LOST] == s.frames

    def warnings(self) -> list[str]:
        """What the user must hear about the run (one line each): most frames lost."""
        s = self.summary
        lost = s.counts[LOST]
        if s.frames and not self.all_lost and lost > MOST_LOST * s.frames:
            return [f"{lost} of {s.frames} frames lost ({100 * lost / s.frames:.0f} %): check "
                    "the camera file, the rig's target sizes, height and threshold, and the "
                    "source"]
        return []


def load_tracking_camera(path: Path, missing_hint: str = "give it with --camera"
                         ) -> CameraModel:
    """The tracking camera; without a floor pose it cannot map pixels to the world.
    ``missing_hint`` ends the message of a file that does not exist."""
    camera = load_camera(path, missing_hint=missing_hint)
    if not camera.has_floor_pose:
        raise UserError(
            f"{path}: the camera file has no floor pose; run `dozervision calibrate-floor` "
            f"with an image of the board lying on the floor first")
    return camera


def pose_message(result: FrameResult, capture_s: float) -> protocol.Pose:
    """The POSE message of one frame; ``capture_s`` on the time.monotonic() clock."""
    from dozervision.link import protocol as p

    capture_us = int(round(capture_s * 1e6))
    pose = result.pose
    if pose is None:
        return p.Pose.lost(capture_us, 0, result.frame)
    status = p.PoseStatus.TRACKED if result.status == TRACKED else p.PoseStatus.REACQUIRED
    # the targets' heights and pitch with where they come from (a pose without them: UNKNOWN)
    heights = p.HeightStatus[pose.height_status.upper()]
    z_c, z_b, pitch = pose.z_c_mm, pose.z_b_mm, pose.pitch_deg
    if heights == p.HeightStatus.UNKNOWN or not all(map(math.isfinite, (z_c, z_b, pitch))):
        heights, z_c, z_b, pitch = p.HeightStatus.UNKNOWN, math.nan, math.nan, math.nan
    return p.Pose(capture_us, 0, result.frame, pose.x_c_mm, pose.y_c_mm, pose.x_b_mm,
                  pose.y_b_mm, pose.heading_deg, pose.v_b_mm_s, pose.x_a_mm, status,
                  z_c, z_b, pitch, heights)


def run_session(
    source: str, *, camera_path: Path | None = None, rig_path: Path | None = None,
    log_path: Path | None = None, preview_path: Path | None = None,
    max_frames: int | None = None, fps: float | None = None, timestamps_path: Path | None = None,
    realtime: bool | None = None, serial_port: str | None = None,
    serial_log_path: Path | None = None, record_path: Path | None = None,
    ctrl_c_ends_run: bool = True, warn: Callable[[str], None] | None = None,
    heightmap_path: Path | None = None, candidates_path: Path | None = None,
    fixed_height: bool = False, height_calibration_frames: int = 15,
    camera_settings: CameraSettings | None = None,
) -> SessionResult:
    """Track every frame of ``source`` into the outputs asked for (the ``dozervision track``
    options).

    ``source``: the ``--source`` string (:func:`open_source`); ``camera_path``: tracking camera
    file with a floor pose (None: the rig's ``tracking_camera.calibration``); ``rig_path``: rig
    configuration (None: packaged); ``log_path``: pose log CSV; ``preview_path``: preview
    directory or video file; ``max_frames``: stop after this many; ``fps`` (Hz),
    ``timestamps_path``, ``realtime``: as for :func:`open_source`; ``serial_port``: publish
    every POSE to PC1 there; ``serial_log_path``: JSON-lines log of the link; ``record_path``:
    a directory to record the frames into (:mod:`dozervision.tracking.record`). An output given
    None is not made. ``ctrl_c_ends_run``: Ctrl-C is the run's normal end (the result says
    ``interrupted``); False: it propagates, after every output is closed. ``warn`` receives
    one-line warnings (default: stderr). ``heightmap_path``: a pre-pass height map: every
    frame's profile variables at its pose go to PC1 as PROFILE (after its POSE, same frame
    number and capture time; a lost frame's with no valid bit) and into the pose log's
    columns (:mod:`dozervision.profile.variables`); the material under the tracks predicts
    the targets' heights too, fused with the image's. ``candidates_path``: the candidates log
    (:mod:`dozervision.tracking.candidates`), every blob each frame's search looked at.
    ``fixed_height``: every target on the rig's target height (POSE heights ASSUMED), else
    measured from the images after ``height_calibration_frames`` posed frames on the bare
    floor (:mod:`dozervision.tracking.target_height`). ``camera_settings``: a live camera's
    fixed exposure, gain and white balance (:class:`~dozervision.tracking.sources.
    CameraSettings`; None or a field None: the driver's); the pose log records what the driver
    reports, and the tracking camera file's floor board placement.

    Bad input (rig, camera, source) and every output that cannot be written are a
    :class:`UserError` before the first frame is tracked. A failure during the run (a full
    disk, a frame of another size) stops it: everything opened is closed, then
    :class:`SessionStopped` (a :class:`UserError`) says why and carries the result so far.
    """
    warn = warn or print_warning
    rig = load_rig(rig_path)
    camera_file, missing_hint = _camera_to_load(camera_path, rig)
    camera = load_tracking_camera(camera_file, missing_hint)
    placement = read_placement(camera_file)  # its floor board's (one world frame)
    profiler = _open_profiler(heightmap_path, rig)
    if profiler is not None:  # one line when the map's floor board placement is not the camera's
        profiler.check_placement(placement, camera_file, warn)
    model = TrackerModel.from_rig(camera, rig, fixed_height=fixed_height,
                                  height_calibration_frames=height_calibration_frames,
                                  height_map=None if profiler is None else profiler.height_map)
    frames = open_source(source, fps=fps, default_fps=rig.tracking_camera.frame_rate_hz,
                         timestamps=timestamps_path, realtime=realtime, warn=warn,
                         settings=camera_settings)
    summary = Summary()
    interrupted = False
    error = None
    started = False
    try:
        with contextlib.ExitStack() as stack:
            stack.callback(frames.close)
            inputs = _source_files(frames)
            _check_outputs(log_path, preview_path, serial_log_path, record_path, inputs + [
                p for p in (camera_path, rig_path, timestamps_path, heightmap_path)
                if p is not None])
            log = _open_log(log_path, stack, profiler, _log_meta(placement, frames))
            record = _open_record(record_path, stack)
            link = _open_link(serial_port, serial_log_path, rig, stack, warn, profiler)
            # the summary times a frame up to its pose published and logged: the recording
            # and the preview come after it
            outputs: list[Output] = [out for out in (link, log) if out is not None]
            outputs += [summary] + ([record] if record is not None else [])
            explain = _CandidateStage(model) if candidates_path or preview_path else None
            if candidates_path is not None:
                outputs.append(stack.enter_context(contextlib.closing(
                    _CandidatesOutput(candidates_path, explain))))
            open_preview = _preview_opener(
                preview_path, fps or rig.tracking_camera.frame_rate_hz, stack, explain)
            started = True
            start = time.perf_counter()
            try:
                _track_frames(model, frames, outputs, open_preview, max_frames)
            except KeyboardInterrupt:
                if not ctrl_c_ends_run:
                    raise
                interrupted = True
            except UserError as exc:
                error = str(exc)
            summary.wall_s = time.perf_counter() - start
    except UserError as exc:  # an output that failed as it was closed (a video cut short)
        if not started:
            raise
        error = error or str(exc)
    link_report, trouble, log_error = (None, None, None) if link is None else link.report()
    result = SessionResult(
        summary, interrupted, frames.end_reason if frames.failed else None, log_path,
        link_report, error or log_error, record_path, trouble)
    if result.error is not None:
        raise SessionStopped(result.error, result)
    return result


class SessionStopped(UserError):
    """A run stopped by a failure during it (a full disk, a frame of another size): one line,
    and the :class:`SessionResult` of what was done before (``result``), so that its summary
    can still be printed."""

    def __init__(self, message: str, result: SessionResult) -> None:
        super().__init__(message)
        self.result = result


def _camera_to_load(camera_path: Path | None, rig: RigConfig) -> tuple[Path, str]:
    """The tracking camera file and what to say if it does not exist."""
    if camera_path is not None:
        return camera_path, "give it with --camera"
    default = Path(rig.tracking_camera.calibration_path)
    return default, (f"it is the rig file's [tracking_camera] calibration, relative to the "
                     f"working directory {Path.cwd()}; give the camera file with --camera")


def _source_files(frames: FrameSource) -> list[Path]:
    """The files a source reads (an image sequence and the sidecar beside it, a video), which
    no output may replace."""
    files = getattr(frames, "files", None)
    if files is not None:
        sidecar = files[0].parent / SIDECAR_NAME
        return list(files) + ([sidecar] if sidecar.is_file() else [])
    path = getattr(frames, "path", None)
    return [path] if isinstance(path, Path) else []


def _check_outputs(log_path: Path | None, preview_path: Path | None,
                   serial_log_path: Path | None, record_path: Path | None,
                   inputs: list[Path]) -> None:
    """Every output checked before the first frame: writable, not a directory or a device,
    not an input (``--log`` onto a frame), not named twice."""
    from dozervision.outputs import check_outputs
    from dozervision.tracking.preview import check_preview_target
    from dozervision.tracking.record import check_record_dir

    logs = ((log_path, "--log, the pose log"), (serial_log_path, "--serial-log, the link's log"))
    for path, what in logs:
        if path is None:
            continue
        if path.suffix.lower() in IMAGE_SUFFIXES | VIDEO_SUFFIXES:
            raise UserError(f"{path}: {what}, is a text file, not a {path.suffix} file (did a "
                            "glob expand into the option?)")
        try:
            check_outputs([path], inputs)
        except UserError as exc:
            raise UserError(f"{exc} ({what})") from None
    named = [p for p in (log_path, serial_log_path, preview_path, record_path) if p is not None]
    keys = [os.path.abspath(p) for p in named]
    for p, k in zip(named, keys, strict=True):
        if keys.count(k) > 1:
            raise UserError(f"{p}: named as two outputs")
    if preview_path is not None:
        check_preview_target(preview_path, inputs)
    if record_path is not None:
        check_record_dir(record_path, [p for p in inputs if p.suffix.lower() in IMAGE_SUFFIXES])


def _track_frames(
    model: TrackerModel, source: FrameSource, outputs: list[Output],
    open_preview: Callable[[tuple[int, int]], Output | None], max_frames: int | None,
) -> None:
    """The loop: each frame (up to ``max_frames``) tracked and handed to every output.

    The first frame's size is checked against the calibration before it is tracked, and the
    preview (which needs that size) opened then.
    """
    state = TrackerState()
    for k, frame in enumerate(itertools.islice(source, max_frames)):
        arrived = Arrived.now(frame, source.live)
        if k == 0:
            h, w = frame.image.shape[:2]
            model.camera.check_image_size(w, h, f"frame {frame.name}")
            preview = open_preview((w, h))
            if preview is not None:
                outputs = [*outputs, preview]
        result, state = _track(model, state, frame)
        for output in outputs:
            output.write(arrived, result)


def _track(
    model: TrackerModel, state: TrackerState, frame: Frame
) -> tuple[FrameResult, TrackerState]:
    """One frame's result and the next state; an unreadable frame is lost in its place and
    the next one is searched for afresh."""
    if frame.error is not None:
        return FrameResult(frame.t_s, frame.index, LOST, None, model.full_frame), TrackerState()
    return track_frame(model, state, frame.image, frame.t_s, frame.index)


# ---- the outputs ---------------------------------------------------------------------------


class _ProfileStage:
    """The profile variables at a frame's pose on the pre-pass height map, computed once per
    frame for the link and the log (after the POSE is sent: it never waits for them)."""

    def __init__(self, heightmap: Path, rig: RigConfig) -> None:
        from dozervision.laser.heightmap_files import load_npz
        from dozervision.profile.variables import RobotGeometry, prepare

        self._map = prepare(load_npz(heightmap))  # the fast method's tables, built once
        self._path = heightmap
        self._geometry = RobotGeometry.from_rig(rig)
        self._frame: int | None = None
        self._last: ProfileArrays | None = None

    @property
    def height_map(self) -> object:
        """The pre-pass map's tables: they predict the targets' heights too."""
        return self._map

    def check_placement(self, placement: BoardPlacement | None, camera: Path,
                        warn: Callable[[str], None]) -> None:
        """Warn when the map's and the tracking camera file ``camera``'s floor poses (its
        ``placement``) come from different placements of the floor board
        (:func:`~dozervision.camera.files.placement_warning`)."""
        from dozervision.laser.heightmap_files import load_placement

        line = placement_warning(load_placement(self._path), str(self._path), placement,
                                 str(camera))
        if line is not None:
            warn(line)

    def profile_for(self, result: FrameResult) -> ProfileArrays:
        """The variables at ``result``'s pose (one pose; computed once per frame)."""
        from dozervision.profile.variables import profile_at

        if self._frame != result.frame or self._last is None:
            self._last = profile_at(self._map, result.pose, self._geometry)
            self._frame = result.frame
        return self._last


def _open_profiler(path: Path | None, rig: RigConfig) -> _ProfileStage | None:
    return None if path is None else _ProfileStage(path, rig)


class _LogOutput:
    """The pose log (CSV), one row per frame (with the profile columns when ``profiler``)."""

    def __init__(self, path: Path, profiler: _ProfileStage | None = None,
                 meta: dict | None = None) -> None:
        from dozervision.profile.aux_run import AUX_COLUMNS
        from dozervision.tracking.poselog import PoseLogWriter

        self._profiler = profiler
        self._writer = PoseLogWriter(path, AUX_COLUMNS if profiler is not None else (), meta)

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        if self._profiler is None:
            self._writer.write(result)
            return
        from dozervision.profile.aux_run import aux_fields

        self._writer.write(result, aux_fields(self._profiler.profile_for(result), 0))

    def close(self) -> None:
        self._writer.close()


class _LinkOutput:
    """Every frame's POSE to PC1 (a lost frame too, so PC1 knows the tracker is alive)."""

    def __init__(self, link: Link, profiler: _ProfileStage | None = None) -> None:
        self._link = link
        self._profiler = profiler

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        pose = pose_message(result, arrived.capture_s)
        self._link.publish_pose(pose, arrival_s=arrived.monotonic_s)
        if self._profiler is not None:
            from dozervision.profile.variables import profile_message

            self._link.publish_profile(
                profile_message(self._profiler.profile_for(result), 0, result.frame,
                                pose.capture_time_us),
                arrival_s=arrived.monotonic_s)

    def close(self) -> None:
        self._link.close()

    def report(self) -> tuple[str, str | None, str | None]:
        """After :meth:`close`: the link's counters line, why it never worked (the port never
        opened, no heartbeat from PC1; None if it did) and why its log stopped (``cannot write
        FILE: why``, None if it did not)."""
        stats = self._link.stats()
        trouble = getattr(stats, "trouble", None)
        if trouble is not None:
            why = trouble()
        elif stats.received.get("HEARTBEAT", 0) == 0 and stats.pc1 is None:
            never_opened = (not stats.port_open and stats.reconnects == 0
                            and stats.port_lost == 0 and stats.open_failures > 0)
            why = f"serial link {stats.port}: " + (
                "the port never opened" if never_opened else "no heartbeat from PC1 ever arrived")
        else:
            why = None
        log_error = getattr(stats, "log_error", None)
        if log_error and why and "frame log" in why:
            why = None  # said as the run's error
        return f"serial link {self._link.port}: {stats.summary()}", why, log_error

    def open_error(self) -> str | None:
        """Why the port could not be opened at start, when the link says (else None)."""
        return getattr(self._link.stats(), "last_open_error", None)


class _CandidateStage:
    """Every candidate of a frame's search with its reason, computed once per frame for the
    candidates log and the preview (after the pose is published: it never delays it)."""

    def __init__(self, model: TrackerModel) -> None:
        self._model = model
        self._frame: int | None = None
        self._last: list = []

    def candidates_for(self, arrived: Arrived, result: FrameResult) -> list:
        from dozervision.tracking.candidates import frame_candidates

        if self._frame != result.frame:
            image = arrived.frame.image
            self._last = [] if arrived.frame.error is not None or image.ndim != 2 else (
                frame_candidates(self._model, image, result))
            self._frame = result.frame
        return self._last


class _CandidatesOutput:
    """The candidates log (``--candidates``): every frame's candidate rows."""

    def __init__(self, path: Path, stage: _CandidateStage) -> None:
        from dozervision.tracking.candidates import CandidatesWriter

        self._stage = stage
        self._writer = CandidatesWriter(path)

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        self._writer.write(result, self._stage.candidates_for(arrived, result))

    def close(self) -> None:
        self._writer.close()


class _PreviewOutput:
    """The preview picture of every frame (ROI, ellipses, heading, each candidate's reason),
    PNGs or a video."""

    def __init__(self, target: Path, fps: float, size: tuple[int, int],
                 stage: _CandidateStage | None = None) -> None:
        from dozervision.tracking.preview import PreviewWriter, draw

        self._draw = draw
        self._stage = stage
        self._writer = PreviewWriter(target, fps, size)

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        cands = None if self._stage is None else self._stage.candidates_for(arrived, result)
        self._writer.write(self._draw(arrived.frame.image, result, cands), result.frame)

    def close(self) -> None:
        self._writer.close()


class _RecordOutput:
    """Every frame as it came, into a recording directory (``--record``)."""

    def __init__(self, directory: Path) -> None:
        from dozervision.tracking.record import Recorder

        self._recorder = Recorder(directory)

    def write(self, arrived: Arrived, result: FrameResult) -> None:
        self._recorder.add(arrived.frame.image, arrived.frame.t_s)

    def close(self) -> None:
        self._recorder.close()


def _open_log(path: Path | None, stack: contextlib.ExitStack,
              profiler: _ProfileStage | None = None, meta: dict | None = None
              ) -> _LogOutput | None:
    if path is None:
        return None
    return stack.enter_context(contextlib.closing(_LogOutput(path, profiler, meta)))


def _log_meta(placement: BoardPlacement | None, frames: FrameSource) -> dict:
    """The pose log's metadata lines: the tracking camera's floor board ``placement`` and what
    a live camera's driver reports for the fixed settings."""
    from dozervision.tracking.poselog import placement_meta  # the log's own module

    settings = getattr(frames, "settings", None)
    return {"floor_placement": placement_meta(placement),
            "camera_settings": None if settings is None else settings.to_json()}


def _open_record(path: Path | None, stack: contextlib.ExitStack) -> _RecordOutput | None:
    if path is None:
        return None
    return stack.enter_context(contextlib.closing(_RecordOutput(path)))


def _open_link(port: str | None, log_path: Path | None, rig: RigConfig,
               stack: contextlib.ExitStack, warn: Callable[[str], None],
               profiler: _ProfileStage | None = None) -> _LinkOutput | None:
    """The serial link to PC1, started, if a port is given; ``log_path``: its JSON-lines log.
    A port that cannot be opened now is warned about (the link keeps trying)."""
    if port is None:
        return None
    from dozervision.link.serial_link import Link

    # the link's reader and writer threads wait for the GIL while the session runs Python
    # code; a 1 ms switch interval (default 5 ms) keeps the pose's way to the port short
    # (benchmarks/bench_link.py: p99 26 ms -> 1.5 ms with a busy caller)
    sys.setswitchinterval(0.001)
    # a port that is not there yet (PC1 off, adapter unplugged) is waited for in the
    # background: the tracker logs poses meanwhile
    link = Link.from_config(rig.serial, port=port, log=log_path, wait_for_port=True).start()
    out = stack.enter_context(contextlib.closing(_LinkOutput(link, profiler)))
    if not link.port_open:
        why = out.open_error() or (
            "no such device" if "://" not in port and not Path(port).exists()
            else "it cannot be opened now")
        warn(f"--serial {port}: {why}; tracking goes on, poses do not reach PC1, and the port "
             "is tried again in the background")
    return out


def _preview_opener(
    path: Path | None, fps: float, stack: contextlib.ExitStack,
    stage: _CandidateStage | None = None,
) -> Callable[[tuple[int, int]], Output | None]:
    """A function of the frame size (w, h) px that opens the preview at ``path`` (a video at
    ``fps`` Hz), or gives None if there is none to make."""

    def open_preview(size: tuple[int, int]) -> _PreviewOutput | None:
        if path is None:
            return None
        return stack.enter_context(contextlib.closing(_PreviewOutput(path, fps, size, stage)))

    return open_preview
