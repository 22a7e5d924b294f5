"""Recorded scans -> height maps, offline: the engine of ``dozervision reprocess``.

For every scan directory (:mod:`dozervision.laser.scandir`): the stripe of every frame is
extracted inside its search band, triangulated with the exact model (scan camera + laser
geometry), binned by world X, Y on the rig's grid, the gaps between neighbouring stripes
bridged along the sweep (flagged filled; :func:`~dozervision.laser.heightmap.
bridge_scan_gaps`, rig ``heightmap.bridge_gaps``, none with ``measured_only``; never across a
frame missing from the scan), and written to ``OUT/<scan name>/`` (default: the scan directory
itself). A reference-model calibration as the laser file gives the heights by A.26/A.30
instead (:func:`~dozervision.laser.reference_model.stripe_points`):

=================  ==========================================================================
file               contents
=================  ==========================================================================
heightmap.npz      height_mm, x_mm, y_mm, count, filled, cell_mm (:mod:`heightmap_files`)
heightmap.png      colour map of height, mm axes, scale bar; grey: unknown cells
mean_height.png    mean height of the known cells across Y, per X (thesis Fig. 5.1)
cloud.ply          every triangulated point, world mm, coloured by height (unless ``ply=False``);
                   written by open3d (:func:`dozervision.laser.cloud.stage_cloud`)
reprocess.json     inputs, counts, coverage, time, frames without stripe, missing/extra frames
=================  ==========================================================================

A scan's files are committed together or not at all (:class:`dozervision.outputs.OutputSet`,
``reprocess.json`` last, the old one removed first and the renames done with Ctrl-C held
back): an interrupted run or a full disk leaves the old files, and what an interrupted run
left (temporary files) is removed by the next. Each output directory is locked
(:data:`LOCK_NAME`, ``flock``) from the start of a run to the end of its scan: a second
``reprocess`` of the same scan is refused in one line. Every output is checked before any
work starts (:func:`dozervision.outputs.check_outputs`).

Inputs: the camera from :attr:`ReprocessOptions.camera`, else the manifest's ``camera``
(relative to the scan directory); the laser file (:func:`~dozervision.laser.laser_files.
load_laser`) from :attr:`ReprocessOptions.laser`, else ``calib/laser.yaml`` (relative to the
working directory, :data:`~dozervision.laser.laser_files.DEFAULT_LASER_FILE`) when it exists;
the rig (default: packaged), which gives the grid and the stripe threshold, beam width and
orientation.

Parallel: frames are split into chunks (:func:`split_frames`) processed by ``jobs`` worker
processes (forked, so they start with everything imported; they ignore Ctrl-C, which this
process handles by stopping them), each returning a
:class:`~dozervision.laser.heightmap.PartialGrid` and its per-frame counts, merged exactly. The
chunks of every scan are queued at once, so while the main process writes one scan's files the
workers already extract the next.

A scan is skipped when its ``reprocess.json`` records the same inputs (:func:`up_to_date`):
the contents of the manifest, camera, laser and rig files, the frame set (which frame images
exist, with their sizes and modification times), the estimator, background and the other
options, and every output it lists is there; unless ``force``.

:func:`reprocess_scans` runs it all and yields :data:`Event` s for the caller to show; it
prints nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dozervision.errors import UserError, os_reason
from dozervision.laser.laser_files import DEFAULT_LASER_FILE, ReferenceLaser, load_laser

if TYPE_CHECKING:  # imported when a scan is processed, not for the command's start-up
    from concurrent.futures import Future

    from dozervision.camera.model import CameraModel
    from dozervision.config import RigConfig
    from dozervision.laser.heightmap import GridSpec, HeightMap, PartialGrid, SparseGrid
    from dozervision.laser.plane import LaserGeometry
    from dozervision.laser.scandir import Scan
    from dozervision.outputs import OutputSet

__all__ = [
    "LOCK_NAME",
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
#: the lock file of an output directory (held with flock while a run works on its scan)
LOCK_NAME = ".reprocess.lock"
#: what runs before the OutputSet left (an interrupted write): removed by the next run
_OLD_PART = f".{HEIGHTMAP_NAME}.part"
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
    ``measured_only``: no bridges between stripes; ``ply``: write ``cloud.ply``;
    ``remove_outliers``: drop the points statistical outlier removal rejects
    (:func:`dozervision.laser.cloud.inlier_mask`, per chunk of frames) before gridding.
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
    remove_outliers: bool = False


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
    """One scan to process: its inputs, output directory, the lock on it (a file descriptor,
    None while not held) and its chunk futures."""

    scan: Scan
    camera: CameraModel
    out: Path
    inputs: dict
    orientation: str
    lock: int | None = None
    chunks: list[list[int]] = dataclasses.field(default_factory=list)
    futures: list[Future] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ChunkResult:
    """What a worker returns for a chunk of a scan's frames (indices ``frames``): the cells it
    measured (with the frames of each, as indices in the manifest's list; sparse, so that a
    fine grid costs the main process one grid, not one per chunk), points per frame, the
    points themselves when a cloud is written (outliers removed when they are) and how many
    points outlier removal dropped."""

    frames: list[int]
    partial: SparseGrid
    counts: np.ndarray
    points: np.ndarray | None  # float32 (N, 3), finite rows, only when a cloud is written
    outliers: int = 0


def process_chunk(scan: Scan, frames: list[int], camera: CameraModel,
                  laser: LaserGeometry | ReferenceLaser, grid: GridSpec, orientation: str,
                  estimator: str, extract_kw: dict, want_points: bool,
                  remove_outliers: bool = False) -> ChunkResult:
    """Extract, triangulate and grid frames ``frames`` (indices into ``scan.frames``).

    ``laser``: a :class:`~dozervision.laser.plane.LaserGeometry` (the exact model) or a
    :class:`~dozervision.laser.laser_files.ReferenceLaser`. The partial grid keeps which
    frames (:attr:`~dozervision.laser.scandir.ScanFrame.index`, the manifest's order) measured
    each cell, so that no bridge is made across a missing frame. ``remove_outliers``: the
    chunk's points go through :func:`dozervision.laser.cloud.inlier_mask` first (the points
    per frame still count every triangulated point).
    """
    from dozervision.laser.heightmap import accumulate

    sub = dataclasses.replace(scan, frames=tuple(scan.frames[i] for i in frames))
    listed = np.array([f.index for f in sub.frames], dtype=np.int64)
    if isinstance(laser, ReferenceLaser):
        pts, counts = reference_points(sub, camera, laser.model, orientation, estimator,
                                       extract_kw)
        point_frames = np.repeat(listed, counts)
    else:
        from dozervision.laser.triangulation import extract_scan

        stripes = extract_scan(sub, camera, laser, estimator=estimator,
                               orientation=orientation, **extract_kw)
        pts, counts = stripes.triangulate(camera, laser), stripes.counts
        point_frames = listed[stripes.frame]
    dropped = 0
    if remove_outliers:
        from dozervision.laser.cloud import inlier_mask

        finite = np.all(np.isfinite(pts), axis=1)
        pts, point_frames = pts[finite], point_frames[finite]
        keep = inlier_mask(pts)
        dropped = int(len(pts) - keep.sum())
        pts, point_frames = pts[keep], point_frames[keep]
    partial = accumulate(pts, grid, point_frames).sparse()
    cloud = None
    if want_points:
        cloud = pts[np.all(np.isfinite(pts), axis=1)].astype(np.float32)
    return ChunkResult(list(frames), partial, counts, cloud, dropped)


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


def _worker_start(lock_fds: tuple[int, ...] = ()) -> None:
    """A worker's start: one OpenCV thread (the workers are the parallelism), Ctrl-C left to
    the main process, which stops the workers (a worker interrupted mid-task would print its
    traceback and break the pool), and the output directories' locks closed (a forked worker
    would otherwise hold them until it ends)."""
    import cv2

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for fd in lock_fds:
        with contextlib.suppress(OSError):
            os.close(fd)
    cv2.setNumThreads(1)


def _stop(pool) -> None:
    """Stop a pool's work now: queued tasks cancelled, running workers terminated, and the
    pool's manager thread waited for (it ends once its workers are gone). Left running, it
    races the interpreter's exit on Python 3.11: its wake-up pipe closed under the exit
    handler that writes to it, an "Exception ignored ... Bad file descriptor" traceback after
    our one-line error."""
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            proc.terminate()
    with contextlib.suppress(Exception):
        pool.shutdown(wait=True)


def _executor(jobs: int, lock_fds: tuple[int, ...] = ()):
    """``jobs`` worker processes (which close ``lock_fds``), or this process alone when
    ``jobs`` is 1."""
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
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_start,
                               initargs=(lock_fds,))


# --------------------------------------------------------------------------------------------
# Inputs


def _digest(path: Path) -> str:
    import hashlib

    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return "unreadable"


def frame_set(scan: Scan) -> dict:
    """What the up-to-date check knows of a scan's images: how many frames are present, the
    names of the missing ones, and a digest of every present image's name, size and
    modification time (the laser-off image's too): a restored, added or replaced frame
    changes it."""
    import hashlib

    h = hashlib.sha256()
    files = [(f.file, f.path) for f in scan.frames]
    if scan.laser_off is not None:
        files.append((scan.laser_off.name, scan.laser_off))
    for name, path in files:
        try:
            st = path.stat()
            h.update(f"{name} {st.st_size} {st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{name} unreadable\n".encode())
    return {"present": len(scan.frames), "missing": [f.file for f in scan.missing],
            "sha256": h.hexdigest()[:16]}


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
        "remove_outliers": options.remove_outliers,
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


def plan_jobs(scan_dirs: Sequence[Path], options: ReprocessOptions, st: Settings,
              outputs: Sequence[Path] | None = None) -> list[Job]:
    """Read and check every scan directory and its camera: one :class:`Job` each (UserError
    for the first that cannot be processed, before any work starts). ``outputs``: each scan's
    output directory (default: from ``options.output``)."""
    from dozervision.camera.files import load_camera
    from dozervision.laser.scandir import read_scan

    cameras: dict[Path, CameraModel] = {}
    jobs: list[Job] = []
    outs: dict[Path, Path] = {}
    for i, d in enumerate(scan_dirs):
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
        out = (Path(outputs[i]) if outputs is not None
               else (options.output / name) if options.output is not None else Path(d))
        if out.resolve() in outs:
            raise UserError(f"{d} and {outs[out.resolve()]} would both write into {out}: "
                            "scan directories need distinct names with -o")
        outs[out.resolve()] = Path(d)
        inputs = {"camera": {"path": str(key), "sha256": _digest(cpath)},
                  "manifest": {"path": str(scan.manifest_path.resolve()),
                               "sha256": _digest(scan.manifest_path)},
                  "frames": frame_set(scan), **st.inputs}
        jobs.append(Job(scan, camera, out, inputs, _orientation(st, camera, scan)))
    return jobs


def up_to_date(out: Path, inputs: dict) -> bool:
    """Whether ``out`` holds a scan's outputs made from ``inputs``: its ``reprocess.json``
    records them, and every output that report lists is there."""
    try:
        old = json.loads((out / REPORT_NAME).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(old, dict) or old.get("inputs") != inputs:
        return False
    outputs = old.get("outputs")
    return isinstance(outputs, list) and all(
        isinstance(n, str) and (out / n).is_file() for n in outputs)


def _outputs(ply: bool) -> list[str]:
    """A scan's output files, the report (the one committed last) at the end."""
    return [HEIGHTMAP_NAME, HEIGHTMAP_PNG_NAME, MEAN_HEIGHT_NAME] + ([CLOUD_NAME] if ply else []) \
        + [REPORT_NAME]


def _job_inputs(job: Job) -> list[Path]:
    """Every file a job reads (no output may be one of them)."""
    scan = job.scan
    files = [scan.manifest_path, Path(job.inputs["camera"]["path"]),
             Path(job.inputs["laser"]["path"]), Path(job.inputs["rig"]["path"])]
    if scan.laser_off is not None:
        files.append(scan.laser_off)
    return files + [f.path for f in scan.frames]


# --------------------------------------------------------------------------------------------
# Output directories: create, lock, clean


def prepare_output(job: Job) -> None:
    """Create the job's output directory, take its lock (:data:`LOCK_NAME`) and remove what an
    interrupted run left there. A directory that cannot be written is left unlocked (no run
    can write it; :func:`dozervision.outputs.check_outputs` refuses it if there is work to
    do); one another run holds is a one-line UserError."""
    import fcntl

    from dozervision.outputs import remove_stale_temporaries

    out = job.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output directory ({os_reason(exc)})") \
            from None
    writable = True
    try:
        fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        try:  # another user's lock file: it locks read-only too (without our pid in it)
            fd = os.open(out / LOCK_NAME, os.O_RDONLY)
            writable = False
        except OSError:
            return  # no lock file and none can be made: nobody can be writing here either
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.read(fd, 32).decode("ascii", "replace").strip()
        os.close(fd)
        who = f" (process {holder})" if holder.isdigit() else ""
        raise UserError(f"{job.scan.directory}: the scan is being processed by another "
                        f"`dozervision reprocess`{who} writing into {out}; wait for it to end") \
            from None
    if writable:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    job.lock = fd
    remove_stale_temporaries(out)
    with contextlib.suppress(OSError):  # also on a read-only directory, where nothing is left
        (out / _OLD_PART).unlink(missing_ok=True)


def release(job: Job) -> None:
    """Release the job's lock (if held)."""
    if job.lock is not None:
        os.close(job.lock)  # closing the descriptor releases the flock
        job.lock = None


# --------------------------------------------------------------------------------------------
# One scan's outputs


def scan_map(scan: Scan, partial: PartialGrid, geometry: LaserGeometry, bridge: float
             ) -> HeightMap:
    """One scan's height map from its merged partial grid, the gaps between its stripes
    bridged (``bridge`` spacings, 0: none; ``geometry`` places the stripes), never across a
    frame the manifest lists but whose image is missing (those gaps stay unknown)."""
    from dozervision.laser.heightmap import bridge_scan_gaps

    listed = scan.listed
    gone = {f.index for f in scan.missing}
    missing = np.array([f.index in gone for f in listed], dtype=bool)
    ms = np.array([f.microstep for f in listed], dtype=np.int64)
    return bridge_scan_gaps(partial.to_heightmap(), geometry, ms, bridge,
                            frames=partial.frames(), missing=missing)


def _file_contents(hm: HeightMap, title: str, camera: str | None = None) -> dict[str, bytes]:
    """Every output but the report and the cloud, encoded side by side (zlib, PNG encoding
    and most of numpy release the GIL): {file name: contents}. ``camera``: the scan camera's
    file, whose floor-board placement the height map carries (one world frame)."""
    from concurrent.futures import ThreadPoolExecutor

    from dozervision.camera.files import read_placement
    from dozervision.laser import heightmap_files as hf

    placement = read_placement(camera) if camera else None
    with ThreadPoolExecutor(max_workers=2) as side:
        jobs = {HEIGHTMAP_NAME: side.submit(hf.npz_bytes, hm, placement),
                MEAN_HEIGHT_NAME: side.submit(
                    hf.mean_height_png, hm,
                    title=f"{title}: mean height of the known cells across Y, per X")}
        png = hf.height_map_png(hm, title=title)
        out = {name: fut.result() for name, fut in jobs.items()}
    return {HEIGHTMAP_NAME: out[HEIGHTMAP_NAME], HEIGHTMAP_PNG_NAME: png,
            MEAN_HEIGHT_NAME: out[MEAN_HEIGHT_NAME]}


def commit_outputs(files: OutputSet, out: Path, written: Sequence[str]) -> None:
    """Put a scan's staged files in place together: the old report removed first (so that
    nothing is taken as up to date if this is cut short), the others renamed, the report last;
    a cloud of an older run that this one did not write is removed (it would belong to other
    inputs). Ctrl-C is held back meanwhile."""
    from dozervision.outputs import interrupts_held

    with interrupts_held():
        try:
            (out / REPORT_NAME).unlink(missing_ok=True)
            if CLOUD_NAME not in written:
                (out / CLOUD_NAME).unlink(missing_ok=True)
        except OSError as exc:
            raise UserError(f"{out / REPORT_NAME}: cannot replace ({os_reason(exc)})") \
                from None
        files.commit()


def scan_report(job: Job, hm: HeightMap, counts: np.ndarray, n_cloud: int | None,
                scanned: np.ndarray, jobs: int, elapsed_s: float, phases_s: dict,
                outliers: int | None = None) -> dict:
    """reprocess.json's contents for one scan: ``n_cloud`` points in cloud.ply (None: not
    written), ``outliers`` the points outlier removal dropped (None: not done), ``scanned``
    the cells of the scanned area
    (:func:`~dozervision.laser.heightmap.scanned_area`), ``elapsed_s`` its time, ``phases_s``
    the main process's phases (s)."""
    scan = job.scan
    n = len(scan.frames)
    n_scanned = int(scanned.sum())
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
        "outliers_removed": outliers,
        "cells": int(hm.count.size), "cells_measured": int(np.count_nonzero(hm.count)),
        "cells_filled": int(np.count_nonzero(hm.filled)),
        "coverage": hm.coverage, "known_fraction": hm.known_fraction,
        "scanned_cells": n_scanned,
        "scanned_coverage": (float((hm.measured & scanned).sum()) / n_scanned
                             if n_scanned else 0.0),
        "scanned_known_fraction": (float((hm.known & scanned).sum()) / n_scanned
                                   if n_scanned else 0.0),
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
        "outputs": _outputs(n_cloud is not None)[:-1],
    }


def summary_line(scan: Scan, hm: HeightMap, report: dict, elapsed_s: float, out: Path) -> str:
    """The one line that says how a scan went: frames, points, coverage of the scanned area
    and of the grid, time, notes (missing frames by name)."""
    from dozervision.laser.scandir import name_list

    notes = []
    if not scan.complete:
        notes.append("scan incomplete (manifest complete: false)")
    if report["frames_without_stripe"]:
        notes.append(f"{len(report['frames_without_stripe'])} frame(s) without stripe (gaps)")
    if scan.missing:
        notes.append(f"{len(scan.missing)} missing, left as unknown gaps: "
                     + name_list([f.file for f in scan.missing], limit=4))
    if scan.extra:
        notes.append(f"{len(scan.extra)} extra ignored")
    if scan.laser_off is None:
        notes.append("background estimated")
    if report.get("outliers_removed") is not None:
        notes.append(f"{report['outliers_removed']} outlier points removed")
    note = f" [{'; '.join(notes)}]" if notes else ""
    known, measured = report["scanned_known_fraction"], report["scanned_coverage"]
    cover = (f"{100 * known:.1f} % of the scanned area known ({100 * measured:.1f} % measured, "
             f"{100 * (known - measured):.1f} % between stripes), "
             f"{100 * hm.known_fraction:.1f} % of the grid"
             if hm.filled.any() else
             f"{100 * measured:.1f} % of the scanned area measured, "
             f"{100 * hm.coverage:.1f} % of the grid")
    return (f"{scan.directory}: {report['frames_processed']} frames, {report['points']} points, "
            f"{cover}, {elapsed_s:.2f} s -> {out}{note}")


def finish_scan(job: Job, partial: PartialGrid, counts: np.ndarray, pts: np.ndarray | None,
                st: Settings, options: ReprocessOptions, t0: float, phases: dict,
                outliers: int = 0) -> ScanDone:
    """Grid one scan's merged chunks into its map, write its files together and its report;
    ``t0``: when its time began (perf_counter s), ``phases``: the main process's times so far
    (s); ``outliers``: points outlier removal dropped."""
    from dozervision.laser.heightmap import scanned_area
    from dozervision.outputs import OutputSet

    t_written = time.perf_counter()
    scan, out = job.scan, job.out
    hm = scan_map(scan, partial, st.geometry, st.bridge)
    contents = _file_contents(hm, title=f"{scan.directory.name} ({scan.scan_id})",
                              camera=job.inputs["camera"]["path"])
    scanned = scanned_area(hm.grid, job.camera, st.geometry,
                           np.array([f.microstep for f in scan.listed]))
    with OutputSet(out, last=REPORT_NAME) as files:
        for name, data in contents.items():
            files.write_bytes(name, data)
        if pts is not None:
            from dozervision.laser.cloud import stage_cloud
            from dozervision.laser.heightmap_files import height_colours

            p = pts.astype(np.float64)
            stage_cloud(files, CLOUD_NAME, p, height_colours(p[:, 2]))
        t_end = time.perf_counter()
        n_cloud = None if pts is None else int(len(pts))
        report = scan_report(job, hm, counts, n_cloud, scanned, options.jobs, t_end - t0,
                             {**phases, "writing_s": t_end - t_written},
                             outliers if options.remove_outliers else None)
        files.write_text(REPORT_NAME, json.dumps(report, indent=1) + "\n")
        commit_outputs(files, out, [*contents, *([CLOUD_NAME] if pts is not None else [])])
    return ScanDone(summary_line(scan, hm, report, t_end - t0, out), report, out)


# --------------------------------------------------------------------------------------------
# The run


def _gather(job: Job
            ) -> Iterator[FramesDone | tuple[PartialGrid, np.ndarray, np.ndarray | None, int]]:
    """A job's chunk results as they come, merged into one partial grid (not kept apart: a
    fine grid is big): a :class:`FramesDone` per chunk, then (partial, counts, points,
    outliers removed)."""
    from dozervision.laser.heightmap import PartialGrid

    merged = None
    counts = np.zeros(len(job.scan.frames), np.int64)
    clouds = []
    outliers = 0
    for k, fut in enumerate(job.futures):
        r = fut.result()
        job.futures[k] = None  # the result goes with its future
        if merged is None:
            merged = PartialGrid.empty(r.partial.grid, r.partial.frame_first is not None)
        merged.add_sparse(r.partial)
        counts[r.frames] = r.counts
        outliers += r.outliers
        if r.points is not None:
            clouds.append(r.points)
        yield FramesDone(len(r.frames))
    yield merged, counts, (np.concatenate(clouds) if clouds else None), outliers


def _preload_open3d() -> None:
    """Import open3d (about a second) in a background thread while the workers extract, so
    that writing the first cloud does not wait for it. Only after the workers are forked: a
    fork while another thread imports could leave the child with the import lock held."""
    import threading

    def load() -> None:
        with contextlib.suppress(Exception):  # stage_cloud's own import reports a failure
            import open3d  # noqa: F401

    threading.Thread(target=load, name="import-open3d", daemon=True).start()


def _run_jobs(todo: list[Job], st: Settings, options: ReprocessOptions, t_start: float
              ) -> Iterator[Event]:
    """Queue every chunk of every scan on the workers, then finish the scans in order; each
    scan's lock is released once its files are written."""
    phases = {"setup_s": time.perf_counter() - t_start}
    pool = _executor(options.jobs, tuple(j.lock for j in todo if j.lock is not None))
    try:
        for job in todo:
            job.chunks = split_frames(len(job.scan.frames), options.jobs)
            job.futures = [pool.submit(process_chunk, job.scan, c, job.camera, st.laser,
                                       st.grid, job.orientation, st.estimator, st.extract_kw,
                                       options.ply, options.remove_outliers)
                           for c in job.chunks]
        if options.ply and options.jobs > 1:
            _preload_open3d()
        yield FramesQueued(sum(len(j.scan.frames) for j in todo))  # after the workers' fork
        t_prev = t_start
        for job in todo:
            t_wait = time.perf_counter()
            for item in _gather(job):
                if isinstance(item, FramesDone):
                    yield item
                else:
                    partial, counts, pts, outliers = item
            yield ScanExtracted(job.scan.directory)
            phases["waiting_for_workers_s"] = time.perf_counter() - t_wait
            done = finish_scan(job, partial, counts, pts if options.ply else None, st, options,
                               t_prev, phases, outliers)
            release(job)
            t_prev = time.perf_counter()
            phases = {}
            yield done
    except BaseException:  # an error, an interrupt, or the caller closing the events
        _stop(pool)
        raise
    pool.shutdown()


def _prepare(jobs: list[Job], options: ReprocessOptions) -> Iterator[Notice | Job]:
    """Lock every job's output directory; a :class:`Notice` for each scan up to date (its
    lock released at once), else the job, after checking its outputs."""
    from dozervision.outputs import check_outputs

    for job in jobs:
        prepare_output(job)
        if not options.force and up_to_date(job.out, job.inputs):
            release(job)
            yield Notice(f"{job.scan.directory}: up to date ({job.out / HEIGHTMAP_NAME}), "
                         "skipped (--force to redo)")
            continue
        check_outputs([job.out / n for n in _outputs(options.ply)], _job_inputs(job))
        yield job


def reprocess_scans(scan_dirs: Sequence[str | os.PathLike], options: ReprocessOptions,
                    outputs: Sequence[str | os.PathLike] | None = None) -> Iterator[Event]:
    """Reprocess scan directories into height maps; the events say what happens. ``outputs``:
    the output directory of each scan, in order (default: ``options.output``/<scan name>, or
    the scan directory; a pass directory's scans go to the pass's or its copy's).

    In order: a :class:`Notice` for every scan skipped as up to date (:func:`up_to_date`,
    unless ``options.force``), then, if any scan is left, a notice of an estimated background
    and a warning per scan with missing or unlisted frames; :class:`FramesQueued` once the
    workers run, :class:`FramesDone` per chunk, and per scan :class:`ScanExtracted` then
    :class:`ScanDone` once its files are written. Bad inputs, an output that cannot be written
    and a scan another run is processing are one-line :class:`UserError` s raised before any
    work starts (and a bad image when it is read). Close the iterator
    (``contextlib.closing``) to stop the workers early; an interrupted scan leaves its old
    files as they were.
    """
    t_start = time.perf_counter()
    st = resolve_settings(options)
    if outputs is not None and len(outputs) != len(scan_dirs):
        raise ValueError("one output directory per scan directory")
    jobs = plan_jobs([Path(d) for d in scan_dirs], options, st,
                     None if outputs is None else [Path(o) for o in outputs])
    try:
        todo = []
        for item in _prepare(jobs, options):
            if isinstance(item, Notice):
                yield item
            else:
                todo.append(item)
        if not todo:
            return
        if options.no_laser_off:
            yield Notice("background: estimated from each frame (--no-laser-off); no laser-off "
                         "image used")
        for job in todo:
            if job.scan.problems():
                yield Notice(f"warning: {job.scan.problems()}", warning=True)
        yield from _run_jobs(todo, st, options, t_start)
    finally:
        for job in jobs:
            release(job)
