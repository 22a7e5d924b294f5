"""The laser plane of every stepper position: the exact geometric model of the scanner.

The line laser sits on a stepper motor shaft (A.6.1: "mounted perpendicularly to the shaft");
its fan of light is a plane that contains the shaft's rotation axis, and every microstep turns
that plane about the axis by a fixed angle (360/6400 deg on the reference rig, A.6.2). So the
whole scanner is described by

* the rotation **axis**: a point on it, ``axis_point_mm`` (world frame, mm), and its unit
  direction ``axis_dir`` (nominally world +Y). The point is taken as the laser's emitting point
  (the apex of the fan): the plane does not depend on which point of the axis is used, but laser
  shadows and the fall-off of the stripe's brightness with range do;
* the plane's **angle about the axis** ``angle0_deg`` at microstep 0 and the angle per microstep
  ``deg_per_microstep``: angle(m) = angle0_deg + m * deg_per_microstep.

Angle convention. Let ``a`` be the axis direction, ``down`` the unit vector of world -Z with its
component along ``a`` removed (the vertical direction seen across the axis) and
``ahead = down x a``. A plane at angle theta contains the axis and the in-plane direction
``b = cos(theta) down + sin(theta) ahead``: theta = 0 is the vertical plane through the axis and a
positive theta turns the fan's ray towards ``ahead``. With the axis along world +Y, ``ahead`` is
world +X, so the stripe on the floor lies at X = X_axis + h_L tan(theta) and moves to larger X as
the stepper advances (the far end of the task space, where the stripe moves fastest, is reached
last). The plane's unit normal is ``n = cos(theta) ahead - sin(theta) down`` (world +X, tilted up,
for the nominal axis) and the plane is ``n . X = d`` with ``d = n . axis_point_mm``; the signed
distance of a point to the plane is ``r sin(phi - theta)`` with ``(r, phi)`` its polar position
about the axis (:meth:`LaserGeometry.polar`).

World frame (SPEC.md): origin at the floor board's first inner corner, X along the board's first
row, Z up out of the floor; mm. The task space is X 0..1200 mm, Y 0..-500 mm.

The reference model of the thesis (A.24-A.30) lives elsewhere; this module is the exact model's
core: :meth:`LaserGeometry.ray_plane` meets a camera ray with the plane of a microstep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dozervision.errors import UserError

if TYPE_CHECKING:
    from dozervision.camera.model import CameraModel
    from dozervision.config import RigConfig

__all__ = [
    "LaserGeometry",
    "nominal_start_angle_deg",
    "stripe_orientation",
]

LASER_JSON_VERSION = 1


def _unit(v: tuple[float, ...] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(v, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(arr))
    if not math.isfinite(norm) or norm == 0.0:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {v!r}")
    # a unit vector is kept bit for bit, so a geometry survives a JSON round trip unchanged
    return arr if abs(norm - 1.0) < 1e-14 else arr / norm


@dataclass(frozen=True)
class LaserGeometry:
    """The exact scanner model: rotation axis, plane angle at microstep 0, angle per microstep.

    ``axis_point_mm``: the laser's emitting point on the stepper axis, world frame, mm.
    ``axis_dir``: direction of the axis, world frame (normalised on construction; must not be
    vertical). ``angle0_deg``: plane angle from vertical about the axis at microstep 0, deg (see
    the module docstring for the sign). ``deg_per_microstep``: deg per microstep (360/6400 on the
    reference rig; negative if the motor turns the other way).
    """

    axis_point_mm: tuple[float, float, float]
    axis_dir: tuple[float, float, float]
    angle0_deg: float
    deg_per_microstep: float = 360.0 / 6400.0

    def __post_init__(self) -> None:
        p = np.asarray(self.axis_point_mm, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            raise ValueError(f"axis_point_mm must be finite, got {self.axis_point_mm!r}")
        a = _unit(self.axis_dir, "axis_dir")
        if abs(a[2]) > 0.99:
            raise ValueError("the stepper axis must not be (nearly) vertical")
        if not (math.isfinite(self.angle0_deg) and math.isfinite(self.deg_per_microstep)):
            raise ValueError("angle0_deg and deg_per_microstep must be finite")
        if self.deg_per_microstep == 0.0:
            raise ValueError("deg_per_microstep must not be 0")
        object.__setattr__(self, "axis_point_mm", tuple(float(x) for x in p))
        object.__setattr__(self, "axis_dir", tuple(float(x) for x in a))
        object.__setattr__(self, "angle0_deg", float(self.angle0_deg))
        object.__setattr__(self, "deg_per_microstep", float(self.deg_per_microstep))

    # --- frames ---------------------------------------------------------------------------------
    @property
    def point(self) -> np.ndarray:
        """The axis point (laser apex), world mm, shape (3,)."""
        return np.array(self.axis_point_mm)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit vectors ``(a, down, ahead)``: the axis, the vertical across it, ``down x a``."""
        a = np.array(self.axis_dir)
        minus_z = np.array([0.0, 0.0, -1.0])
        down = minus_z - (minus_z @ a) * a
        down /= np.linalg.norm(down)
        ahead = np.cross(down, a)
        return a, down, ahead

    # --- angles ---------------------------------------------------------------------------------
    def angle_deg(self, microstep: float | np.ndarray) -> np.ndarray:
        """Plane angle from vertical (deg) at absolute stepper position(s) ``microstep``."""
        return self.angle0_deg + np.asarray(microstep, dtype=np.float64) * self.deg_per_microstep

    def microstep_at_angle(self, angle_deg: float | np.ndarray) -> np.ndarray:
        """The (fractional) microstep at which the plane has angle ``angle_deg`` (deg)."""
        return (np.asarray(angle_deg, dtype=np.float64) - self.angle0_deg) / self.deg_per_microstep

    # --- the plane ------------------------------------------------------------------------------
    def plane(self, microstep: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The laser plane ``n . X = d`` at ``microstep`` (any shape S): n (S + (3,)), d (S).

        ``n`` is the unit normal (pointing to the ``ahead`` side, world +X for the nominal
        axis); ``d`` in mm, world frame.
        """
        _, down, ahead = self.basis()
        th = np.radians(self.angle_deg(microstep))
        c, s = np.cos(th)[..., None], np.sin(th)[..., None]
        n = c * ahead - s * down
        d = n @ self.point
        return n, d

    def direction_in_plane(self, microstep: float | np.ndarray) -> np.ndarray:
        """The fan's central ray direction ``b`` (unit, world) at ``microstep``: S + (3,)."""
        _, down, ahead = self.basis()
        th = np.radians(self.angle_deg(microstep))
        return np.cos(th)[..., None] * down + np.sin(th)[..., None] * ahead

    def signed_distance(self, points_mm: np.ndarray, microstep: float | np.ndarray) -> np.ndarray:
        """Signed distance (mm) of world points (..., 3) to the plane of ``microstep``.

        ``microstep`` broadcasts against the points' leading shape; positive on the ``ahead``
        side (beyond the stripe, seen from the laser).
        """
        n, d = self.plane(microstep)
        return np.sum(np.asarray(points_mm, dtype=np.float64) * n, axis=-1) - d

    def polar(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Polar position of world points (..., 3) about the axis: (r mm, phi rad).

        ``r`` is the distance from the axis, ``phi`` the angle of the point about it measured
        like the plane angle (from ``down`` towards ``ahead``), in (-pi, pi]. A point lies on the
        plane of angle theta when phi = theta; its distance to that plane is r sin(phi - theta).
        """
        _, down, ahead = self.basis()
        rel = np.asarray(points_mm, dtype=np.float64) - self.point
        x_down = rel @ down
        x_ahead = rel @ ahead
        return np.hypot(x_down, x_ahead), np.arctan2(x_ahead, x_down)

    def ray_plane(
        self, origin_mm: np.ndarray, dirs: np.ndarray, microstep: float | np.ndarray
    ) -> np.ndarray:
        """Exact triangulation: where rays ``origin + s dirs`` (s > 0) meet the plane.

        ``origin_mm`` (3,) or (..., 3), ``dirs`` (..., 3) (need not be unit), ``microstep``
        broadcasting against the rays' leading shape. Returns world points (..., 3) in mm; NaN
        where a ray is parallel to the plane or meets it behind its origin.
        """
        o = np.asarray(origin_mm, dtype=np.float64)
        dv = np.asarray(dirs, dtype=np.float64)
        n, d = self.plane(microstep)
        denom = np.sum(dv * n, axis=-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (d - np.sum(o * n, axis=-1)) / denom
        s = np.where((np.abs(denom) > 1e-12) & (s > 0), s, np.nan)
        return o + s[..., None] * dv

    def floor_x(
        self, microstep: float | np.ndarray, y_mm: float | np.ndarray = 0.0,
        z_mm: float | np.ndarray = 0.0,
    ) -> np.ndarray:
        """World X (mm) where the plane of ``microstep`` crosses the line (Y = y_mm, Z = z_mm).

        On the floor (z = 0) this is the stripe's position along the task space; all arguments
        broadcast. NaN if the plane is parallel to X (never for a working rig).
        """
        n, d = self.plane(microstep)
        y = np.asarray(y_mm, dtype=np.float64)
        z = np.asarray(z_mm, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            x = (d - n[..., 1] * y - n[..., 2] * z) / n[..., 0]
        return np.where(np.abs(n[..., 0]) > 1e-12, x, np.nan)

    # --- construction ---------------------------------------------------------------------------
    @classmethod
    def from_rig(
        cls, rig: RigConfig | None = None, *, start_angle_deg: float | None = None,
        axis_y_mm: float | None = None,
    ) -> LaserGeometry:
        """The nominal geometry of a rig file: what it says the scanner is (the starting point
        of ``calibrate-laser``).

        The axis runs along world +Y at ``[laser] height_above_floor`` (h_L), at world X
        ``[laser] axis_x``, above the middle of the task space's width (Y = -width/2, where the
        fan's apex is taken to be) unless ``axis_y_mm`` is given. Of ``axis_x``,
        ``start_angle`` (theta0, at microstep 0) and ``start_stripe_x`` (where microstep 0's
        stripe meets the floor), those set to ``"auto"`` are derived from the others
        (:data:`dozervision.config.LASER_START_RULES`; stripe X = axis X + h_L tan(theta0)).
        Given one of the two positions alone, theta0 is the angle at which the rig's frame
        schedule (``[laser] frame_microsteps()``: 60 x 2 + 214 x 1 = 334 microsteps = 18.79 deg
        by default) sweeps exactly ``[task_space] scanned_length`` (1200 mm) on the floor,
        h_L (tan(theta0 + 18.79 deg) - tan(theta0)) = 1200 mm: theta0 = 46.37 deg. The packaged
        rig gives the stripe at X = 0, so the axis is at X = -1133 mm; the stripe then moves
        4.46 mm per frame at the start and 6.0 mm at the far end (A.6.2: < 7 mm).

        ``start_angle_deg``: this angle (deg) instead of the rig's, with the rig's axis X or
        stripe X (the axis X when both are given).
        """
        from dozervision.config import default_rig

        rig = rig or default_rig()
        las = rig.laser
        h = las.height_above_floor_mm
        step = las.microstep_deg
        theta0 = las.start_angle_deg if start_angle_deg is None else float(start_angle_deg)
        x_axis, x_stripe = las.axis_x_mm, las.start_stripe_x_mm
        if theta0 is None:
            if x_axis is not None and x_stripe is not None:
                theta0 = math.degrees(math.atan2(x_stripe - x_axis, h))
            else:
                ms = las.frame_microsteps()
                theta0 = nominal_start_angle_deg(h, (ms[-1] - ms[0]) * step,
                                                 rig.task_space.scanned_length_mm)
        if x_axis is None:
            if x_stripe is None:
                raise ValueError("the rig gives neither [laser] axis_x nor start_stripe_x")
            x_axis = x_stripe - h * math.tan(math.radians(theta0))
        y_axis = -rig.task_space.width_mm / 2.0 if axis_y_mm is None else float(axis_y_mm)
        return cls((x_axis, y_axis, h), (0.0, 1.0, 0.0), theta0, step)

    def describe(self) -> str:
        """One line: the axis's X and height, the angle at microstep 0 and where that stripe
        meets the floor (mm, deg, world frame)."""
        x, y, z = self.axis_point_mm
        stripe = float(self.floor_x(0.0, y))
        return (f"axis X {x:.1f} mm, {z:.1f} mm above the floor; {self.angle0_deg:.3f} deg at "
                f"microstep 0, its stripe at X {stripe:.1f} mm")

    # --- files ----------------------------------------------------------------------------------
    def to_json(self) -> dict:
        """Plain JSON: ``{"version", "axis_point_mm", "axis_dir", "angle0_deg",
        "deg_per_microstep"}`` (world frame, mm and deg)."""
        return {
            "version": LASER_JSON_VERSION,
            "axis_point_mm": list(self.axis_point_mm),
            "axis_dir": list(self.axis_dir),
            "angle0_deg": self.angle0_deg,
            "deg_per_microstep": self.deg_per_microstep,
        }

    @classmethod
    def from_json(cls, d: dict, source: str = "<laser geometry>") -> LaserGeometry:
        """Inverse of :meth:`to_json`; a bad document is a one-line :class:`UserError`."""
        keys = ("axis_point_mm", "axis_dir", "angle0_deg", "deg_per_microstep")
        if not isinstance(d, dict):
            raise UserError(f"{source}: laser geometry must be a JSON object")
        missing = [k for k in keys if k not in d]
        if missing:
            raise UserError(f"{source}: laser geometry lacks {', '.join(missing)}")
        try:
            return cls(tuple(d["axis_point_mm"]), tuple(d["axis_dir"]),
                       float(d["angle0_deg"]), float(d["deg_per_microstep"]))
        except (TypeError, ValueError) as exc:
            raise UserError(f"{source}: bad laser geometry: {exc}") from None


def nominal_start_angle_deg(height_mm: float, sweep_deg: float, length_mm: float) -> float:
    """Start angle (deg from vertical) at which a sweep of ``sweep_deg`` covers ``length_mm``.

    Solves h (tan(theta0 + sweep) - tan(theta0)) = length on the floor by bisection (the left
    side grows monotonically with theta0 on [0, 90 deg - sweep)).
    """
    if not (height_mm > 0 and 0 < sweep_deg < 90 and length_mm > 0):
        raise ValueError("need height > 0, 0 < sweep < 90 deg and length > 0")
    sw = math.radians(sweep_deg)

    def span(t: float) -> float:
        return height_mm * (math.tan(t + sw) - math.tan(t))

    lo, hi = 0.0, math.pi / 2 - sw - 1e-9
    if span(lo) >= length_mm:
        return 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if span(mid) < length_mm else (lo, mid)
    return math.degrees(0.5 * (lo + hi))


def stripe_orientation(
    geometry: LaserGeometry,
    camera: CameraModel,
    microsteps: np.ndarray | None = None,
    *,
    y_range_mm: tuple[float, float] = (-500.0, 0.0),
) -> str:
    """How the stripe runs in the image: ``"columns"`` or ``"rows"`` (the rig config's names).

    ``"columns"``: the stripe runs across the image columns (roughly horizontal), so there is one
    stripe position (a v) per image column; ``"rows"``: it runs down the rows (roughly
    vertical), one position (a u) per row. Decided from the floor line of the middle microstep of
    ``microsteps`` (default 0) across the task space's width ``y_range_mm`` (world Y, mm),
    projected with the camera's floor pose.
    """
    m = 0.0 if microsteps is None or len(microsteps) == 0 else float(np.median(microsteps))
    y = np.linspace(y_range_mm[0], y_range_mm[1], 9)
    x = geometry.floor_x(m, y, 0.0)
    uv = camera.world_to_pixel(np.stack([x, y, np.zeros_like(y)], axis=-1))
    du, dv = np.ptp(uv[:, 0]), np.ptp(uv[:, 1])
    return "columns" if du >= dv else "rows"
