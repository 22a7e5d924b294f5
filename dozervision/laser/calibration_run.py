"""A laser calibration from scan directories, checked and written: the engine of
``dozervision calibrate-laser``.

Which scans are what (:class:`LaserCalibrationRequest`):

* ``scans`` without ``known_heights_mm``: scans of the bare floor (exact model only);
* ``scans`` with ``known_heights_mm``: scans of objects whose top faces have those heights above
  the floor (the four metal beams: 6.35, 12.7, 19.05, 25.4 mm), with the bare floor visible
  around them. Every known height must be found in the scans;
* ``floor_scans`` (exact model only): additional scans of the bare floor that fit the laser
  while the known-height scans refine it (or, with ``fit_known=False``, only validate it).

The exact model (default) fits the stepper axis and the start angle of the laser
(:func:`dozervision.laser.calibration.calibrate_laser`); a bare-floor scan suffices, and
known-height scans alone do too (their floor is most of the scene). The reference model
(A.24-A.30, :mod:`dozervision.laser.reference_model`) needs the known heights; d_B,ref comes
from the camera's floor pose and the rig's nominal laser axis. Its residuals are over the
calibration scans' own points (the points the fitted model assigns to each known height
within 3 %): a fit figure, not an independent validation.

Outputs (:mod:`dozervision.laser.laser_files`): the exact model's file has the format
``dozervision-laser-exact``, the reference model's ``dozervision-reference-model``; both are
JSON, which is also YAML. The output is checked before any scan is read
(:func:`dozervision.outputs.check_outputs`: not a directory or device, not one of the inputs,
in an existing writable directory) and written atomically (an interrupted or failed write
leaves the old file as it was).

The exact fit starts from ``start`` or the rig's nominal geometry,
:meth:`~dozervision.laser.plane.LaserGeometry.from_rig` (``[laser] axis_x``, ``start_angle``,
``start_stripe_x``, ``height_above_floor``: what a tape measures), and says so. Scans without
a laser-off image are accepted with ``no_laser_off`` (each frame's background estimated).

The fit fails (a one-line :class:`UserError` after the residual lines, the file not written
unless ``force``) when the optimiser does not converge, a known height has no points on it, or
a mean absolute residual exceeds ``max_residual_mm`` (default 0.5 mm; the synthetic rig's noise
gives about 0.06 mm). :func:`calibrate_from_scans` yields the lines to show; it prints nothing.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dozervision.errors import UserError
from dozervision.laser.laser_files import DEFAULT_LASER_FILE, write_laser_file

if TYPE_CHECKING:
    from dozervision.camera.model import CameraModel
    from dozervision.config import RigConfig
    from dozervision.laser.calibration import LevelStats
    from dozervision.laser.plane import LaserGeometry
    from dozervision.laser.reference_model import ReferenceModel
    from dozervision.laser.scandir import Scan

__all__ = [
    "DEFAULT_MAX_RESIDUAL_MM",
    "MODELS",
    "CalibrationRun",
    "LaserCalibrationRequest",
    "accept",
    "calibrate_from_scans",
    "check_request",
    "exact_calibration",
    "known_height_stats",
    "mae_problems",
    "reference_calibration",
    "reference_stripes",
    "scan_camera",
]

DEFAULT_MAX_RESIDUAL_MM = 0.5
MODELS = ("exact", "reference")


@dataclass(frozen=True)
class LaserCalibrationRequest:
    """What to calibrate from (the options of ``dozervision calibrate-laser``).

    ``scans``: bare-floor scans, or with ``known_heights_mm`` (mm) scans of objects of those
    heights; ``floor_scans``: more bare-floor scans (exact model); ``model``: one of
    :data:`MODELS`; ``camera``: the scan camera file (None: the scans' manifest camera, else the
    rig's ``scan_camera.calibration``); ``rig``: the rig file (None: packaged); ``output``: the
    file to write; ``start``: a laser file to start the exact fit from (None: the rig's nominal
    geometry); ``fit_known``: the known-height scans join the exact fit (else they only check
    it); ``fit_deg_per_microstep``: fit the angle per microstep too; ``f_degree``: degree of the
    reference model's f(p); ``max_residual_mm``: the largest accepted mean absolute residual;
    ``force``: write the file even when the fit fails the checks; ``no_laser_off``: estimate
    each frame's background instead of subtracting the laser-off image (scans without one).
    """

    scans: tuple[Path, ...]
    known_heights_mm: tuple[float, ...] = ()
    floor_scans: tuple[Path, ...] = ()
    model: str = "exact"
    camera: Path | None = None
    rig: Path | None = None
    output: Path = DEFAULT_LASER_FILE
    start: Path | None = None
    fit_known: bool = True
    fit_deg_per_microstep: bool = False
    f_degree: int = 2
    max_residual_mm: float = DEFAULT_MAX_RESIDUAL_MM
    force: bool = False
    no_laser_off: bool = False


@dataclass(frozen=True)
class CalibrationRun:
    """A fitted laser model: the lines that report it, why it is not accepted (``problems``,
    empty when it is), its laser file's document and what it is (``what``, e.g.
    ``"exact-model"``)."""

    what: str
    lines: tuple[str, ...]
    problems: tuple[str, ...]
    document: dict


def check_request(req: LaserCalibrationRequest) -> None:
    """The combinations of scans and options that cannot be calibrated: one UserError each."""
    if req.model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {req.model!r}")
    heights = req.known_heights_mm
    if req.model == "reference" and not heights:
        raise UserError(f"{req.scans[0]}: the reference model needs the heights of the known "
                        "objects in the scans (--known-height MM ...)")
    if req.model == "reference" and req.floor_scans:
        raise UserError(f"{req.floor_scans[0]}: --floor scans are for the exact model only")
    if req.floor_scans and not heights:
        raise UserError(f"{req.floor_scans[0]}: --floor adds bare-floor scans to known-height "
                        "scans; without --known-height every SCAN_DIR is a floor scan already")
    if not req.fit_known and not req.floor_scans:
        raise UserError(f"{req.scans[0]}: --no-fit-known checks a floor fit: give the bare-floor "
                        "scans with --floor")


def scan_camera(path: Path | None, rig: RigConfig, scans: Sequence[Scan]
                ) -> tuple[CameraModel, Path]:
    """The scan camera (with its floor pose) and its file: ``path``, else the one camera file
    the scans' manifests name, else the rig's ``scan_camera.calibration``."""
    from dozervision.camera.files import load_camera

    if path is None:
        named = {s.camera_path for s in scans if s.camera_path is not None}
        if len(named) > 1:
            raise UserError(f"{scans[0].manifest_path}: the scans name different camera files "
                            "(" + ", ".join(sorted(str(n) for n in named)) + "); give --camera")
        path = named.pop() if named else Path(rig.scan_camera.calibration_path)
        if not path.is_file():
            raise UserError(f"{path}: scan camera file not found (give --camera; calibrate the "
                            "scan camera with `dozervision calibrate` and `calibrate-floor`)")
    camera = load_camera(path)
    if not camera.has_floor_pose:
        raise UserError(f"{path}: the camera file has no floor pose; run `dozervision "
                        "calibrate-floor` on it first")
    return camera, path


def mae_problems(stats: LevelStats, what: str, limit_mm: float) -> list[str]:
    """Why residuals ``stats`` of ``what`` fail the check: no points, or a mean absolute
    residual above ``limit_mm`` (empty when they pass)."""
    if stats.n == 0:
        return [f"no points found at {what}"]
    if not math.isfinite(stats.mae_mm) or stats.mae_mm > limit_mm:
        return [f"{what}: mean abs residual {stats.mae_mm:.3f} mm > {limit_mm:g} mm"]
    return []


# --------------------------------------------------------------------------------------------
# The exact model


def exact_calibration(req: LaserCalibrationRequest, rig: RigConfig, camera: CameraModel,
                      main_scans: Sequence[Scan], floor_extra: Sequence[Scan]
                      ) -> CalibrationRun:
    """Fit the exact model (:func:`~dozervision.laser.calibration.calibrate_laser`) and check
    it: the floor scans' and every known height's mean absolute residual, the optimiser."""
    from dozervision.laser.calibration import calibrate_laser
    from dozervision.laser.laser_files import load_laser_geometry
    from dozervision.laser.plane import LaserGeometry

    start = (load_laser_geometry(req.start) if req.start is not None
             else LaserGeometry.from_rig(rig))
    origin = str(req.start) if req.start is not None else f"the rig {rig.source}"
    heights = req.known_heights_mm
    floor, known = (floor_extra, main_scans) if heights else (main_scans, [])
    cal = calibrate_laser(floor, camera, start, known_scans=known, known_heights_mm=heights,
                          fit_known=req.fit_known,
                          fit_deg_per_microstep=req.fit_deg_per_microstep)
    lines = [f"start ({origin}): {start.describe()}",
             f"exact model from {len(floor)} floor scan(s) and {len(known)} known-height "
             f"scan(s); fitted {', '.join(cal.fitted)}", *cal.report()]
    problems = []
    if not cal.success:
        problems.append(f"the least-squares fit did not converge ({cal.message})")
    limit = req.max_residual_mm
    if cal.floor_residual_mm.size:
        problems += mae_problems(cal.floor_stats, "the floor scans", limit)
    for s in cal.known_stats():
        problems += mae_problems(s, f"{s.height_mm:g} mm", limit)
    overall = cal.known_overall()
    if overall is not None and overall.n:
        lines.append(f"known heights above the floor: {overall.n} points, mean abs "
                     f"{overall.mae_mm:.3f} mm, bias {overall.mean_mm:+.3f} mm")
    return CalibrationRun("exact-model", tuple(lines), tuple(problems), cal.to_json())


# --------------------------------------------------------------------------------------------
# The reference model


def reference_stripes(scan: Scan, camera: CameraModel, nominal: LaserGeometry,
                      orientation: str
                      ) -> tuple[list[tuple[np.ndarray, ...]], np.ndarray, np.ndarray]:
    """The reference model's calibration data of one scan: per frame with a floor line,
    (c' px, p px, line) of every image line; and d_B,ref samples (p px, mm) along the floor
    lines (:func:`~dozervision.laser.reference_model.floor_distance_mm`, the nominal axis)."""
    from dozervision.laser.reference_model import floor_distance_mm, scan_floor_lines
    from dozervision.laser.stripe import offsets

    stripes, ps, ds = [], [], []
    for s, line in scan_floor_lines(scan, orientation):
        if line is None:
            continue  # no floor in this frame's stripe: nothing to measure against
        lines = np.arange(len(s), dtype=np.float64)
        stripes.append((offsets(s, line), line.position_at(lines), lines))
        ls = np.arange(0.0, len(s), 32.0)
        pos = line.position_at(ls)
        uv = np.stack([pos, ls], 1) if orientation == "rows" else np.stack([ls, pos], 1)
        ps.append(pos)
        ds.append(floor_distance_mm(camera, uv, nominal.axis_point_mm, nominal.axis_dir))
    if not stripes:
        raise UserError(f"{scan.directory}: no laser stripe with a floor reference line found "
                        "in any frame")
    return stripes, np.concatenate(ps), np.concatenate(ds)


def known_height_stats(stripes: Sequence[tuple[np.ndarray, ...]],
                       heights_mm: Sequence[float], model: ReferenceModel
                       ) -> tuple[list[LevelStats], LevelStats]:
    """Height residuals (mm) per known height over the points ``model`` assigns to it
    (within 3 %), and over all of them."""
    from dozervision.laser.calibration import LevelStats
    from dozervision.laser.reference_model import assign_known_heights, height_mm

    res: dict[float, list[np.ndarray]] = {h: [] for h in heights_mm}
    for c, p, _ in stripes:
        known = assign_known_heights(c, p, heights_mm, model, rel_tol=0.03)
        est = height_mm(c, p, model)
        for h in heights_mm:
            res[h].append(est[known == h] - h)
    stats = [LevelStats.of(h, np.concatenate(res[h])) for h in heights_mm]
    overall = LevelStats.of(math.nan, np.concatenate([np.concatenate(v) for v in res.values()]))
    return stats, overall


def _scan_orientation(rig: RigConfig, nominal: LaserGeometry, camera: CameraModel,
                      microsteps: np.ndarray) -> str:
    from dozervision.laser.plane import stripe_orientation

    orientation = rig.laser.stripe_orientation
    if orientation in ("rows", "columns"):
        return orientation
    return stripe_orientation(nominal, camera, microsteps)


def reference_calibration(req: LaserCalibrationRequest, rig: RigConfig, camera: CameraModel,
                          scans: Sequence[Scan]) -> CalibrationRun:
    """Fit the reference model (A.24-A.30,
    :func:`~dozervision.laser.reference_model.fit_from_known_heights`) to the known-height
    scans and check every known height's mean absolute residual and their overall one."""
    from dozervision.laser.plane import LaserGeometry
    from dozervision.laser.reference_model import fit_from_known_heights, raised_surface_sign

    heights = req.known_heights_mm
    nominal = LaserGeometry.from_rig(rig)
    for s in scans:
        if s.image_size is not None:
            camera.check_image_size(*s.image_size, str(s.manifest_path))
    ms = np.concatenate([s.microsteps for s in scans])
    orientation = _scan_orientation(rig, nominal, camera, ms)
    stripes, ps, ds = [], [], []
    for s in scans:
        st, p, d = reference_stripes(s, camera, nominal, orientation)
        stripes += st
        ps.append(p)
        ds.append(d)
    c_sign = raised_surface_sign(camera, nominal, orientation, max(heights),
                                 float(np.median(ms)))
    try:
        model = fit_from_known_heights(
            stripes, heights, d_bref=(np.concatenate(ps), np.concatenate(ds)), c_sign=c_sign,
            h_l_mm=rig.laser.height_above_floor_mm, f_degree=req.f_degree,
            orientation=orientation)
    except ValueError as exc:
        raise UserError(f"{req.scans[0]}: the reference model cannot be fitted: {exc}") from None
    stats, overall = known_height_stats(stripes, heights, model)
    fit = model.fit
    lines = [f"reference model (A.24-A.30) from {len(scans)} scan(s), {len(stripes)} frames: "
             f"h_L {model.h_l_mm:.1f} mm, M {model.m_mm_per_px:.4f} mm/px, c' sign {c_sign:+d}, "
             f"f of degree {model.f.degree}",
             f"fit: {fit.get('n_used', 0)} of {fit.get('n_points', 0)} points used, rms "
             f"{fit.get('rms_mm', math.nan):.3f} mm, mean abs "
             f"{fit.get('mean_abs_mm', math.nan):.3f} mm",
             *("fitted " + s.line() for s in stats),
             f"known heights: {overall.n} points, mean abs {overall.mae_mm:.3f} mm, bias "
             f"{overall.mean_mm:+.3f} mm"]
    problems = [t for s in stats for t in mae_problems(s, f"{s.height_mm:g} mm",
                                                      req.max_residual_mm)]
    if overall.n and not overall.mae_mm <= req.max_residual_mm:
        problems.append(f"mean abs residual {overall.mae_mm:.3f} mm > "
                        f"{req.max_residual_mm:g} mm")
    return CalibrationRun("reference-model", tuple(lines), tuple(problems), model.to_json())


# --------------------------------------------------------------------------------------------
# The run


def accept(run: CalibrationRun, output: Path, force: bool) -> Iterator[str]:
    """Write the run's laser file unless the fit failed (then a UserError; ``force`` writes
    anyway, with a warning); yields the lines that say so."""
    problems = "; ".join(run.problems)
    if run.problems and not force:
        raise UserError(f"{output}: not written, the {run.what} fit failed: {problems} (check "
                        "the scans and --known-height; --force writes anyway)")
    write_laser_file(run.document, output)
    if run.problems:
        yield f"warning: the {run.what} fit failed: {problems}"
    yield f"wrote {output}"


def _read(directory: Path, no_laser_off: bool) -> Scan:
    """A scan directory; without its laser-off image when ``no_laser_off``."""
    import dataclasses

    from dozervision.laser.scandir import read_scan

    scan = read_scan(directory, allow_no_laser_off=no_laser_off)
    return dataclasses.replace(scan, laser_off=None) if no_laser_off else scan


def check_output(req: LaserCalibrationRequest, scans: Sequence[Scan],
                 *more_inputs: str | Path | None) -> None:
    """Refuse an output that cannot be written (:func:`dozervision.outputs.check_outputs`)
    or that is one of the inputs: the scans' manifests and images, the camera, the start
    file, the rig file and ``more_inputs``."""
    from dozervision.outputs import check_outputs

    inputs: list[Path | str | None] = [req.camera, req.start, req.rig, *more_inputs]
    for d in (*req.scans, *req.floor_scans):
        inputs.append(Path(d) / "manifest.json")
    for s in scans:
        inputs += [s.laser_off, *(f.path for f in s.frames)]
    check_outputs([req.output], inputs)


def calibrate_from_scans(req: LaserCalibrationRequest) -> Iterator[str]:
    """Calibrate, check and write as ``req`` says; yields the lines that report it, as they
    come (the camera, warnings about the scans, the fit's figures, the file written). A fit
    that fails its checks raises a one-line UserError after its figures (unless
    ``req.force``)."""
    from dozervision.config import load_rig

    check_request(req)
    check_output(req, ())
    rig = load_rig(req.rig)
    main_scans = [_read(d, req.no_laser_off) for d in req.scans]
    floor_extra = [_read(d, req.no_laser_off) for d in req.floor_scans]
    camera, cam_path = scan_camera(req.camera, rig, main_scans + floor_extra)
    check_output(req, main_scans + floor_extra, cam_path, rig.source)
    yield f"camera {cam_path}"
    if req.no_laser_off:
        yield "background: estimated from each frame (--no-laser-off); no laser-off image used"
    for s in main_scans + floor_extra:
        if not s.frames:
            raise UserError(f"{s.manifest_path}: the scan has no frame to calibrate from")
        if s.problems():
            yield f"warning: {s.problems()}"
    if req.model == "exact":
        run = exact_calibration(req, rig, camera, main_scans, floor_extra)
    else:
        run = reference_calibration(req, rig, camera, main_scans)
    yield from run.lines
    yield from accept(run, req.output, req.force)
