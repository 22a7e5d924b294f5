"""Recorded scans -> height maps, offline: the engine of ``dozervision reprocess``.

For every scan directory (:mod:`dozervision.laser.scandir`): the stripe of every frame is
extracted inside its search band, triangulated with the exact model (scan camera + laser
geometry), binned by world X, Y on the rig's task-space grid, the gaps between neighbouring
stripes bridged along the sweep (flagged filled; :func:`~dozervision.laser.heightmap.
bridge_scan_gaps`, rig ``heightmap.bridge_gaps``, none with ``measured_only``), and written
to ``OUT/<scan name>/`` (default: the scan directory itself). A reference-model calibration
as the laser file gives the heights by A.26/A.30 instead
(:func:`~dozervision.laser.reference_model.stripe_points`):

=================  ==========================================================================
file               contents
=================  ==========================================================================
heightmap.npz      height_mm, x_mm, y_mm, count, filled, cell_mm (:mod:`heightmap_files`)
heightmap.png      colour map of height, mm axes, scale bar; grey: unknown cells
mean_height.png    mean height of the known cells across Y, per X (thesis Fig. 5.1)
cloud.ply          every triangulated point, world mm, coloured by height (unless ``ply=False``)
reprocess.json     inputs, counts, coverage, time, frames without stripe, missing/extra frames
=================  ==========================================================================

Inputs: the camera from :attr:`ReprocessOptions.camera`, else the manifest's ``camera``
(relative to the scan directory); the laser file (:func:`~dozervision.laser.laser_files.
load_laser`) from :attr:`ReprocessOptions.laser`, else ``calib/laser.yaml`` (relative to the
working directory, :data:`~dozervision.laser.laser_files.DEFAULT_LASER_FILE`) when it exists;
the rig (default: packaged), which gives the grid and the stripe threshold, beam width and
orientation.

Parallel: frames are split into chunks (:func:`split_frames`) processed by ``jobs`` worker
processes (forked, so they start with everything imported), each returning a
:class:`~dozervision.laser.heightmap.PartialGrid` and its per-frame counts, merged exactly. The
chunks of every scan are queued at once, so while the main process writes one scan's files the
workers already extract the next.

A scan is skipped when its ``heightmap.npz`` is newer than its ``manifest.json`` and its
``reprocess.json`` records the same inputs (file contents of camera, laser and rig, estimator,
background; :func:`up_to_date`) unless ``force``.

:func:`reprocess_scans` runs it all and yields :data:`Event` s for the caller to show; it
prints nothing.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dozervision.errors import UserError
from dozervision.laser.laser_files import DEFAULT_LASER_FILE, ReferenceLaser, load_laser

if TYPE_CHECKING:  # imported when a scan is processed, not for the command's start-up
    from concurrent.futures import Future

    from dozervision.camera.model import CameraModel
    from dozervision.config import RigConfig
    from dozervision.laser.heightmap import GridSpec, HeightMap, PartialGrid
    from dozervision.laser.plane import LaserGeometry
    from dozervision.laser.scandir import Scan

__all__ = [
    "MEAN_HEIGHT_NAME",
    "REPORT_NAME",
    "ChunkResult",
    "Event",
    "FramesDone",
    "FramesQueued",
    "Notice",
    "ReprocessOptions",
    "ScanDone",
    "ScanExtracted",
    "process_chunk",
    "reprocess_scans",
    "split_frames",
    "up_to_date",
]

REPORT_NAME = "reprocess.json"
REPORT_VERSION = 1
HEIGHTMAP_NAME = "heightmap.npz"
HEIGHTMAP_PNG_NAME = "heightmap.png"
MEAN_HEIGHT_NAME = "mean_height.png"
CLOUD_NAME = "cloud.ply"
MIN_CHUNK_FRAMES = 8  # a chunk reloads the laser-off image and computes its bands: not fewer
CHUNK_FRAMES = 40


# --------------------------------------------------------------------------------------------
# Options and events


@dataclasses.dataclass(frozen=True)
class ReprocessOptions:
    """How to reprocess (the options of ``dozervision reprocess``).

    ``output``: write into ``output/<scan name>/`` (None: into each scan directory);
    ``camera``, ``laser``, ``rig``: files (None: the manifest's camera, ``calib/laser.yaml``,
    the packaged rig); ``jobs``: worker processes (1: this process alone); ``force``: redo
    scans already done; ``no_laser_off``: estimate each frame's background instead of
    subtracting the laser-off image; ``estimator``: stripe centre estimator (None: the rig's);
    ``measured_only``: no bridges between stripes; ``ply``: write ``cloud.ply``.
    """

    output: Path | None = None
    camera: Path | None = None
    laser: Path | None = None
    rig: Path | None = None
    jobs: int = 1
    force: bool = False
    no_laser_off: bool = False
    estimator: str | None = None
    measured_only: bool = False
    ply: bool = True


@dataclasses.dataclass(frozen=True)
class Notice:
    """A line to show: information, or a warning (``warning``: for the error stream)."""

    text: str
    warning: bool = False


@dataclasses.dataclass(frozen=True)
class FramesQueued:
    """The workers have started on ``total`` frames (a progress display may start now)."""

    total: int


@dataclasses.dataclass(frozen=True)
class FramesDone:
    """``count`` more frames are extracted and gridded."""

    count: int


@dataclasses.dataclass(frozen=True)
class ScanExtracted:
    """Every frame of the scan in ``directory`` is done; its files are being written."""

    directory: Path


@dataclasses.dataclass(frozen=True)
class ScanDone:
    """A scan's files are written: its summary ``line``, ``report`` (reprocess.json's
    contents) and output directory ``out``."""

    line: str
    report: dict
    out: Path


Event = Notice | FramesQueued | FramesDone | ScanExtracted | ScanDone


# --------------------------------------------------------------------------------------------
# Work items


@dataclasses.dataclass(frozen=True)
class Settings:
    """What every scan of a run shares: the rig, its grid, the laser (``laser``: a geometry or
    a :class:`ReferenceLaser`; ``geometry`` the planes that place the stripes), the stripe
    estimator and extraction keywords, the bridge length (stripe spacings, 0: none) and the
    inputs recorded in every report."""

    rig: RigConfig
    grid: GridSpec
    laser: LaserGeometry | ReferenceLaser
    geometry: LaserGeometry
    estimator: str
    extract_kw: dict
    bridge: float
    inputs: dict


@dataclasses.dataclass
class Job:
    """One scan to process: its inputs, output directory and chunk futures."""

    scan: Scan
    camera: CameraModel
    out: Path
    inputs: dict
    orientation: str
    chunks: list[list[int]] = dataclasses.field(default_factory=list)
    futures: list[Future] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ChunkResult:
    """What a worker returns for a chunk of a scan's frames (indices ``frames``)."""

    frames: list[int]
    partial: PartialGrid
    counts: np.ndarray
    points: np.ndarray | None  # float32 (N, 3), finite rows, only when a cloud is written


def process_chunk(scan: Scan, frames: list[int], camera: CameraModel,
                  laser: LaserGeometry | ReferenceLaser, grid: GridSpec, orientation: str,
                  estimator: str, extract_kw: dict, want_points: bool) -> ChunkResult:
    """Extract, triangulate and grid frames ``frames`` (indices into ``scan.frames``).

    ``laser``: a :class:`~dozervision.laser.plane.LaserGeometry` (the exact model) or a
    :class:`~dozervision.laser.laser_files.ReferenceLaser`.
    """
    from dozervision.laser.heightmap import accumulate

    sub = dataclasses.replace(scan, frames=tuple(scan.frames[i] for i in frames))
    if isinstance(laser, ReferenceLaser):
        pts, counts = reference_points(sub, camera, laser.model, orientation, estimator,
                                       extract_kw)
    else:
        from dozervision.laser.triangulation import extract_scan

        stripes = extract_scan(sub, camera, laser, estimator=estimator,
                               orientation=orientation, **extract_kw)
        pts, counts = stripes.triangulate(camera, laser), stripes.counts
    partial = accumulate(pts, grid)
    cloud = None
    if want_points:
        cloud = pts[np.all(np.isfinite(pts), axis=1)].astype(np.float32)
    return ChunkResult(list(frames), partial, counts, cloud)


def reference_points(scan: Scan, camera: CameraModel, model: Any, orientation: str,
                     estimator: str, extract_kw: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's stripe (whole lines searched: no planes bound the band) -> world points
    (N, 3) mm with the reference model; and the points per frame."""
    from dozervision.laser.reference_model import scan_floor_lines, stripe_points

    pts, counts = [], np.zeros(len(scan.frames), np.int64)
    for k, (s, line) in enumerate(scan_floor_lines(scan, orientation, estimator=estimator,
                                                   **extract_kw)):
        p = np.empty((0, 3)) if line is None else stripe_points(s, model, camera, line=line)
        pts.append(p)
        counts[k] = len(p)
    return (np.concatenate(pts) if pts else np.empty((0, 3))), counts


def split_frames(n: int, jobs: int) -> list[list[int]]:
    """Contiguous chunks of ``range(n)``: at least 2 per worker and at most CHUNK_FRAMES frames
    each (progress is reported by chunks), but not under MIN_CHUNK_FRAMES frames."""
    if n == 0:
        return []
    want = max(2 * jobs, -(-n // CHUNK_FRAMES))
    want = -(-want // jobs) * jobs  # a whole number of chunks per worker
    k = max(1, min(want, n // MIN_CHUNK_FRAMES))
    return [list(map(int, c)) for c in np.array_split(np.arange(n), k) if len(c)]


# --------------------------------------------------------------------------------------------
# Workers


class _Deferred:
    """A task of :class:`_Inline`, run in this process when its result is asked for."""

    def __init__(self, fn, args, kwargs) -> None:
        self._call = (fn, args, kwargs)

    def result(self):
        fn, args, kwargs = self._call
        return fn(*args, **kwargs)


class _Inline:
    """Runs each task in this process (``jobs`` 1: no worker start-up), when its result is
    asked for, so that progress is reported as the work is done."""

    def submit(self, fn, /, *args, **kwargs) -> _Deferred:
        return _Deferred(fn, args, kwargs)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        pass


def _single_thread() -> None:
    import cv2

    cv2.setNumThreads(1)  # the workers are the parallelism


def _executor(jobs: int):
    """``jobs`` worker processes, or this process alone when ``jobs`` is 1."""
    if jobs <= 1:
        return _Inline()
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    methods = multiprocessing.get_all_start_methods()
    # fork: the workers start with numpy, OpenCV and dozervision already imported. A child
    # forked while OpenCV's thread pool runs (any parallel cv2 call before, e.g. `demo`
    # running calibrate-laser in this process) hangs in its first cv2 call: stop the pool
    # first. This process only merges and draws afterwards; one thread is plenty.
    import cv2

    cv2.setNumThreads(1)
    ctx = multiprocessing.get_context("fork" if "fork" in methods else None)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx,
                               initializer=_single_thread)


# --------------------------------------------------------------------------------------------
# Inputs


def _digest(path: Path) -> str:
    import hashlib

    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return "unreadable"


def _laser_path(options: ReprocessOptions) -> Path:
    if options.laser is not None:
        return options.laser
    if DEFAULT_LASER_FILE.is_file():
        return DEFAULT_LASER_FILE
    raise UserError(f"no laser calibration: pass --laser FILE (written by `dozervision "
                    f"calibrate-laser`), or put it at {DEFAULT_LASER_FILE}")


def _camera_path(options: ReprocessOptions, scan: Scan) -> Path:
    if options.camera is not None:
        return options.camera
    if scan.camera_path is None:
        raise UserError(f"{scan.manifest_path}: the manifest names no camera file: pass "
                        "--camera FILE")
    if not scan.camera_path.is_file():
        raise UserError(f"{scan.manifest_path}: its camera file {scan.camera_path} is not "
                        "there: pass --camera FILE")
    return scan.camera_path


def resolve_settings(options: ReprocessOptions) -> Settings:
    """Load the rig and the laser file and fix what every scan of the run shares."""
    from dozervision.config import load_rig
    from dozervision.laser.heightmap import task_space_grid

    rig = load_rig(options.rig)
    grid = task_space_grid(rig)
    laser_path = _laser_path(options)
    laser = load_laser(laser_path, rig)
    estimator = options.estimator or rig.laser.stripe_estimator
    bridge = 0.0 if options.measured_only else rig.heightmap.bridge_gaps
    extract_kw = {"threshold_fraction": rig.laser.threshold_fraction,
                  "max_beam_width_px": rig.laser.max_beam_width_px}
    inputs = {
        "laser": {"path": str(laser_path.resolve()), "sha256": _digest(laser_path)},
        "rig": {"path": rig.source, "sha256": _digest(Path(rig.source))},
        "estimator": estimator,
        "background": "estimated" if options.no_laser_off else "laser_off",
        "model": "reference" if isinstance(laser, ReferenceLaser) else "exact",
        "bridge_gaps": bridge,
        "threshold_fraction": extract_kw["threshold_fraction"],
        "max_beam_width_px": extract_kw["max_beam_width_px"],
        "grid": dataclasses.asdict(grid), "ply": options.ply,
        "report_version": REPORT_VERSION,
    }
    geometry = laser.nominal if isinstance(laser, ReferenceLaser) else laser
    return Settings(rig, grid, laser, geometry, estimator, extract_kw, bridge, inputs)


def _checked_scan(scan: Scan, camera: CameraModel, cpath: Path) -> Scan:
    """``scan`` after checking it against its camera (image size, floor pose, frames); its
    image size is the camera's when the manifest gives none."""
    size = scan.image_size
    if size is not None and tuple(size) != tuple(camera.image_size):
        cw, ch = camera.image_size
        raise UserError(f"{cpath}: camera calibrated for {cw}x{ch} px, but the scan "
                        f"{scan.manifest_path} has {size[0]}x{size[1]} px images")
    if size is None:  # every image is then checked against the camera's size
        scan = dataclasses.replace(scan, image_size=tuple(camera.image_size))
    if not camera.has_floor_pose:
        raise UserError(f"{cpath}: the camera file has no floor pose: run "
                        "`dozervision calibrate-floor` first")
    if not scan.frames:
        raise UserError(f"{scan.manifest_path}: none of the {len(scan.missing)} listed "
                        "frame images is present")
    return scan


def _orientation(st: Settings, camera: CameraModel, scan: Scan) -> str:
    """The rig's stripe orientation, else the reference model's, else the geometry's."""
    from dozervision.laser.plane import stripe_orientation

    configured = st.rig.laser.stripe_orientation
    if configured in ("rows", "columns"):
        return configured
    if isinstance(st.laser, ReferenceLaser) and st.laser.model.orientation:
        return st.laser.model.orientation
    return stripe_orientation(st.geometry, camera, scan.microsteps)


def plan_jobs(scan_dirs: Sequence[Path], options: ReprocessOptions, st: Settings) -> list[Job]:
    """Read and check every scan directory and its camera: one :class:`Job` each (UserError
    for the first that cannot be processed, before any work starts)."""
    from dozervision.camera.files import load_camera
    from dozervision.laser.scandir import read_scan

    cameras: dict[Path, CameraModel] = {}
    jobs: list[Job] = []
    outs: dict[Path, Path] = {}
    for d in scan_dirs:
        scan = read_scan(d, allow_no_laser_off=options.no_laser_off)
        if options.no_laser_off:
            scan = dataclasses.replace(scan, laser_off=None)
        cpath = _camera_path(options, scan)
        key = cpath.resolve()
        if key not in cameras:
            cameras[key] = load_camera(cpath)
        camera = cameras[key]
        scan = _checked_scan(scan, camera, cpath)
        name = Path(os.path.abspath(d)).name
        out = (options.output / name) if options.output is not None else Path(d)
        if out.resolve() in outs:
            raise UserError(f"{d} and {outs[out.resolve()]} would both write into {out}: "
                            "scan directories need distinct names with -o")
        outs[out.resolve()] = Path(d)
        inputs = {"camera": {"path": str(key), "sha256": _digest(cpath)}, **st.inputs}
        jobs.append(Job(scan, camera, out, inputs, _orientation(st, camera, scan)))
    return jobs


def up_to_date(out: Path, manifest: Path, inputs: dict) -> bool:
    """Whether ``out`` holds a height map newer than ``manifest`` made from ``inputs``."""
    npz, rep = out / HEIGHTMAP_NAME, out / REPORT_NAME
    try:
        if npz.stat().st_mtime_ns <= manifest.stat().st_mtime_ns:
            return False
        old = json.loads(rep.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(old, dict) and old.get("inputs") == inputs


# --------------------------------------------------------------------------------------------
# One scan's outputs


def write_cloud(pts: np.ndarray, path: Path) -> int:
    """cloud.ply of the points, coloured by height; the number of points."""
    from dozervision.laser.heightmap_files import height_colours, write_ply_numpy

    pts = pts.astype(np.float64)
    # the numpy writer: the same binary PLY layout as open3d's, without its ~1 s import
    write_ply_numpy(pts, height_colours(pts[:, 2]), path)
    return int(len(pts))


def merge_chunks(scan: Scan, results: list[ChunkResult], geometry: LaserGeometry,
                 bridge: float) -> tuple[HeightMap, np.ndarray]:
    """One scan's height map from its chunks, the gaps between its stripes bridged
    (``bridge`` spacings, 0: none; ``geometry`` places the stripes), and its points per
    frame."""
    from dozervision.laser.heightmap import bridge_scan_gaps, merge

    counts = np.zeros(len(scan.frames), np.int64)
    for r in results:
        counts[r.frames] = r.counts
    hm = merge(r.partial for r in results).to_heightmap()
    return bridge_scan_gaps(hm, geometry, scan.microsteps, bridge), counts


def write_outputs(hm: HeightMap, pts: np.ndarray | None, out: Path, title: str) -> int | None:
    """Write the height map (as ``.heightmap.npz.part``: renamed into place by the caller once
    the report is written, so that an interrupted run is never taken for a finished one), its
    pictures and, if ``pts`` is given, the cloud. Returns the cloud's points (None: none)."""
    from concurrent.futures import ThreadPoolExecutor

    from dozervision.laser.heightmap_files import plot_mean_height_along_x, save_npz, save_png

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create output directory ({exc.strerror or exc})") \
            from None
    # written side by side: zlib, PNG encoding and most of numpy release the GIL
    with ThreadPoolExecutor(max_workers=2) as side:
        writing = [side.submit(save_npz, hm, out / f".{HEIGHTMAP_NAME}.part"),
                   side.submit(plot_mean_height_along_x, hm, out / MEAN_HEIGHT_NAME,
                               title=f"{title}: mean height of the known cells across Y, per X")]
        cloud = None if pts is None else side.submit(write_cloud, pts, out / CLOUD_NAME)
        save_png(hm, out / HEIGHTMAP_PNG_NAME, title=title)
        for fut in writing:
            fut.result()
        return None if cloud is None else cloud.result()


def scan_report(job: Job, hm: HeightMap, counts: np.ndarray, n_cloud: int | None,
                jobs: int, elapsed_s: float, phases_s: dict) -> dict:
    """reprocess.json's contents for one scan: ``n_cloud`` points in cloud.ply (None: not
    written), ``elapsed_s`` its time, ``phases_s`` the main process's phases (s)."""
    scan = job.scan
    n = len(scan.frames)
    return {
        "format": "dozervision-reprocess", "version": REPORT_VERSION,
        "scan": str(scan.directory), "scan_id": scan.scan_id, "manifest": str(scan.manifest_path),
        "complete": scan.complete,
        "inputs": job.inputs,
        "orientation": job.orientation,
        "frames_listed": n + len(scan.missing), "frames_processed": n,
        "points": int(counts.sum()), "points_gridded": hm.n_points,
        "points_outside_grid": hm.points_outside,
        "cloud_points": n_cloud,
        "cells": int(hm.count.size), "cells_measured": int(np.count_nonzero(hm.count)),
        "cells_filled": int(np.count_nonzero(hm.filled)),
        "coverage": hm.coverage, "known_fraction": hm.known_fraction,
        "height_range_mm": ([float(np.nanmin(hm.height_mm)), float(np.nanmax(hm.height_mm))]
                            if hm.n_points else None),
        "points_per_frame": {f.file: int(c) for f, c in zip(scan.frames, counts, strict=True)},
        "frames_without_stripe": [scan.frames[i].file for i in np.flatnonzero(counts == 0)],
        "frames_missing": [f.file for f in scan.missing],
        "frames_extra": [p.name for p in scan.extra],
        "background": ("estimated from each frame (--no-laser-off)" if scan.laser_off is None
                       else scan.laser_off.name),
        "time_s": round(elapsed_s, 3), "jobs": jobs,
        # wall time of the main process's phases (setup and import: the first scan only)
        "time_phases_s": {k: round(v, 3) for k, v in phases_s.items()},
        "outputs": [HEIGHTMAP_NAME, HEIGHTMAP_PNG_NAME, MEAN_HEIGHT_NAME]
        + ([CLOUD_NAME] if n_cloud is not None else []),
    }


def summary_line(scan: Scan, hm: HeightMap, report: dict, elapsed_s: float, out: Path) -> str:
    """The one line that says how a scan went: frames, points, coverage, time, notes."""
    notes = []
    if not scan.complete:
        notes.append("scan incomplete (manifest complete: false)")
    if report["frames_without_stripe"]:
        notes.append(f"{len(report['frames_without_stripe'])} frame(s) without stripe (gaps)")
    if scan.missing:
        notes.append(f"{len(scan.missing)} missing")
    if scan.extra:
        notes.append(f"{len(scan.extra)} extra ignored")
    if scan.laser_off is None:
        notes.append("background estimated")
    note = f" [{'; '.join(notes)}]" if notes else ""
    cover = (f"{100 * hm.known_fraction:.1f} % coverage ({100 * hm.coverage:.1f} % measured, "
             f"{100 * (hm.known_fraction - hm.coverage):.1f} % between stripes)"
             if hm.filled.any() else f"{100 * hm.coverage:.1f} % coverage (measured)")
    return (f"{scan.directory}: {report['frames_processed']} frames, {report['points']} points, "
            f"{cover}, {elapsed_s:.2f} s -> {out}{note}")


def finish_scan(job: Job, results: list[ChunkResult], st: Settings,
                options: ReprocessOptions, t0: float, phases: dict) -> ScanDone:
    """Merge one scan's chunks, write its files and report; ``t0``: when its time began
    (perf_counter s), ``phases``: the main process's times so far (s)."""
    t_written = time.perf_counter()
    scan, out = job.scan, job.out
    hm, counts = merge_chunks(scan, results, st.geometry, st.bridge)
    pts = np.concatenate([r.points for r in results]) if options.ply else None
    n_cloud = write_outputs(hm, pts, out, title=f"{scan.directory.name} ({scan.scan_id})")
    t_end = time.perf_counter()
    report = scan_report(job, hm, counts, n_cloud, options.jobs, t_end - t0,
                         {**phases, "writing_s": t_end - t_written})
    try:
        (out / REPORT_NAME).write_text(json.dumps(report, indent=1) + "\n")
        os.replace(out / f".{HEIGHTMAP_NAME}.part", out / HEIGHTMAP_NAME)
    except OSError as exc:
        raise UserError(f"{out / REPORT_NAME}: cannot write ({exc.strerror or exc})") from None
    return ScanDone(summary_line(scan, hm, report, t_end - t0, out), report, out)


# --------------------------------------------------------------------------------------------
# The run


def _run_jobs(todo: list[Job], st: Settings, options: ReprocessOptions, t_start: float
              ) -> Iterator[Event]:
    """Queue every chunk of every scan on the workers, then finish the scans in order."""
    phases = {"setup_s": time.perf_counter() - t_start}
    pool = _executor(options.jobs)
    try:
        for job in todo:
            job.chunks = split_frames(len(job.scan.frames), options.jobs)
            job.futures = [pool.submit(process_chunk, job.scan, c, job.camera, st.laser,
                                       st.grid, job.orientation, st.estimator, st.extract_kw,
                                       options.ply) for c in job.chunks]
        yield FramesQueued(sum(len(j.scan.frames) for j in todo))  # after the workers' fork
        t_prev = t_start
        for job in todo:
            results = []
            t_wait = time.perf_counter()
            for fut in job.futures:
                results.append(fut.result())
                yield FramesDone(len(results[-1].frames))
            yield ScanExtracted(job.scan.directory)
            phases["waiting_for_workers_s"] = time.perf_counter() - t_wait
            done = finish_scan(job, results, st, options, t_prev, phases)
            t_prev = time.perf_counter()
            phases = {}
            yield done
    except BaseException:  # an error, an interrupt, or the caller closing the events
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def reprocess_scans(scan_dirs: Sequence[str | os.PathLike], options: ReprocessOptions
                    ) -> Iterator[Event]:
    """Reprocess scan directories into height maps; the events say what happens.

    In order: a :class:`Notice` for every scan skipped as up to date (:func:`up_to_date`,
    unless ``options.force``), then, if any scan is left, a notice of an estimated background
    and a warning per scan with missing or unlisted frames; :class:`FramesQueued` once the
    workers run, :class:`FramesDone` per chunk, and per scan :class:`ScanExtracted` then
    :class:`ScanDone` once its files are written. Bad inputs are one-line :class:`UserError` s
    raised before any work starts (and a bad image when it is read). Close the iterator
    (``contextlib.closing``) to stop the workers early.
    """
    t_start = time.perf_counter()
    st = resolve_settings(options)
    jobs = plan_jobs([Path(d) for d in scan_dirs], options, st)
    todo = []
    for job in jobs:
        if not options.force and up_to_date(job.out, job.scan.manifest_path, job.inputs):
            yield Notice(f"{job.scan.directory}: up to date ({job.out / HEIGHTMAP_NAME}), "
                         "skipped (--force to redo)")
        else:
            todo.append(job)
    if not todo:
        return
    if options.no_laser_off:
        yield Notice("background: estimated from each frame (--no-laser-off); no laser-off "
                     "image used")
    for job in todo:
        if job.scan.problems():
            yield Notice(f"warning: {job.scan.problems()}", warning=True)
    yield from _run_jobs(todo, st, options, t_start)
