"""``dozervision calibrate-laser``: fit the laser model of the scan rig from scans, print mm.

Which scans are what:

* ``SCAN_DIR...`` without ``--known-height``: scans of the bare floor (exact model only).
* ``SCAN_DIR...`` with ``--known-height MM ...``: scans of objects whose top faces have those
  heights above the floor (the four metal beams: ``--known-height 6.35 12.7 19.05 25.4``, or
  the option repeated), with the bare floor visible around them. Every known height must be
  found in the scans.
* ``--floor SCAN_DIR...`` (exact model only): additional scans of the bare floor that fit the
  laser while the known-height scans refine it (or, with ``--no-fit-known``, only validate it).

Outputs: the exact model's file is :func:`dozervision.laser.calibration.save_laser_calibration`'s
(format ``dozervision-laser-exact``, read back by ``load_laser_geometry``); the reference
model's is :func:`dozervision.laser.reference_model.save_reference_model`'s (format
``dozervision-reference-model``). Both are JSON, which is also YAML. The reference model's
printed residuals are over the calibration scans' own points (the points the fitted model
assigns to each known height within 3 %): a fit figure, not an independent validation.

The exact model (default) fits the stepper axis and the start angle of the laser
(:func:`dozervision.laser.calibration.calibrate_laser`); a bare-floor scan suffices, and
known-height scans alone do too (their floor is most of the scene). The reference model
(A.24-A.30, :mod:`dozervision.laser.reference_model`) needs the known heights; d_B,ref comes from
the camera's floor pose and the rig's nominal laser axis.

The fit fails (exit 2, the residuals still printed, the output file not written unless
``--force``) when the optimiser does not converge, a known height has no points on it, or a
mean absolute residual exceeds ``--max-residual`` (default 0.5 mm; the synthetic rig's noise
gives about 0.06 mm).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dozervision.commands.argtypes import number
from dozervision.errors import UserError

DEFAULT_OUTPUT = Path("calib/laser.yaml")
DEFAULT_MAX_RESIDUAL_MM = 0.5


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate-laser", help="fit the scan laser's geometry (or the reference model) to scans",
        description="Fit the laser model from scans and print the residuals in mm. Without "
                    "--known-height the scans are of the bare floor; with it they are of objects "
                    "of those heights (the floor visible around them), and --floor adds "
                    "bare-floor scans (exact model).",
    )
    p.add_argument("scans", nargs="+", type=Path, metavar="SCAN_DIR",
                   help="scan directories: bare floor, or objects of --known-height heights")
    p.add_argument("--camera", type=Path, default=None,
                   help="scan camera file with a floor pose (default: the scans' manifest "
                        "camera, else the rig config's scan_camera.calibration)")
    p.add_argument("--known-height", type=_height, action="extend", nargs="+", default=[],
                   metavar="MM", dest="known_heights",
                   help="heights of the known objects' tops above the floor, mm (one or more; "
                        "repeatable)")
    p.add_argument("--floor", type=Path, action="extend", nargs="+", default=[],
                   metavar="SCAN_DIR",
                   help="additional bare-floor scans (one or more; repeatable; exact model)")
    p.add_argument("--model", choices=("exact", "reference"), default="exact",
                   help="exact: laser planes from the stepper geometry (default); reference: "
                        "the reference rig's model (A.24-A.30), needs --known-height")
    p.add_argument("--rig", type=Path, default=None, help="rig configuration (default: packaged)")
    p.add_argument("-o", "--output", type=Path, default=DEFAULT_OUTPUT,
                   help=f"calibration file to write (default {DEFAULT_OUTPUT})")
    p.add_argument("--start", type=Path, default=None, metavar="LASER_FILE",
                   help="exact model: start from this laser calibration (default: the rig's "
                        "nominal geometry)")
    p.add_argument("--fit-known", action=argparse.BooleanOptionalAction, default=True,
                   help="exact model: fit the known-height scans together with the --floor "
                        "scans (default), or only check the floor fit on them (--no-fit-known)")
    p.add_argument("--fit-deg-per-microstep", action="store_true",
                   help="exact model: also fit the angle per microstep (needs known heights "
                        "to be well conditioned)")
    p.add_argument("--f-degree", type=_degree, default=2, metavar="N",
                   help="reference model: degree of f(p) (1: the thesis's linear f; default 2)")
    p.add_argument("--max-residual", type=_max_res, default=DEFAULT_MAX_RESIDUAL_MM,
                   metavar="MM",
                   help="fail when a mean absolute residual exceeds this, mm (default "
                        f"{DEFAULT_MAX_RESIDUAL_MM:g})")
    p.add_argument("--force", action="store_true",
                   help="write the output file even when the fit fails the checks")
    p.set_defaults(func=run)


_height = number("a height in mm", low=0, low_open=True)
_degree = number("a polynomial degree", integer=True, low=1, high=4)
_max_res = number("a residual in mm", low=0, low_open=True)


# --------------------------------------------------------------------------------------------


def _load_camera(args: argparse.Namespace, rig, scans) -> tuple:
    from dozervision.camera.files import load_camera

    path = args.camera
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


@dataclass
class Verdict:
    """Why a fit is not accepted ("" when it is)."""

    problems: list[str]

    def add(self, text: str) -> None:
        self.problems.append(text)


def _check_mae(stats, what: str, limit: float, verdict: Verdict) -> None:
    if stats.n == 0:
        verdict.add(f"no points found at {what}")
    elif not math.isfinite(stats.mae_mm) or stats.mae_mm > limit:
        verdict.add(f"{what}: mean abs residual {stats.mae_mm:.3f} mm > {limit:g} mm")


def run(args: argparse.Namespace) -> int:
    from dozervision.config import load_rig
    from dozervision.laser.scandir import read_scan

    heights = tuple(args.known_heights)
    if args.model == "reference" and not heights:
        raise UserError(f"{args.scans[0]}: the reference model needs the heights of the known "
                        "objects in the scans (--known-height MM ...)")
    if args.model == "reference" and args.floor:
        raise UserError(f"{args.floor[0]}: --floor scans are for the exact model only")
    if args.floor and not heights:
        raise UserError(f"{args.floor[0]}: --floor adds bare-floor scans to known-height scans; "
                        "without --known-height every SCAN_DIR is a floor scan already")
    if not args.fit_known and not args.floor:
        raise UserError(f"{args.scans[0]}: --no-fit-known checks a floor fit: give the bare-floor "
                        "scans with --floor")
    rig = load_rig(args.rig)
    main_scans = [read_scan(d) for d in args.scans]
    floor_extra = [read_scan(d) for d in args.floor]
    camera, cam_path = _load_camera(args, rig, main_scans + floor_extra)
    print(f"camera {cam_path}")
    for s in main_scans + floor_extra:
        if not s.frames:
            raise UserError(f"{s.manifest_path}: the scan has no frame to calibrate from")
        if s.problems():
            print(f"warning: {s.problems()}")
    if args.model == "exact":
        return _run_exact(args, rig, camera, main_scans, floor_extra, heights)
    return _run_reference(args, rig, camera, main_scans, heights)


def _finish(args: argparse.Namespace, verdict: Verdict, write, what: str) -> int:
    """Write the file unless the fit failed (then raise, after the residuals were printed)."""
    out: Path = args.output
    if verdict.problems and not args.force:
        raise UserError(f"{out}: not written, the {what} fit failed: " + "; ".join(
            verdict.problems) + " (check the scans and --known-height; --force writes anyway)")
    out.parent.mkdir(parents=True, exist_ok=True)
    write(out)
    if verdict.problems:
        print(f"warning: the {what} fit failed: " + "; ".join(verdict.problems))
    print(f"wrote {out}")
    return 0


def _run_exact(args, rig, camera, main_scans, floor_extra, heights) -> int:
    from dozervision.laser.calibration import (
        calibrate_laser,
        load_laser_geometry,
        save_laser_calibration,
    )
    from dozervision.laser.plane import LaserGeometry

    start = (load_laser_geometry(args.start) if args.start is not None
             else LaserGeometry.from_rig(rig))
    if heights:
        floor, known = floor_extra, main_scans
    else:
        floor, known = main_scans, []
    cal = calibrate_laser(floor, camera, start, known_scans=known, known_heights_mm=heights,
                          fit_known=args.fit_known,
                          fit_deg_per_microstep=args.fit_deg_per_microstep)
    print(f"exact model from {len(floor)} floor scan(s) and {len(known)} known-height scan(s); "
          f"fitted {', '.join(cal.fitted)}")
    for line in cal.report():
        print(line)
    verdict = Verdict([])
    if not cal.success:
        verdict.add(f"the least-squares fit did not converge ({cal.message})")
    limit = args.max_residual
    if cal.floor_residual_mm.size:
        _check_mae(cal.floor_stats, "the floor scans", limit, verdict)
    for s in cal.known_stats():
        _check_mae(s, f"{s.height_mm:g} mm", limit, verdict)
    overall = cal.known_overall()
    if overall is not None and overall.n:
        print(f"known heights above the floor: {overall.n} points, mean abs "
              f"{overall.mae_mm:.3f} mm, bias {overall.mean_mm:+.3f} mm")
    return _finish(args, verdict, lambda p: save_laser_calibration(cal, p), "exact-model")


# --------------------------------------------------------------------------------------------
# The reference model


def _c_sign(camera, laser, orientation: str, h_mm: float, microstep: float) -> int:
    """The side (+1/-1 along the stripe's search axis) a raised surface moves the stripe to,
    from the nominal geometry at ``microstep`` in the middle of the task space's width."""
    ms = float(microstep)
    y = np.array([laser.axis_point_mm[1]])
    p0 = camera.world_to_pixel(np.stack([laser.floor_x(ms, y, 0.0), y, [0.0]], 1))
    p1 = camera.world_to_pixel(np.stack([laser.floor_x(ms, y, h_mm), y, [h_mm]], 1))
    axis = 0 if orientation == "rows" else 1
    return 1 if float(p1[0, axis] - p0[0, axis]) > 0 else -1


def _reference_stripes(scan, camera, nominal, orientation: str):
    """Per frame (c', p, line) of every image line, and d_B,ref samples (p px, mm)."""
    from dozervision.laser.reference_model import floor_distance_mm
    from dozervision.laser.stripe import extract_stripe, fit_reference_line, offsets

    off = scan.load_laser_off()
    stripes, ps, ds = [], [], []
    for fr in scan.frames:
        s = extract_stripe(scan.load_frame(fr), off, orientation=orientation)
        try:
            line = fit_reference_line(s, degree=2)
        except ValueError:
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


def _run_reference(args, rig, camera, scans, heights) -> int:
    from dozervision.laser.calibration import LevelStats
    from dozervision.laser.plane import LaserGeometry, stripe_orientation
    from dozervision.laser.reference_model import (
        assign_known_heights,
        fit_from_known_heights,
        height_mm,
        save_reference_model,
    )

    nominal = LaserGeometry.from_rig(rig)
    for s in scans:
        if s.image_size is not None:
            camera.check_image_size(*s.image_size, str(s.manifest_path))
    ms = np.concatenate([s.microsteps for s in scans])
    orientation = rig.laser.stripe_orientation
    if orientation not in ("rows", "columns"):
        orientation = stripe_orientation(nominal, camera, ms)
    stripes, ps, ds = [], [], []
    for s in scans:
        st, p, d = _reference_stripes(s, camera, nominal, orientation)
        stripes += st
        ps.append(p)
        ds.append(d)
    c_sign = _c_sign(camera, nominal, orientation, max(heights), float(np.median(ms)))
    try:
        model = fit_from_known_heights(
            stripes, heights, d_bref=(np.concatenate(ps), np.concatenate(ds)), c_sign=c_sign,
            h_l_mm=rig.laser.height_above_floor_mm, f_degree=args.f_degree,
            orientation=orientation)
    except ValueError as exc:
        raise UserError(f"{args.scans[0]}: the reference model cannot be fitted: {exc}") from None
    # residuals per known height, over the points the fitted model assigns to each
    res: dict[float, list[np.ndarray]] = {h: [] for h in heights}
    for c, p, _ in stripes:
        known = assign_known_heights(c, p, heights, model, rel_tol=0.03)
        est = height_mm(c, p, model)
        for h in heights:
            sel = known == h
            res[h].append(est[sel] - h)
    stats = [LevelStats.of(h, np.concatenate(res[h])) for h in heights]
    overall = LevelStats.of(math.nan, np.concatenate([np.concatenate(v) for v in res.values()]))
    fit = model.fit
    print(f"reference model (A.24-A.30) from {len(scans)} scan(s), {len(stripes)} frames: "
          f"h_L {model.h_l_mm:.1f} mm, M {model.m_mm_per_px:.4f} mm/px, c' sign {c_sign:+d}, "
          f"f of degree {model.f.degree}")
    print(f"fit: {fit.get('n_used', 0)} of {fit.get('n_points', 0)} points used, rms "
          f"{fit.get('rms_mm', math.nan):.3f} mm, mean abs "
          f"{fit.get('mean_abs_mm', math.nan):.3f} mm")
    for s in stats:
        print("fitted " + s.line())
    print(f"known heights: {overall.n} points, mean abs {overall.mae_mm:.3f} mm, bias "
          f"{overall.mean_mm:+.3f} mm")
    verdict = Verdict([])
    for s in stats:
        _check_mae(s, f"{s.height_mm:g} mm", args.max_residual, verdict)
    if overall.n and not overall.mae_mm <= args.max_residual:
        verdict.add(f"mean abs residual {overall.mae_mm:.3f} mm > {args.max_residual:g} mm")
    return _finish(args, verdict, lambda p: save_reference_model(model, p), "reference-model")
