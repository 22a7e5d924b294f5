"""``dozervision reprocess SCAN_DIR...``: height maps of recorded scans, offline.

For every scan directory (:mod:`dozervision.laser.scandir`): the stripe of every frame is extracted
inside its search band, triangulated with the exact model (scan camera + laser geometry),
binned by world X, Y on the rig's task-space grid, the gaps between neighbouring stripes bridged
along the sweep (flagged filled; :func:`~dozervision.laser.heightmap.bridge_scan_gaps`, rig
``heightmap.bridge_gaps``, off with ``--measured-only``), and written to ``OUT/<scan name>/``
(default: the scan directory itself). A reference-model calibration as ``--laser`` gives the
heights by A.26/A.30 instead (:func:`~dozervision.laser.reference_model.stripe_points`):

=================  ==========================================================================
file               contents
=================  ==========================================================================
heightmap.npz      height_mm, x_mm, y_mm, count, filled, cell_mm (:mod:`heightmap_io`)
heightmap.png      colour map of height, mm axes, scale bar; grey: unknown cells
profile.png        mean height of the known cells across Y, per X (thesis Fig. 5.1)
cloud.ply          every triangulated point, world mm, coloured by height (not with --no-ply)
reprocess.json     inputs, counts, coverage, time, frames without stripe, missing/extra frames
=================  ==========================================================================

Inputs: the camera from ``--camera``, else the manifest's ``camera`` (relative to the scan
directory); the laser geometry from ``--laser``, else ``calib/laser.yaml`` (relative to the
working directory) when it exists; the rig from ``--rig`` (default: packaged), which gives the
grid and the stripe threshold, beam width and orientation.

Parallel: frames are split into chunks processed by ``--jobs`` worker processes (forked, so
they start with everything imported), each returning a
:class:`~dozervision.laser.heightmap.PartialGrid`
and its per-frame counts, merged exactly. The chunks of every scan are queued at once, so while
the main process writes one scan's files the workers already extract the next.

A scan is skipped when its ``heightmap.npz`` is newer than its ``manifest.json`` and its
``reprocess.json`` records the same inputs (file contents of camera, laser and rig, estimator,
background); ``--force`` redoes it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dozervision.commands.argtypes import number
from dozervision.errors import UserError

if TYPE_CHECKING:  # imported when the command runs, not for every command's start-up
    from concurrent.futures import Future

DEFAULT_LASER = Path("calib/laser.yaml")
REPORT_NAME = "reprocess.json"
REPORT_VERSION = 1
PROGRESS_MIN_FRAMES = 10
MIN_CHUNK_FRAMES = 8  # a chunk reloads the laser-off image and computes its bands: not fewer
CHUNK_FRAMES = 40


def _default_jobs() -> int:
    return max(1, os.cpu_count() or 2)


_positive_int = number("a whole number", integer=True, low=1)


#: the stripe estimators (dozervision.laser.stripe.ESTIMATORS, not imported: it loads OpenCV)
ESTIMATOR_NAMES = ("centroid", "mean", "gauss3", "steger")
DEFAULT_ESTIMATOR = "centroid"


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reprocess", help="height maps of recorded scan directories (offline)",
        description="Extract, triangulate and grid every frame of each scan directory: "
                    "heightmap.npz, heightmap.png, profile.png, cloud.ply and reprocess.json "
                    "in OUT/<scan name>/ (default: the scan directory). Scans already "
                    "processed with the same inputs are skipped unless --force.",
    )
    p.add_argument("scans", nargs="+", type=Path, metavar="SCAN_DIR", help="scan directories")
    p.add_argument("-o", "--output", type=Path, default=None, metavar="OUT",
                   help="write into OUT/<scan name>/ (default: into each scan directory)")
    p.add_argument("--camera", type=Path, default=None, metavar="FILE",
                   help="scan camera file with a floor pose (default: the manifest's camera, "
                        "relative to the scan directory)")
    p.add_argument("--laser", type=Path, default=None, metavar="FILE",
                   help=f"laser geometry from `dozervision calibrate-laser` (default: "
                        f"{DEFAULT_LASER} if it exists)")
    p.add_argument("--rig", type=Path, default=None, metavar="FILE",
                   help="rig configuration: grid, stripe threshold (default: packaged)")
    p.add_argument("--jobs", type=_positive_int, default=_default_jobs(), metavar="N",
                   help=f"worker processes over frames and scans (default: the CPU count, "
                        f"{_default_jobs()} here)")
    p.add_argument("--force", action="store_true", help="reprocess scans already done")
    p.add_argument("--no-laser-off", action="store_true",
                   help="estimate the background of each frame instead of subtracting the "
                        "laser-off image (for scans without one)")
    p.add_argument("--estimator", choices=ESTIMATOR_NAMES, default=None,
                   help="stripe centre estimator (default: the rig's "
                        f"laser.stripe_estimator, {DEFAULT_ESTIMATOR} in the packaged rig)")
    p.add_argument("--measured-only", action="store_true",
                   help="keep only measured cells: do not interpolate (flagged filled) across "
                        "the gaps between neighbouring stripes (rig heightmap.bridge_gaps)")
    p.add_argument("--no-ply", action="store_true", help="do not write cloud.ply")
    p.add_argument("--quiet", action="store_true", help="no progress bar, summary lines only")
    p.set_defaults(func=run)


# --------------------------------------------------------------------------------------------
# Work items


@dataclasses.dataclass
class Job:
    """One scan to process: its inputs, output directory and chunk futures."""

    scan: Any  # dozervision.laser.scandir.Scan
    camera: Any  # CameraModel
    camera_path: Path
    out: Path
    inputs: dict
    orientation: str
    chunks: list[list[int]] = dataclasses.field(default_factory=list)
    futures: list[Future] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ChunkResult:
    frames: list[int]
    partial: Any  # PartialGrid
    counts: np.ndarray
    points: np.ndarray | None  # float32 (N, 3), finite rows, only when a cloud is written


def process_chunk(scan, frames: list[int], camera, laser, grid, orientation: str,
                  estimator: str, extract_kw: dict, want_points: bool) -> ChunkResult:
    """Extract, triangulate and grid frames ``frames`` (indices into ``scan.frames``).

    ``laser``: a :class:`~dozervision.laser.plane.LaserGeometry` (the exact model) or a
    :class:`~dozervision.laser.reference_model.ReferenceModel`.
    """
    from dozervision.laser.heightmap import accumulate

    sub = dataclasses.replace(scan, frames=tuple(scan.frames[i] for i in frames))
    if isinstance(laser, ReferenceLaser):
        pts, counts = _reference_points(sub, camera, laser.model, orientation, estimator,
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


@dataclasses.dataclass(frozen=True)
class ReferenceLaser:
    """A reference-model calibration (A.24-A.30) and the rig's nominal geometry, which only
    orients the stripe and sizes the bridges between stripes (the model has no planes)."""

    model: Any  # dozervision.laser.reference_model.ReferenceModel
    nominal: Any  # LaserGeometry


def _reference_points(scan, camera, model, orientation: str, estimator: str,
                      extract_kw: dict) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's stripe (whole lines searched: no planes bound the band) -> world points
    with the reference model; and the points per frame."""
    from dozervision.laser.reference_model import stripe_points
    from dozervision.laser.stripe import extract_stripe

    off = scan.load_laser_off()
    pts, counts = [], np.zeros(len(scan.frames), np.int64)
    for k, fr in enumerate(scan.frames):
        s = extract_stripe(scan.load_frame(fr), off, orientation=orientation,
                           estimator=estimator, **extract_kw)
        p = stripe_points(s, model, camera)
        pts.append(p)
        counts[k] = len(p)
    return (np.concatenate(pts) if pts else np.empty((0, 3))), counts


class _Deferred:
    """A task of :class:`_Inline`, run in this process when its result is asked for."""

    def __init__(self, fn, args, kwargs) -> None:
        self._call = (fn, args, kwargs)

    def result(self):
        fn, args, kwargs = self._call
        return fn(*args, **kwargs)


class _Inline:
    """Runs each task in this process (``--jobs 1``: no worker start-up), when its result is
    asked for, so that a progress bar moves as the work is done."""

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


def split_frames(n: int, jobs: int) -> list[list[int]]:
    """Contiguous chunks of ``range(n)``: at least 2 per worker and at most CHUNK_FRAMES frames
    each (the progress bar moves by chunks), but not under MIN_CHUNK_FRAMES frames."""
    if n == 0:
        return []
    want = max(2 * jobs, -(-n // CHUNK_FRAMES))
    want = -(-want // jobs) * jobs  # a whole number of chunks per worker
    k = max(1, min(want, n // MIN_CHUNK_FRAMES))
    return [list(map(int, c)) for c in np.array_split(np.arange(n), k) if len(c)]


# --------------------------------------------------------------------------------------------
# Inputs


def _digest(path: Path) -> str:
    import hashlib

    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError:
        return "unreadable"


#: the exact-model calibration file read here directly (laser_calibration.CALIBRATION_FORMAT)
EXACT_FORMAT, EXACT_VERSION = "dozervision-laser-exact", 1


#: the reference model's calibration file (reference_model.JSON_FORMAT)
REFERENCE_FORMAT = "dozervision-reference-model"


def _load_laser(path: Path, rig=None):
    """The laser geometry of ``path``, as :func:`~dozervision.laser.calibration.load_laser_geometry`
    reads it, or a :class:`ReferenceLaser` for a reference-model file (``calibrate-laser
    --model reference``). A bare geometry or a version-1 exact-model file is read here, without
    importing that module (its scipy import costs about 0.5 s); anything else, errors
    included, is left to it."""
    from dozervision.laser.plane import LaserGeometry

    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        doc = None  # load_laser_geometry reports it
    if isinstance(doc, dict) and doc.get("format") == REFERENCE_FORMAT:
        from dozervision.laser.reference_model import ReferenceModel

        try:
            model = ReferenceModel.from_json(doc, str(path))
        except ValueError as exc:  # the message names the file
            raise UserError(str(exc)) from None
        return ReferenceLaser(model, LaserGeometry.from_rig(rig))
    if isinstance(doc, dict) and "format" not in doc:
        return LaserGeometry.from_json(doc, str(path))
    if (isinstance(doc, dict) and doc.get("format") == EXACT_FORMAT
            and doc.get("version") == EXACT_VERSION and isinstance(doc.get("geometry"), dict)):
        return LaserGeometry.from_json(doc["geometry"], str(path))
    from dozervision.laser.calibration import load_laser_geometry

    return load_laser_geometry(path)


def _laser_path(args: argparse.Namespace) -> Path:
    if args.laser is not None:
        return args.laser
    if DEFAULT_LASER.is_file():
        return DEFAULT_LASER
    raise UserError(f"no laser calibration: pass --laser FILE (written by `dozervision "
                    f"calibrate-laser`), or put it at {DEFAULT_LASER}")


def _camera_path(args: argparse.Namespace, scan) -> Path:
    if args.camera is not None:
        return args.camera
    if scan.camera_path is None:
        raise UserError(f"{scan.manifest_path}: the manifest names no camera file: pass "
                        "--camera FILE")
    if not scan.camera_path.is_file():
        raise UserError(f"{scan.manifest_path}: its camera file {scan.camera_path} is not "
                        "there: pass --camera FILE")
    return scan.camera_path


def _up_to_date(out: Path, manifest: Path, inputs: dict) -> bool:
    npz, rep = out / "heightmap.npz", out / REPORT_NAME
    try:
        if npz.stat().st_mtime_ns <= manifest.stat().st_mtime_ns:
            return False
        old = json.loads(rep.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(old, dict) and old.get("inputs") == inputs


# --------------------------------------------------------------------------------------------
# The command


def run(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    from dozervision.camera.files import load_camera
    from dozervision.config import load_rig
    from dozervision.laser.heightmap import task_space_grid
    from dozervision.laser.plane import stripe_orientation
    from dozervision.laser.scandir import read_scan

    rig = load_rig(args.rig)
    grid = task_space_grid(rig)
    laser_path = _laser_path(args)
    laser = _load_laser(laser_path, rig)
    geometry = laser.nominal if isinstance(laser, ReferenceLaser) else laser
    estimator = args.estimator or rig.laser.stripe_estimator
    bridge = 0.0 if args.measured_only else rig.heightmap.bridge_gaps
    orient_cfg = rig.laser.stripe_orientation
    extract_kw = {"threshold_fraction": rig.laser.threshold_fraction,
                  "max_beam_width_px": rig.laser.max_beam_width_px}
    background = "estimated" if args.no_laser_off else "laser_off"
    common = {
        "laser": {"path": str(laser_path.resolve()), "sha256": _digest(laser_path)},
        "rig": {"path": rig.source, "sha256": _digest(Path(rig.source))},
        "estimator": estimator, "background": background,
        "model": "reference" if isinstance(laser, ReferenceLaser) else "exact",
        "bridge_gaps": bridge,
        "threshold_fraction": extract_kw["threshold_fraction"],
        "max_beam_width_px": extract_kw["max_beam_width_px"],
        "grid": dataclasses.asdict(grid), "ply": not args.no_ply,
        "report_version": REPORT_VERSION,
    }

    cameras: dict[Path, Any] = {}
    jobs: list[Job] = []
    outs: dict[Path, Path] = {}
    for d in args.scans:
        scan = read_scan(d, allow_no_laser_off=args.no_laser_off)
        if args.no_laser_off:
            scan = dataclasses.replace(scan, laser_off=None)
        cpath = _camera_path(args, scan)
        key = cpath.resolve()
        if key not in cameras:
            cameras[key] = load_camera(cpath)
        camera = cameras[key]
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
        name = Path(os.path.abspath(d)).name
        out = (args.output / name) if args.output is not None else Path(d)
        if out.resolve() in outs:
            raise UserError(f"{d} and {outs[out.resolve()]} would both write into {out}: "
                            "scan directories need distinct names with -o")
        outs[out.resolve()] = Path(d)
        inputs = {"camera": {"path": str(key), "sha256": _digest(cpath)}, **common}
        ref_orient = laser.model.orientation if isinstance(laser, ReferenceLaser) else None
        orientation = (orient_cfg if orient_cfg in ("rows", "columns") else ref_orient
                       or stripe_orientation(geometry, camera, scan.microsteps))
        jobs.append(Job(scan, camera, cpath, out, inputs, orientation))

    todo = []
    for job in jobs:
        if not args.force and _up_to_date(job.out, job.scan.manifest_path, job.inputs):
            print(f"{job.scan.directory}: up to date ({job.out / 'heightmap.npz'}), skipped "
                  "(--force to redo)")
        else:
            todo.append(job)
    if not todo:
        return 0
    if args.no_laser_off:
        print("background: estimated from each frame (--no-laser-off); no laser-off image used")
    for job in todo:
        if job.scan.problems():
            print(f"warning: {job.scan.problems()}", file=sys.stderr)

    total = sum(len(j.scan.frames) for j in todo)
    bar = None
    phases = {"setup_s": time.perf_counter() - t_start}
    pool = _executor(args.jobs)
    try:
        for job in todo:
            job.chunks = split_frames(len(job.scan.frames), args.jobs)
            job.futures = [pool.submit(process_chunk, job.scan, c, job.camera, laser, grid,
                                       job.orientation, estimator, extract_kw,
                                       not args.no_ply) for c in job.chunks]
        if (not args.quiet and total >= PROGRESS_MIN_FRAMES  # after the fork of the workers
                and sys.stderr.isatty()):
            from tqdm import tqdm

            bar = tqdm(total=total, desc="reprocessing", unit="frame", file=sys.stderr,
                       leave=False, disable=None)  # None: only on a terminal
        t_prev = t_start
        for job in todo:
            results = []
            t_wait = time.perf_counter()
            for fut in job.futures:
                r = fut.result()
                results.append(r)
                if bar is not None:
                    bar.update(len(r.frames))
            if bar is not None:
                bar.clear()
            phases["waiting_for_workers_s"] = time.perf_counter() - t_wait
            line = finish(job, results, args, t_prev, phases, geometry, bridge)
            t_prev = time.perf_counter()
            phases = {}
            if bar is not None:
                bar.write(line, file=sys.stdout)
            else:
                print(line)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    pool.shutdown()
    return 0


def write_cloud(pts: np.ndarray, path: Path) -> int:
    """cloud.ply of the points, coloured by height; the number of points."""
    from dozervision.laser.heightmap_files import height_colours, write_ply_numpy

    pts = pts.astype(np.float64)
    # the numpy writer: the same binary PLY layout as open3d's, without its ~1 s import
    write_ply_numpy(pts, height_colours(pts[:, 2]), path)
    return int(len(pts))


def finish(job: Job, results: list[ChunkResult], args: argparse.Namespace, t0: float,
           phases: dict, geometry, bridge: float) -> str:
    """Merge one scan's chunks, bridge the gaps between its stripes (``bridge`` spacings,
    0: none; ``geometry`` places the stripes), write its files, return its summary line."""
    from concurrent.futures import ThreadPoolExecutor

    from dozervision.laser.heightmap import bridge_scan_gaps, merge
    from dozervision.laser.heightmap_files import plot_mean_height_along_x, save_npz, save_png

    t_written = time.perf_counter()
    scan = job.scan
    n = len(scan.frames)
    counts = np.zeros(n, np.int64)
    for r in results:
        counts[r.frames] = r.counts
    hm = merge(r.partial for r in results).to_heightmap()
    hm = bridge_scan_gaps(hm, geometry, scan.microsteps, bridge)
    out = job.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create output directory ({exc.strerror or exc})") \
            from None
    npz = out / "heightmap.npz"
    # renamed into place last, so that an interrupted run is never taken for a finished one
    tmp_npz = out / ".heightmap.npz.part"
    title = f"{scan.directory.name} ({scan.scan_id})"
    pts = None if args.no_ply else np.concatenate([r.points for r in results])
    # written side by side: zlib, PNG encoding and most of numpy release the GIL
    with ThreadPoolExecutor(max_workers=2) as side:
        writing = [side.submit(save_npz, hm, tmp_npz),
                   side.submit(plot_mean_height_along_x, hm, out / "profile.png",
                               title=f"{title}: mean height of the known cells across Y, per X")]
        cloud = None if pts is None else side.submit(write_cloud, pts, out / "cloud.ply")
        save_png(hm, out / "heightmap.png", title=title)
        for fut in writing:
            fut.result()
        n_cloud = None if cloud is None else cloud.result()
    gaps = [scan.frames[i].file for i in np.flatnonzero(counts == 0)]
    t_end = time.perf_counter()
    elapsed = t_end - t0
    points = int(counts.sum())
    report = {
        "format": "dozervision-reprocess", "version": REPORT_VERSION,
        "scan": str(scan.directory), "scan_id": scan.scan_id, "manifest": str(scan.manifest_path),
        "complete": scan.complete,
        "inputs": job.inputs,
        "orientation": job.orientation,
        "frames_listed": n + len(scan.missing), "frames_processed": n,
        "points": points, "points_gridded": hm.n_points,
        "points_outside_grid": hm.points_outside,
        "cloud_points": n_cloud,
        "cells": int(hm.count.size), "cells_measured": int(np.count_nonzero(hm.count)),
        "cells_filled": int(np.count_nonzero(hm.filled)),
        "coverage": hm.coverage, "known_fraction": hm.known_fraction,
        "height_range_mm": ([float(np.nanmin(hm.height_mm)), float(np.nanmax(hm.height_mm))]
                            if hm.n_points else None),
        "points_per_frame": {f.file: int(c) for f, c in zip(scan.frames, counts, strict=True)},
        "frames_without_stripe": gaps,
        "frames_missing": [f.file for f in scan.missing],
        "frames_extra": [p.name for p in scan.extra],
        "background": ("estimated from each frame (--no-laser-off)" if scan.laser_off is None
                       else scan.laser_off.name),
        "time_s": round(elapsed, 3), "jobs": args.jobs,
        # wall time of the main process's phases (setup and import: the first scan only)
        "time_phases_s": {**{k: round(v, 3) for k, v in phases.items()},
                          "writing_s": round(t_end - t_written, 3)},
        "outputs": ["heightmap.npz", "heightmap.png", "profile.png"]
        + ([] if args.no_ply else ["cloud.ply"]),
    }
    try:
        (out / REPORT_NAME).write_text(json.dumps(report, indent=1) + "\n")
        os.replace(tmp_npz, npz)
    except OSError as exc:
        raise UserError(f"{out / REPORT_NAME}: cannot write ({exc.strerror or exc})") from None
    notes = []
    if not scan.complete:
        notes.append("scan incomplete (manifest complete: false)")
    if gaps:
        notes.append(f"{len(gaps)} frame(s) without stripe (gaps)")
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
    return f"{scan.directory}: {n} frames, {points} points, {cover}, {elapsed:.2f} s -> {out}{note}"
