"""Calibration of the exact laser model from scans: the floor, optionally objects of known height.

The exact model's laser (:class:`~dozervision.laser.plane.LaserGeometry`) has five free
parameters for a given angle per microstep: the stepper axis as a line in space (its X and Z
where it crosses the world plane Y = Y0 of the starting geometry's axis point, its yaw about
world Z and its tilt out of the floor plane; where along the axis its point lies does not change
any plane) and the plane angle at microstep 0. The angle per microstep is the motor's
(360/6400 deg by default) and stays fixed unless asked for.

Bare floor (SPEC pipeline 4: a floor scan must suffice). Every stripe pixel of the frame at
microstep m lies on the floor, so its camera ray must meet the plane of m at Z = 0. The Z of
that intersection, mm, is the residual of every point; :func:`calibrate_laser` minimises them
over the five parameters (``scipy.optimize.least_squares``, a soft-L1 loss so that a stray
point cannot pull the fit). The floor lines of the sweep's microsteps all pass through the
axis's foot on the floor and turn by a known angle per microstep, which fixes the axis and the
start angle.

Objects of known height (the four-beam validation scene) refine and validate it: their
points are assigned to the nearest of the known heights (the floor, 0 mm, counts as one) when
they are within ``assign_tol_mm`` of it and locally flat (the neighbouring lines of the same
frame within ``flat_tol_mm``), and their residual is Z minus that height. Residuals of the
known-height points are reported per height, so a floor-only calibration can be validated on
a scene it was not fitted to (``fit_known=False``). Known-height scans alone also suffice: a
first fit takes all their points as floor with a Cauchy loss (the floor is most of the scene and
the objects' points count little), then the heights are assigned and fitted.

Measured on the synthetic rig (60-frame floor scan, 40-frame four-beam scan, true camera,
starting from the nominal geometry ~14 mm and 0.3 deg off; ``python tests/test_triangulation.py``):
the floor scan alone recovers the planes to 0.006 mm along the floor and 0.0002 deg, and the
beam tops are then measured with 0.057 mm mean absolute error (bias -0.004 mm), the same as with
the true geometry. Freeing the angle per microstep is poorly conditioned on the floor alone (it
trades against the axis height and the start angle: 0.5 % off, heights 0.5 % low); with the
known heights in the fit it is found to 0.04 %.

The camera (intrinsics and floor pose) is taken as calibrated and is not changed. World frame of
SPEC.md, mm; angles in deg.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from dozervision.camera.model import CameraModel
from dozervision.errors import UserError
from dozervision.laser.estimators import DEFAULT_ESTIMATOR
from dozervision.laser.laser_files import EXACT_FORMAT, EXACT_VERSION
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.scandir import Scan
from dozervision.laser.triangulation import ScanStripes, extract_scan

__all__ = [
    "KnownHeightFit",
    "LaserCalibration",
    "LevelStats",
    "assign_levels",
    "axis_angles_deg",
    "calibrate_laser",
    "geometry_from_params",
    "params_from_geometry",
]

PARAM_NAMES = ("axis_x_mm", "axis_z_mm", "yaw_deg", "tilt_deg", "angle0_deg",
               "deg_per_microstep")


# --------------------------------------------------------------------------------------------
# Parameters


def axis_angles_deg(axis_dir: Sequence[float]) -> tuple[float, float]:
    """(yaw, tilt) in deg of a unit axis direction ``(-sin yaw cos tilt, cos yaw cos tilt,
    sin tilt)``: yaw turns world +Y towards world -X about Z, tilt lifts it out of the floor."""
    a = np.asarray(axis_dir, dtype=np.float64)
    a = a / np.linalg.norm(a)
    return math.degrees(math.atan2(-a[0], a[1])), math.degrees(math.asin(float(a[2])))


def params_from_geometry(g: LaserGeometry) -> np.ndarray:
    """The six parameters of :data:`PARAM_NAMES` of a geometry (its axis point as given)."""
    yaw, tilt = axis_angles_deg(g.axis_dir)
    x, _, z = g.axis_point_mm
    return np.array([x, z, yaw, tilt, g.angle0_deg, g.deg_per_microstep])


def geometry_from_params(p: Sequence[float], y0_mm: float) -> LaserGeometry:
    """The geometry of parameters ``p`` (:data:`PARAM_NAMES`), axis point at world Y = ``y0_mm``.

    The axis point is ``(p[0], y0_mm, p[1])`` mm; the direction from yaw ``p[2]`` and tilt
    ``p[3]`` deg (see :func:`axis_angles_deg`).
    """
    x, z, yaw, tilt, a0, dpm = (float(v) for v in p)
    yr, tr = math.radians(yaw), math.radians(tilt)
    axis = (-math.sin(yr) * math.cos(tr), math.cos(yr) * math.cos(tr), math.sin(tr))
    return LaserGeometry((x, float(y0_mm), z), axis, a0, dpm)


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class LevelStats:
    """Height residuals (triangulated Z minus the known height, mm) of the points of one level.

    ``height_mm``: the known height; ``n``: points; ``mean_mm`` the bias, ``mae_mm`` the mean
    absolute residual, ``sd_mm`` the standard deviation, ``rms_mm`` the RMS.
    """

    height_mm: float
    n: int
    mean_mm: float
    mae_mm: float
    sd_mm: float
    rms_mm: float

    @classmethod
    def of(cls, height_mm: float, residuals_mm: np.ndarray) -> LevelStats:
        r = np.asarray(residuals_mm, dtype=np.float64)
        r = r[np.isfinite(r)]
        if r.size == 0:
            return cls(float(height_mm), 0, math.nan, math.nan, math.nan, math.nan)
        return cls(float(height_mm), int(r.size), float(r.mean()), float(np.abs(r).mean()),
                   float(r.std()), float(np.sqrt(np.mean(r * r))))

    def line(self) -> str:
        return (f"{self.height_mm:7.2f} mm: {self.n:6d} points, mean {self.mean_mm:+.3f}, "
                f"abs {self.mae_mm:.3f}, sd {self.sd_mm:.3f} mm")


@dataclass(frozen=True, eq=False)
class KnownHeightFit:
    """The points of one known-height scan and their residuals under a geometry.

    ``level`` (N,): index into ``heights_mm`` of each point's assigned height, -1 where
    unassigned (a wall, an edge, an unknown object); ``residual_mm`` (N,): Z minus the assigned
    height, NaN where unassigned; ``points_mm`` (N, 3): the triangulated world points.
    """

    stripes: ScanStripes
    heights_mm: tuple[float, ...]
    points_mm: np.ndarray
    level: np.ndarray
    residual_mm: np.ndarray

    def stats(self) -> list[LevelStats]:
        """Residual statistics of every known height (the floor, 0 mm, first)."""
        return [LevelStats.of(h, self.residual_mm[self.level == i])
                for i, h in enumerate(self.heights_mm)]


@dataclass(frozen=True, eq=False)
class LaserCalibration:
    """Result of :func:`calibrate_laser`.

    ``geometry``: the fitted laser; ``start``: the geometry it started from; ``floor_residual_mm``
    (N,): Z (mm) at which each floor-scan point's ray meets its plane under ``geometry``;
    ``known``: one :class:`KnownHeightFit` per known-height scan, under ``geometry``;
    ``fitted``: the names of the parameters that were free; ``fit_known``: whether the
    known-height points took part in the fit (else they only validate it); ``n_floor``: floor
    points used; ``success``/``message``: from the optimiser.
    """

    geometry: LaserGeometry
    start: LaserGeometry
    floor_residual_mm: np.ndarray
    known: tuple[KnownHeightFit, ...]
    fitted: tuple[str, ...]
    fit_known: bool
    success: bool
    message: str
    floor_stripes: tuple[ScanStripes, ...] = field(default=(), repr=False)

    @property
    def floor_stats(self) -> LevelStats:
        """Residual statistics of the floor-scan points (known height 0 mm)."""
        return LevelStats.of(0.0, self.floor_residual_mm)

    def known_stats(self) -> list[LevelStats]:
        """Per known height, the statistics over all known-height scans together."""
        if not self.known:
            return []
        heights = self.known[0].heights_mm
        out = []
        for i, h in enumerate(heights):
            r = np.concatenate([k.residual_mm[k.level == i] for k in self.known])
            out.append(LevelStats.of(h, r))
        return out

    def known_overall(self) -> LevelStats | None:
        """Statistics over the points of every known height above the floor (the objects)."""
        if not self.known:
            return None
        r = np.concatenate([k.residual_mm[k.level > 0] for k in self.known])
        return LevelStats.of(math.nan, r)

    def to_json(self) -> dict:
        """The calibration file's document: the fitted geometry and the residual summary.

        ``{"format": "dozervision-laser-exact", "version": 1, "model": "exact",
        "geometry": LaserGeometry.to_json(), "fit": {"fitted", "fit_known", "success",
        "message", "start", "floor", "known": [LevelStats...]}}`` (mm, deg).
        """
        def stats(s: LevelStats) -> dict:
            return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in asdict(s).items()}

        return {
            "format": EXACT_FORMAT,
            "version": EXACT_VERSION,
            "model": "exact",
            "geometry": self.geometry.to_json(),
            "fit": {
                "fitted": list(self.fitted), "fit_known": self.fit_known,
                "success": self.success, "message": self.message,
                "start": self.start.to_json(),
                "floor": stats(self.floor_stats) if self.floor_residual_mm.size else None,
                "known": [stats(s) for s in self.known_stats()],
            },
        }

    def report(self) -> list[str]:
        """Human-readable lines: the geometry, its change from the start, the residuals (mm)."""
        p0, p1 = params_from_geometry(self.start), params_from_geometry(self.geometry)
        g = self.geometry
        lines = [
            f"laser axis point ({g.axis_point_mm[0]:.2f}, {g.axis_point_mm[1]:.2f}, "
            f"{g.axis_point_mm[2]:.2f}) mm, yaw {p1[2]:+.4f} deg, tilt {p1[3]:+.4f} deg, "
            f"angle at microstep 0 {g.angle0_deg:.4f} deg, {g.deg_per_microstep:.6f} deg per "
            "microstep",
            "change from start: " + ", ".join(
                f"{n} {p1[i] - p0[i]:+.4g}" for i, n in enumerate(PARAM_NAMES)),
        ]
        if self.floor_residual_mm.size:
            lines.append("floor scan residuals " + self.floor_stats.line().split(":", 1)[1])
        for s in self.known_stats():
            lines.append(("fitted " if self.fit_known else "check  ") + s.line())
        return lines


# --------------------------------------------------------------------------------------------
# Level assignment


def assign_levels(
    z_mm: np.ndarray, frame: np.ndarray, line: np.ndarray, heights_mm: Sequence[float], *,
    assign_tol_mm: float = 1.0, flat_tol_mm: float = 0.3, flat_lines: int = 3,
) -> np.ndarray:
    """The known height each point is on: an index into ``heights_mm``, or -1.

    A point is on height k when its Z (mm) is within ``assign_tol_mm`` of ``heights_mm[k]``
    (the nearest one) and it is locally flat: the points of the same frame on the
    ``flat_lines`` lines either side are present and within ``flat_tol_mm`` of its Z (this
    rejects walls and edges, where Z changes fast along the stripe). ``frame`` and ``line``
    (N,) give each point's frame index and image line; points are in frame, then line order.
    """
    z = np.asarray(z_mm, dtype=np.float64)
    levels = np.asarray(heights_mm, dtype=np.float64)
    n = len(z)
    if n == 0:
        return np.empty(0, np.int64)
    dist = np.abs(z[:, None] - levels[None, :])
    with np.errstate(invalid="ignore"):
        k = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=1)
    ok = np.isfinite(z) & (dist[np.arange(n), k] <= assign_tol_mm)
    key = np.asarray(frame, np.int64) * 1_000_000 + np.asarray(line, np.int64)
    for s in range(1, flat_lines + 1):
        for sign in (-1, 1):
            j = np.arange(n) + sign * s
            jc = np.clip(j, 0, n - 1)
            same = (j >= 0) & (j < n) & (key[jc] == key + sign * s)
            with np.errstate(invalid="ignore"):
                ok &= same & (np.abs(z[jc] - z) <= flat_tol_mm)
    return np.where(ok, k, -1)


def _known_fit(stripes: ScanStripes, camera: CameraModel, laser: LaserGeometry,
               heights: tuple[float, ...], **assign_kw) -> KnownHeightFit:
    pts = stripes.triangulate(camera, laser)
    lev = assign_levels(pts[:, 2], stripes.frame, stripes.line, heights, **assign_kw)
    lv = np.asarray(heights)[np.clip(lev, 0, None)]
    res = np.where(lev >= 0, pts[:, 2] - lv, np.nan)
    return KnownHeightFit(stripes, heights, pts, lev, res)


# --------------------------------------------------------------------------------------------
# The fit


@dataclass(frozen=True, eq=False)
class _Rays:
    """Camera rays of stripe points (origin (3,) or (N, 3) mm, directions (N, 3)), the
    microstep of each, and the known height each should meet its plane at (None: the floor,
    residual Z itself)."""

    origin: np.ndarray
    dirs: np.ndarray
    microsteps: np.ndarray
    height_mm: np.ndarray | None = None

    def residual_mm(self, g: LaserGeometry) -> np.ndarray:
        """Z (mm) where each ray meets its plane under ``g``, minus its known height."""
        z = g.ray_plane(self.origin, self.dirs, self.microsteps)[:, 2]
        return z if self.height_mm is None else z - self.height_mm


def _rays(stripes: ScanStripes, camera: CameraModel, step: int) -> _Rays:
    """Camera rays and microsteps of every ``step``-th unambiguous point of a scan's stripes."""
    sel = np.arange(0, len(stripes.uv), step)
    sel = sel[~stripes.ambiguous[sel]]
    origin, dirs = camera.pixel_to_ray(stripes.uv[sel])
    return _Rays(origin, dirs, stripes.point_microsteps[sel].astype(np.float64))


def _level_rays(fit: KnownHeightFit, camera: CameraModel, step: int) -> _Rays:
    """Rays of every ``step``-th point assigned to a known height, with that height."""
    sel = np.flatnonzero(fit.level >= 0)[::step]
    origin, dirs = camera.pixel_to_ray(fit.stripes.uv[sel])
    return _Rays(origin, dirs, fit.stripes.point_microsteps[sel].astype(np.float64),
                 np.asarray(fit.heights_mm)[fit.level[sel]])


def _residuals(g: LaserGeometry, rays: Sequence[_Rays]) -> np.ndarray:
    if not rays:
        return np.empty(0)
    return np.concatenate([r.residual_mm(g) for r in rays])


@dataclass(frozen=True, eq=False)
class _Parameters:
    """What a fit varies: the :data:`PARAM_NAMES` of the start geometry, the ``free`` ones
    (bool per name) as the vector ``q``, with the axis point kept at world Y ``y0_mm``."""

    start: np.ndarray
    free: np.ndarray
    y0_mm: float

    @classmethod
    def of(cls, start: LaserGeometry, fit_deg_per_microstep: bool) -> _Parameters:
        free = np.array([True] * 5 + [bool(fit_deg_per_microstep)])
        return cls(params_from_geometry(start), free, start.axis_point_mm[1])

    @property
    def fitted(self) -> tuple[str, ...]:
        return tuple(n for n, f in zip(PARAM_NAMES, self.free, strict=True) if f)

    @property
    def q0(self) -> np.ndarray:
        return self.start[self.free].copy()

    def geometry(self, q: np.ndarray) -> LaserGeometry:
        p = self.start.copy()
        p[self.free] = q
        return geometry_from_params(p, self.y0_mm)

    def solve(self, q0: np.ndarray, rays: Sequence[_Rays], loss: str, f_scale: float
              ) -> tuple[np.ndarray, object]:
        """Least squares of the rays' residuals from ``q0``: (the solution, scipy's result)."""
        from scipy.optimize import least_squares  # about 0.5 s: only when fitting

        # scales: mm for positions, deg for angles; deg_per_microstep varies by parts per million
        x_scale = np.array([10.0, 10.0, 0.1, 0.1, 0.1, 1e-5])[self.free]

        def wrapped(q: np.ndarray) -> np.ndarray:
            r = _residuals(self.geometry(q), rays)
            return np.where(np.isfinite(r), r, 100.0)  # a ray missing its plane: a big residual

        sol = least_squares(wrapped, q0, x_scale=x_scale, loss=loss, f_scale=f_scale,
                            method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=400)
        return sol.x, sol


def _levels(floor_scans: Sequence, known_scans: Sequence, known_heights_mm: Sequence[float],
            fit_known: bool) -> tuple[float, ...]:
    """The known heights with the floor first (0 mm), after checking there is something to
    fit."""
    heights = (0.0,) + tuple(float(h) for h in known_heights_mm if float(h) != 0.0)
    if known_scans and len(heights) < 2:
        raise UserError("scans of objects of known height need --known-height values")
    if not floor_scans and not (known_scans and fit_known):
        raise UserError("laser calibration needs a scan of the bare floor or scans of objects "
                        "of known height to fit")
    return heights


def _floor_stripes(floor_scans: Sequence, camera: CameraModel, start: LaserGeometry,
                   estimator: str, extract_kw: dict) -> tuple[ScanStripes, ...]:
    """The floor scans' stripes over whole image lines (the start may be too far off for a
    band); a scan without any is a UserError."""
    floor = tuple(extract_scan(s, camera, start, estimator=estimator, band="full", **extract_kw)
                  for s in floor_scans)
    for s, st in zip(floor_scans, floor, strict=True):
        if len(st.uv) == 0:
            raise UserError(f"{getattr(s, 'directory', s)}: no laser stripe found in any frame")
    return floor


def _fit_known_heights(
    params: _Parameters, q: np.ndarray, floor_rays: list[_Rays],
    known_st: tuple[ScanStripes, ...], camera: CameraModel, heights: tuple[float, ...], *,
    point_step: int, loss_scale_mm: float, assign_kw: dict,
) -> tuple[np.ndarray, object]:
    """The known-height scans join the fit: assign their points with the current geometry,
    fit with the floor rays, reassign (twice; three times without a floor fit, which a
    Cauchy-loss fit of the known scans' floor, most of their points, replaces)."""
    sol = None
    if not floor_rays:
        # the objects all but ignored (Cauchy), so that the heights can then be assigned
        boot = [_rays(st, camera, point_step) for st in known_st]
        q, sol = params.solve(q, boot, loss="cauchy", f_scale=1.0)
    for _ in range(2 if floor_rays else 3):
        g = params.geometry(q)
        fits = [_known_fit(st, camera, g, heights, **assign_kw) for st in known_st]
        krays = [_level_rays(f, camera, max(1, point_step // 2)) for f in fits]
        q, sol = params.solve(q, floor_rays + krays, loss="soft_l1", f_scale=loss_scale_mm)
    return q, sol


def calibrate_laser(
    floor_scans: Sequence[str | os.PathLike | Scan],
    camera: CameraModel,
    start: LaserGeometry | None = None,
    *,
    known_scans: Sequence[str | os.PathLike | Scan] = (),
    known_heights_mm: Sequence[float] = (),
    fit_known: bool = True,
    fit_deg_per_microstep: bool = False,
    estimator: str = DEFAULT_ESTIMATOR,
    point_step: int = 2,
    loss_scale_mm: float = 0.3,
    known_band_margin_px: float = 15.0,
    assign_tol_mm: float = 1.0,
    flat_tol_mm: float = 0.3,
    **extract_kw,
) -> LaserCalibration:
    """Fit the exact model's :class:`LaserGeometry` to scans of the bare floor.

    - ``floor_scans``: scan directories (or read :class:`Scan` s) of the bare floor; their
      stripes are extracted over whole image lines (the starting geometry may be too far off for
      a tight band). At least one, unless ``known_scans`` are given and ``fit_known``.
    - ``camera``: the calibrated scan camera with its floor pose (not changed by the fit).
    - ``start``: the starting geometry (default :meth:`LaserGeometry.from_rig`, the nominal
      one); its axis point's Y is kept (it moves no plane).
    - ``known_scans``, ``known_heights_mm``: scans of objects whose top faces have these heights
      (mm above the floor; the floor itself is added as 0 mm). Their stripes are extracted in the
      band of the floor-fitted geometry (``known_band_margin_px`` px beyond the floor and the
      tallest height) and their points assigned to heights by :func:`assign_levels` (with
      ``assign_tol_mm`` and ``flat_tol_mm``). With ``fit_known`` they join the fit (a second
      least-squares pass, with reassignment); without, they only validate it.
    - ``fit_deg_per_microstep``: also fit the angle per microstep (else fixed at ``start``'s).
    - ``point_step``: use every n-th stripe point of the floor scans (they are many and alike).
    - ``loss_scale_mm``: the soft-L1 loss's scale: residuals beyond it count less than squared.
    - other keywords go to :func:`~dozervision.laser.stripe.extract_stripe`.

    Residuals in the result are for every point (not only the ``point_step`` subset).
    """
    start = start or LaserGeometry.from_rig()
    heights = _levels(floor_scans, known_scans, known_heights_mm, fit_known)
    params = _Parameters.of(start, fit_deg_per_microstep)
    floor = _floor_stripes(floor_scans, camera, start, estimator, extract_kw)
    rays = [_rays(st, camera, point_step) for st in floor]
    q, sol = params.q0, None
    if rays:
        q, sol = params.solve(q, rays, loss="soft_l1", f_scale=loss_scale_mm)
    # a band from the floor-fitted geometry; whole lines if there was no floor fit
    known_st = tuple(
        extract_scan(s, camera, params.geometry(q), estimator=estimator,
                     band=None if rays else "full", h_max_mm=max(heights),
                     margin_px=known_band_margin_px, **extract_kw)
        for s in known_scans)
    assign_kw = {"assign_tol_mm": assign_tol_mm, "flat_tol_mm": flat_tol_mm}
    if known_st and fit_known:
        q, sol = _fit_known_heights(params, q, rays, known_st, camera, heights,
                                    point_step=point_step, loss_scale_mm=loss_scale_mm,
                                    assign_kw=assign_kw)
    g = params.geometry(q)
    known = tuple(_known_fit(st, camera, g, heights, **assign_kw) for st in known_st)
    floor_full = (np.concatenate([st.triangulate(camera, g)[:, 2] for st in floor])
                  if floor else np.empty(0))
    return LaserCalibration(
        geometry=g, start=start, floor_residual_mm=floor_full, known=known,
        fitted=params.fitted, fit_known=bool(known_st) and fit_known,
        success=bool(sol.success) if sol is not None else True,
        message=str(sol.message) if sol is not None else "no fit", floor_stripes=floor,
    )
