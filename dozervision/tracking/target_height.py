"""Each target's height from its image, the pose corrected for it, and the pitch it implies.

The tracker fits every target's circle on one horizontal plane Z = h0 (the rig's target
height, :class:`~dozervision.tracking.targets.PlaneMapper`). A circle at another height h,
parallel to the floor, seen from the camera centre C and mapped onto Z = h0, is its image under
the homothety about C of ratio k = (C_z - h0) / (C_z - h): exact for a central projection
between parallel planes, whatever the lens (the mapper undoes it). So

* the circle's centre maps to the centre: the true centre is the mapped one moved back along
  its ray, ``C_xy + (c - C_xy) (C_z - h) / (C_z - h0)`` (:func:`centre_at_height`; the
  generalised A.10-A.16 at the height found);
* its radius scales by k: with the target's radius R, ``h = C_z - (C_z - h0) R / r``
  (:func:`height_from_radius`). A radius error dr moves h by (C_z - h) dr / r: 0.1 % of the
  radius is 2.2 mm of height 2.2 m under the camera, so R is each target's *effective* radius
  as this camera, lens and blur see it, calibrated on the bare floor (:func:`calibrate`).

**Tilted plates.** The robot's pitch tilts both plates, which breaks the homothety: a rim
point a forward of the centre is a sin(pitch) higher, so it lands further out along its ray.
To first order the mapped rim is the circle R k times the linear map
``n -> n + (cos(pitch) - 1) (n.f) f + sin(pitch) (n.f) d`` (f the heading's unit vector,
d = (c - C_xy) / (C_z - h0) the target's offset from the camera's foot point over the
distance). Its mean radius is R k (1 + cos(pitch)) / 2 + R k sin(pitch) (d.f) / 2 (600 mm off
the axis at 5 deg: +1.2 %, 26 mm of height if ignored), and its second harmonic, as a complex
amplitude of e^{2i theta}, is R k (sin(pitch) d f + (cos(pitch) - 1) f^2) / 2 (complex
products; :func:`rim_model`). So the rim points' mean radius *and* their elongation
(:func:`measure_rim`; the tracker's rim points are each edge profile's centroid of the fall,
``TargetFit.rim_plane``) measure height and pitch together: :func:`solve_frame` fits the
large target's height and the pitch (the small target's height follows, the robot being
rigid) to both targets' radii and elongations by weighted least squares. The tilted rim's
fitted centre also moves R^2 k sin(pitch) / (C_z - h) along the heading (0.08 mm at 6 deg),
which is taken off.

:class:`Track1D` smooths the large target's height and the pitch over frames: a
constant-velocity Kalman filter whose rate is bounded by the robot's speed
(:data:`MAX_SLOPE`) and pitch rate (:data:`MAX_PITCH_RATE_DEG_S`); :func:`update` is the
per-frame step the tracker calls.

Everything here is a pure function of its inputs; world frame of the rig (mm, Z up), angles
in degrees. The pitch is the thesis's phi (the rig's tilt sensor, A.5), positive = blade end
up: ``asin((z_b - z_c) / centre_to_blade)``.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = [
    "ASSUMED",
    "MEASURED",
    "UNKNOWN",
    "Calibration",
    "FrameHeights",
    "HeightModel",
    "HeightState",
    "Limits",
    "RimMeasure",
    "Track1D",
    "MapPrediction",
    "calibrate",
    "centre_at_height",
    "effective_radius",
    "fuse",
    "height_from_radius",
    "lost",
    "measure_rim",
    "measure_rims",
    "pitch_from_heights",
    "predict_from_map",
    "rim_model",
    "rim_shares",
    "solve_frame",
    "tilt_effect",
    "update",
]

#: where a pose's target heights come from (the POSE's HeightStatus, lower case)
UNKNOWN, ASSUMED, MEASURED = "unknown", "assumed", "measured"

#: steepest ground slope the robot drives on (rise over run): bounds the centre's climb rate
MAX_SLOPE = 0.2
#: fastest pitch change of the robot (deg/s): a track dropping off a stone
MAX_PITCH_RATE_DEG_S = 20.0
#: largest vertical acceleration of the large target (mm/s^2) and of the pitch (deg/s^2):
#: the filters' process noise
MAX_ACCEL_MM_S2 = 40.0
MAX_PITCH_ACCEL_DEG_S2 = 20.0
#: per-frame noise (1 sigma, mm on the fitting plane) of a target's mean edge radius and of
#: either part of its second harmonic: measured on the synthetic rig's flat "path" scene in
#: motion, where the edge's pixel phase changes (0.014-0.018 mm and 0.012-0.030 mm)
SIGMA_RADIUS_MM = 0.016
SIGMA_HARMONIC_MM = 0.022
#: an ellipse of semi-axes A (1 + e), A (1 - e) has the mean radius A (1 - ELLIPSE_MEAN e^2)
#: over its polar angle (the rim's second harmonic is A e): 0.02-0.03 % of a pitched plate's
#: radius at the synthetic climb's far end, 0.5 mm of height
ELLIPSE_MEAN = 0.75
#: frames on the bare floor that calibrate the effective radii by default
DEFAULT_CALIBRATION_FRAMES = 15
#: the map prediction's robot: its tracks touch the ground this far behind and ahead of the
#: large target (mm), over strips this long (mm) and ``robot.width`` wide; the targets stand
#: ``targets.height`` above the chassis line through the two contacts
CONTACT_HALF_MM = 100.0
CONTACT_STRIP_MM = 20.0
#: 1 sigma of a pre-pass map's mean height under a track's contact (mm): smooth material
SIGMA_MAP_MM = 0.5
#: the image and the map agree when within this many combined sigmas (else the image wins)
FUSE_GATE = 3.0
#: the image's height and pitch errors are never taken as smaller than this (mm, deg): the
#: rim's bias across the view, which the filter cannot see (the rms errors on the synthetic
#: climb: 0.60 mm and 0.117 deg)
IMAGE_FLOOR_MM = 0.6
IMAGE_FLOOR_DEG = 0.12


@dataclass(frozen=True)
class HeightModel:
    """What is fixed for a run: the camera centre (world mm), the plane the circles are fitted
    on (``plane_z_mm`` = h0), the rig's target height on the bare floor (``nominal_z_mm``),
    the distance between the two target centres (``centre_to_blade_mm``), the targets' nominal
    radii, how many posed frames calibrate the effective radii (``calibration_frames``; 0: the
    nominal radii are used as they are) and the filters' bounds."""

    camera_xyz_mm: tuple[float, float, float]
    plane_z_mm: float
    nominal_z_mm: float
    centre_to_blade_mm: float
    large_radius_mm: float
    small_radius_mm: float
    calibration_frames: int
    z_limits: Limits
    pitch_limits: Limits

    @classmethod
    def create(cls, camera_xyz_mm, plane_z_mm: float, nominal_z_mm: float,
               centre_to_blade_mm: float, large_diameter_mm: float, small_diameter_mm: float,
               max_speed_mm_s: float, calibration_frames: int = DEFAULT_CALIBRATION_FRAMES,
               ) -> HeightModel:
        """With the filters' bounds of a robot of ``max_speed_mm_s`` (rig [robot] max_speed):
        the centre climbs at most max_speed * :data:`MAX_SLOPE`, the pitch changes at most
        :data:`MAX_PITCH_RATE_DEG_S`."""
        return cls(tuple(float(v) for v in camera_xyz_mm), float(plane_z_mm),
                   float(nominal_z_mm), float(centre_to_blade_mm), large_diameter_mm / 2,
                   small_diameter_mm / 2, int(calibration_frames),
                   Limits(max_speed_mm_s * MAX_SLOPE, MAX_ACCEL_MM_S2),
                   Limits(MAX_PITCH_RATE_DEG_S, MAX_PITCH_ACCEL_DEG_S2))

    @property
    def camera_z_mm(self) -> float:
        return self.camera_xyz_mm[2]


@dataclass(frozen=True)
class Calibration:
    """Each target's effective radius (mm, at its true height), from ``frames`` frames."""

    large_radius_mm: float
    small_radius_mm: float
    frames: int


def height_from_radius(radius_mm, effective_radius_mm, camera_z_mm: float, plane_z_mm: float):
    """Height (mm) of a horizontal circle of radius ``effective_radius_mm`` whose image, mapped
    onto Z = ``plane_z_mm``, is a circle of ``radius_mm`` (homothety about the camera centre:
    r / R = (C_z - h0) / (C_z - h)). Scalars or arrays."""
    return camera_z_mm - (camera_z_mm - plane_z_mm) * np.divide(effective_radius_mm, radius_mm)


def effective_radius(radius_mm, z_mm, camera_z_mm: float, plane_z_mm: float):
    """The radius (mm) of a target at the known height ``z_mm`` whose mapped circle on
    Z = ``plane_z_mm`` has ``radius_mm``: the inverse of :func:`height_from_radius`."""
    return np.multiply(radius_mm, (camera_z_mm - np.asarray(z_mm)) / (camera_z_mm - plane_z_mm))


def centre_at_height(xy_mm, camera_xyz_mm, plane_z_mm: float, z_mm):
    """A point mapped onto Z = ``plane_z_mm`` at (x, y) moved along its camera ray to Z =
    ``z_mm`` (the ray-plane intersection at that height): (..., 2) mm."""
    c = np.asarray(camera_xyz_mm, dtype=np.float64)
    s = (c[2] - np.asarray(z_mm, dtype=np.float64)) / (c[2] - plane_z_mm)
    return c[:2] + (np.asarray(xy_mm, dtype=np.float64) - c[:2]) * np.asarray(s)[..., None]


def pitch_from_heights(z_c_mm: float, z_b_mm: float, centre_to_blade_mm: float) -> float:
    """The robot's pitch (deg, blade end up positive): asin((z_b - z_c) / centre_to_blade)."""
    return math.degrees(math.asin(max(-1.0, min(1.0, (z_b_mm - z_c_mm) / centre_to_blade_mm))))


# --- one frame -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class RimMeasure:
    """A target's edge points on Z = h0 reduced to what the heights need: the fitted centre
    (complex x + i y, mm), the mean radius (mm) and the second harmonic of the radius as a
    complex amplitude of e^{2i theta} (mm, world angles)."""

    centre: complex
    radius_mm: float
    harmonic: complex


def measure_rim(edge_xy: np.ndarray) -> RimMeasure:
    """:class:`RimMeasure` of a target's edge points (complex x + i y on Z = h0, mm) about
    their algebraic (Kasa) circle's centre, as the tracker fits it (targets._fit_circles)."""
    return measure_rims(np.asarray(edge_xy)[None, :])[0]


def measure_rims(edge_xy: np.ndarray, centres: np.ndarray | None = None,
                 weighted: bool = True) -> list[RimMeasure]:
    """:func:`measure_rim` of each row of ``edge_xy`` (n, P) at once (the same number of
    points per target: the common case of every profile clean): each operation here is one
    numpy call for all the targets. ``centres`` (n,) complex: the circles' centres when they
    are known already (the tracker's own fits on Z = h0), else each row's Kasa fit.

    About its centre, a rim's radius rho(theta) ~ a0 + Re(H e^{-2i theta}) (theta the points'
    world angle): a0 and H = 2 <(rho - a0) e^{2i theta}> are means over theta, each point
    weighted by its share of the angle (:func:`rim_shares`, the trapezoid rule): the
    tracker's 48 profiles are evenly spaced round the target's *image*, not round its rim on
    the plane, and a plain mean of a pitched plate's elongated rim seen off the axis mixes
    the elongation into the mean radius (-0.05 % at the synthetic climb's far end at -6 deg,
    1 mm of height). ``weighted`` False: plain means, as the tracker measures a level fit's
    rim (a circle on the plane, which the spacing does not bias). Subtracting a0 keeps a
    missing profile's share of the mean radius out of H.
    """
    z = np.asarray(edge_xy)
    if centres is None:
        centres = np.array([_kasa_centre(row) for row in z])
    q = z - centres[:, None]
    rho = np.abs(q)
    share = rim_shares(q / rho) if weighted else np.full(rho.shape, 1.0 / rho.shape[1])
    a0 = np.add.reduce(share * rho, axis=1)
    w = share * (rho - a0[:, None]) / (rho * rho)
    h = np.add.reduce(w * (q * q), axis=1) * 2.0
    return [RimMeasure(complex(centres[i]), float(a0[i]), complex(h[i]))
            for i in range(len(a0))]


def rim_shares(u: np.ndarray) -> np.ndarray:
    """Each rim point's share of its rim's angle: ``u`` (n, P) unit vectors e^{i theta} of
    points in order round their rims (the profiles' order; missing ones left out) -> (n, P)
    weights, each row summing to 1: half the angle between a point's two neighbours (the
    trapezoid rule over theta; a gap's angle goes to the points either side of it; a mirrored
    order gives the same weights)."""
    prev = np.empty_like(u)
    prev[:, 1:] = u[:, :-1]
    prev[:, 0] = u[:, -1]
    gap = np.angle(u * prev.conj())  # from each point's predecessor to it
    span = gap.copy()
    span[:, :-1] += gap[:, 1:]
    span[:, -1] += gap[:, 0]
    return span * (0.5 / np.add.reduce(gap, axis=1))[:, None]


def _kasa_centre(z: np.ndarray) -> complex:
    """The algebraic (Kasa) circle fit's centre of points z = x + i y: with q = z - mean,
    c = (A b - B conj(b)) / (A^2 - |B|^2), A = sum |q|^2, B = sum q^2, b = sum q |q|^2
    (as targets._fit_circles, without its outlier pass)."""
    mu = z.mean()
    q = z - mu
    qq = (q * q.conj()).real
    a, bq, b = qq.sum(), (q * q).sum(), (q * qq).sum()
    return complex(mu + (a * b - bq * b.conj()) / (a * a - abs(bq) ** 2))


def rim_model(radius_mm: float, k: float, sin_pitch: float, d: complex, heading_deg: float
              ) -> tuple[float, complex]:
    """First-order (mean radius, second harmonic) of a rim of ``radius_mm`` scaled by the
    homothety ratio ``k``, on a plate pitched by asin(``sin_pitch``), ``d`` = (c - C_xy) /
    (C_z - h0) as complex (see the module's text). The mean radius is the mean over the
    rim's angle, as :func:`measure_rims` measures it: an ellipse of semi-axes A (1 +- e) has
    a mean radius A (1 - 3 e^2 / 4) over its angle (:data:`ELLIPSE_MEAN`)."""
    f = cmath.exp(1j * math.radians(heading_deg))
    cos_p = math.sqrt(max(1.0 - sin_pitch * sin_pitch, 0.0))
    rk = radius_mm * k
    a0 = rk * (0.5 * (1.0 + cos_p) + 0.5 * sin_pitch * (d.real * f.real + d.imag * f.imag))
    h = rk * 0.5 * (sin_pitch * d * f + (cos_p - 1.0) * f * f)
    return a0 - ELLIPSE_MEAN * (h.real * h.real + h.imag * h.imag) / a0, h


@dataclass(frozen=True)
class FrameHeights:
    """One frame's heights: the large and small target's (mm), the pitch (deg), their 1 sigma
    (``sigma_z_mm``, ``sigma_pitch_deg``) and the targets' true centres (x, y) mm."""

    z_c_mm: float
    z_b_mm: float
    pitch_deg: float
    sigma_z_mm: float
    sigma_pitch_deg: float
    centre_c_mm: tuple[float, float]
    centre_b_mm: tuple[float, float]


def solve_frame(model: HeightModel, cal: Calibration, large: RimMeasure, small: RimMeasure,
                heading_deg: float, start: tuple[float, float] | None = None,
                iterations: int = 3) -> FrameHeights:
    """The large target's height and the pitch from one frame's rims, weighted least squares.

    The unknowns are z_c and s = sin(pitch), z_b = z_c + centre_to_blade s; the six
    measurements the two targets' mean radii (1 sigma :data:`SIGMA_RADIUS_MM`) and the real
    and imaginary parts of their second harmonics (:data:`SIGMA_HARMONIC_MM`), against
    :func:`rim_model` with the calibrated radii. Gauss-Newton with the model's analytic
    derivatives from ``start`` = (z_c mm, pitch deg) (default: the nominal height, level),
    in scalar arithmetic (tens of microseconds).
    """
    z, s, sig_z, sig_p = _solve(model, cal, large, small, heading_deg, start, iterations)
    z_b = z + model.centre_to_blade_mm * s
    cc = _true_centre(model, large.centre, cal.large_radius_mm, z, s, heading_deg)
    cb = _true_centre(model, small.centre, cal.small_radius_mm, z_b, s, heading_deg)
    return FrameHeights(z, z_b, math.degrees(math.asin(s)), sig_z, sig_p, cc, cb)


def _solve(model: HeightModel, cal: Calibration, large: RimMeasure, small: RimMeasure,
           heading_deg: float, start: tuple[float, float] | None, iterations: int
           ) -> tuple[float, float, float, float]:
    """:func:`solve_frame`'s fit alone: z_c (mm), sin(pitch) and their 1 sigma (mm, deg)."""
    cz, h0 = model.camera_z_mm, model.plane_z_mm
    c = complex(model.camera_xyz_mm[0], model.camera_xyz_mm[1])
    f = cmath.exp(1j * math.radians(heading_deg))
    ff = f * f
    # per target: measured radius and harmonic, R (C_z - h0), d.f, d f (complex), arm
    rims = []
    for rim, big_r, arm in ((large, cal.large_radius_mm, 0.0),
                            (small, cal.small_radius_mm, model.centre_to_blade_mm)):
        d = (rim.centre - c) / (cz - h0)
        rims.append((rim.radius_mm, rim.harmonic, big_r * (cz - h0),
                     d.real * f.real + d.imag * f.imag, d * f, arm))
    w_r, w_h = 1.0 / SIGMA_RADIUS_MM ** 2, 1.0 / SIGMA_HARMONIC_MM ** 2  # weights
    z, s = (model.nominal_z_mm, 0.0) if start is None else (
        start[0], math.sin(math.radians(start[1])))
    azz = azs = ass = 1.0
    for _ in range(iterations):
        cp = math.sqrt(1.0 - s * s)
        sc = s / cp
        azz = azs = ass = gz = gs = 0.0
        for r_m, h_m, br, dd, df, arm in rims:
            # the target's height z + arm s; k = (C_z - h0) / (C_z - height); first-order model
            inv = 1.0 / (cz - z - arm * s)
            rk = br * inv
            a0 = rk * (0.5 * (1.0 + cp) + 0.5 * s * dd)
            h = rk * 0.5 * (s * df + (cp - 1.0) * ff)
            # the mean over the rim's angle (rim_model; its derivatives, 2 % of these, left out)
            a0 -= ELLIPSE_MEAN * (h.real * h.real + h.imag * h.imag) / a0
            # Jacobian rows: d/dz = value / dist (k's derivative), d/ds
            ja, jh = a0 * inv, h * inv
            sa = rk * 0.5 * (dd - sc) + a0 * arm * inv
            sh = rk * 0.5 * (df - sc * ff) + h * (arm * inv)
            ra, rh = r_m - a0, h_m - h
            azz += w_r * ja * ja + w_h * (jh.real * jh.real + jh.imag * jh.imag)
            azs += w_r * ja * sa + w_h * (jh.real * sh.real + jh.imag * sh.imag)
            ass += w_r * sa * sa + w_h * (sh.real * sh.real + sh.imag * sh.imag)
            gz += w_r * ja * ra + w_h * (jh.real * rh.real + jh.imag * rh.imag)
            gs += w_r * sa * ra + w_h * (sh.real * rh.real + sh.imag * rh.imag)
        det = azz * ass - azs * azs
        z += (ass * gz - azs * gs) / det
        s = max(-0.5, min(0.5, s + (azz * gs - azs * gz) / det))
    det = azz * ass - azs * azs
    return (z, s, math.sqrt(ass / det),
            math.degrees(math.sqrt(azz / det) / math.sqrt(1.0 - s * s)))


def _true_centre(model: HeightModel, centre: complex, radius_mm: float, z_mm: float,
                 sin_pitch: float, heading_deg: float) -> tuple[float, float]:
    """A mapped circle centre (Z = h0) to the target's centre at height ``z_mm``: the tilted
    rim's centre shift R^2 k sin(pitch) / (C_z - z) along the heading taken off, then moved
    along the ray (:func:`centre_at_height`, in scalars)."""
    cz, h0 = model.camera_z_mm, model.plane_z_mm
    k = (cz - h0) / (cz - z_mm)
    shift = radius_mm * radius_mm * k * sin_pitch / (cz - z_mm)
    c = complex(model.camera_xyz_mm[0], model.camera_xyz_mm[1])
    p = c + (centre - shift * cmath.exp(1j * math.radians(heading_deg)) - c) / k
    return p.real, p.imag


def tilt_effect(model: HeightModel, centre_xyz_mm, radius_mm: float, heading_deg: float,
                pitch_deg: float) -> tuple[RimMeasure, RimMeasure]:
    """The exact rims of a disc, level and pitched: (level, tilted) :class:`RimMeasure`.

    The rim of a disc of ``radius_mm`` centred at ``centre_xyz_mm`` on a plate pitched by
    ``pitch_deg`` about the robot's lateral axis is projected from the camera centre onto
    Z = h0 point by point and measured as the tracker's rims are (:func:`measure_rim`); the
    level one is the same disc at zero pitch. For checking the first-order :func:`rim_model`
    and the centre shift (tests, docs/tracking.md).
    """
    out = []
    for p_deg in (0.0, pitch_deg):
        rim = _rim_points(centre_xyz_mm, radius_mm, heading_deg, p_deg)
        c = np.asarray(model.camera_xyz_mm, dtype=np.float64)
        s = (c[2] - model.plane_z_mm) / (c[2] - rim[:, 2])
        z = (c[0] + (rim[:, 0] - c[0]) * s) + 1j * (c[1] + (rim[:, 1] - c[1]) * s)
        out.append(measure_rim(z))
    return out[0], out[1]


def _rim_points(centre_xyz_mm, radius_mm: float, heading_deg: float, pitch_deg: float,
                n: int = 96) -> np.ndarray:
    hd, pr = math.radians(heading_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(pr) * math.cos(hd), math.cos(pr) * math.sin(hd), math.sin(pr)])
    lat = np.array([-math.sin(hd), math.cos(hd), 0.0])
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return (np.asarray(centre_xyz_mm, dtype=np.float64)
            + radius_mm * (np.cos(phi)[:, None] * fwd + np.sin(phi)[:, None] * lat))


def calibrate(model: HeightModel, large_radii_mm, small_radii_mm) -> Calibration:
    """Each target's effective radius from frames on the bare floor (the targets at the rig's
    height): the median over the frames of :func:`effective_radius` of the rims' mean radii
    (``large_radii_mm``, ``small_radii_mm``: one per frame)."""
    cz, h0, z0 = model.camera_z_mm, model.plane_z_mm, model.nominal_z_mm
    radii = []
    for r in (large_radii_mm, small_radii_mm):
        r = np.asarray(r, dtype=np.float64)
        if r.size == 0:
            raise ValueError("no frames to calibrate the target heights on")
        radii.append(float(np.median(effective_radius(r, z0, cz, h0))))
    return Calibration(radii[0], radii[1], int(np.size(large_radii_mm)))


# --- over frames ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """How fast a filtered quantity can change: its largest rate and acceleration (units/s,
    units/s^2); ``gate`` (sigmas): a measurement further than this from the prediction is an
    outlier, skipped (after ``max_skips`` in a row the filter restarts on the measurement)."""

    max_rate: float
    max_accel: float
    gate: float = 6.0
    max_skips: int = 3


@dataclass(frozen=True)
class Track1D:
    """A constant-velocity Kalman filter of one quantity: value, rate, covariance (var value,
    cov, var rate), the time (s) of its last frame and the outliers skipped since the last
    measurement it took."""

    value: float
    rate: float
    cov: tuple[float, float, float]
    t_s: float
    skips: int = 0

    @classmethod
    def start(cls, value: float, sigma: float, t_s: float, limits: Limits) -> Track1D:
        """A filter started on one measurement (rate 0 +- half its bound)."""
        return cls(value, 0.0, (sigma * sigma, 0.0, limits.max_rate ** 2 / 4.0), t_s)

    def step(self, value: float, sigma: float, t_s: float, limits: Limits) -> Track1D:
        """The filter after a measurement ``value`` (1 sigma ``sigma``) at ``t_s``: predicted at
        constant rate under white acceleration of ``max_accel``, corrected, the rate clipped."""
        dt = max(t_s - self.t_s, 0.0)
        pzz, pzv, pvv = self.cov
        q = limits.max_accel ** 2
        # F = [[1, dt], [0, 1]], Q = q [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]
        x = self.value + self.rate * dt
        pzz = pzz + 2 * dt * pzv + dt * dt * pvv + q * dt ** 4 / 4
        pzv = pzv + dt * pvv + q * dt ** 3 / 2
        pvv = pvv + q * dt * dt
        innovation = value - x
        s = pzz + sigma * sigma
        if innovation * innovation > limits.gate ** 2 * s:
            if self.skips + 1 >= limits.max_skips:
                return Track1D.start(value, sigma, t_s, limits)
            return replace(self, value=x, cov=(pzz, pzv, pvv), t_s=t_s, skips=self.skips + 1)
        # the correction (as :meth:`correct`, inline: this runs every frame)
        kx, kv = pzz / s, pzv / s
        rate = max(-limits.max_rate, min(limits.max_rate, self.rate + kv * innovation))
        return Track1D(x + kx * innovation, rate, ((1 - kx) * pzz, (1 - kx) * pzv, pvv - kv * pzv),
                       t_s)

    def correct(self, value: float, sigma: float, limits: Limits) -> Track1D | None:
        """The Kalman correction by a measurement at this filter's time; None when it is
        outside the gate. The rate stays within its bound."""
        pzz, pzv, pvv = self.cov
        s = pzz + sigma * sigma
        innovation = value - self.value
        if innovation * innovation > limits.gate ** 2 * s:
            return None
        kx, kv = pzz / s, pzv / s
        rate = max(-limits.max_rate, min(limits.max_rate, self.rate + kv * innovation))
        cov = ((1 - kx) * pzz, (1 - kx) * pzv, pvv - kv * pzv)
        return Track1D(self.value + kx * innovation, rate, cov, self.t_s)


@dataclass(frozen=True)
class HeightState:
    """What one frame hands the next: the calibration frames' mean radii so far (large,
    small), the :class:`Calibration` once there are enough, and the filters of the large
    target's height and of the pitch (None after a lost frame)."""

    samples: tuple[tuple[float, float], ...] = ()
    calibration: Calibration | None = None
    z_track: Track1D | None = None
    pitch_track: Track1D | None = None


def update(model: HeightModel, state: HeightState, large: RimMeasure, small: RimMeasure,
           heading_deg: float, t_s: float, predicted: MapPrediction | None = None,
           ) -> tuple[FrameHeights | None, HeightState]:
    """One posed frame: its filtered heights (None while calibrating: the robot stands on the
    bare floor at the rig's height) and the next state.

    The first ``model.calibration_frames`` posed frames calibrate (:func:`calibrate`); then
    every frame is solved (:func:`solve_frame`, from the filters' values), z_c and the pitch
    are filtered (:class:`Track1D`), and the centres are moved to the filtered heights.
    ``predicted``: the pre-pass map's heights at this pose (:func:`predict_from_map`),
    weighed against the filtered image's by their sigmas (:func:`fuse`) in what is reported;
    the filters themselves follow the image alone, so a map that no longer agrees with it
    (the material moved since the map was made) is never followed.
    """
    cal = state.calibration
    if cal is None:
        samples = state.samples + ((large.radius_mm, small.radius_mm),)
        if model.calibration_frames <= 0:
            cal = Calibration(model.large_radius_mm, model.small_radius_mm, 0)
        elif len(samples) < model.calibration_frames:
            return None, HeightState(samples)
        else:
            cal = calibrate(model, [a for a, _ in samples], [b for _, b in samples])
            return None, HeightState(samples, cal)
    zt, pt = state.z_track, state.pitch_track
    if zt is None or pt is None:
        z, s, sig_z, sig_p = _solve(model, cal, large, small, heading_deg, None, 3)
        zt = Track1D.start(z, sig_z, t_s, model.z_limits)
        pt = Track1D.start(math.degrees(math.asin(s)), sig_p, t_s, model.pitch_limits)
    else:
        z, s, sig_z, sig_p = _solve(model, cal, large, small, heading_deg, (zt.value, pt.value),
                                    1)
        zt = zt.step(z, sig_z, t_s, model.z_limits)
        pt = pt.step(math.degrees(math.asin(s)), sig_p, t_s, model.pitch_limits)
    z, sig_z = zt.value, max(math.sqrt(zt.cov[0]), IMAGE_FLOOR_MM)
    pitch, sig_p = pt.value, max(math.sqrt(pt.cov[0]), IMAGE_FLOOR_DEG)
    if predicted is not None:
        (z, sig_z), (pitch, sig_p) = fuse(
            (z, sig_z, predicted.z_c_mm, predicted.sigma_z_mm),
            (pitch, sig_p, predicted.pitch_deg, predicted.sigma_pitch_deg))
    s = math.sin(math.radians(pitch))
    z_b = z + model.centre_to_blade_mm * s
    out = FrameHeights(
        z, z_b, pitch, sig_z, sig_p,
        _true_centre(model, large.centre, cal.large_radius_mm, z, s, heading_deg),
        _true_centre(model, small.centre, cal.small_radius_mm, z_b, s, heading_deg))
    return out, HeightState(state.samples, cal, zt, pt)


@dataclass(frozen=True)
class MapPrediction:
    """The large target's height (mm) and the pitch (deg) the pre-pass map predicts under the
    tracks, with their 1 sigma."""

    z_c_mm: float
    pitch_deg: float
    sigma_z_mm: float
    sigma_pitch_deg: float


def predict_from_map(source, model: HeightModel, x_c_mm: float, y_c_mm: float,
                     heading_deg: float, robot_width_mm: float,
                     min_known_share: float = 0.5) -> MapPrediction | None:
    """What the pre-pass height map says the targets' heights are at a pose.

    ``source``: the map (a :class:`~dozervision.laser.heightmap.HeightMap` or its
    :func:`~dozervision.profile.variables.prepare`d tables). The tracks rest on the material:
    its mean heights g_r, g_f over strips :data:`CONTACT_STRIP_MM` long and
    ``robot_width_mm`` wide centred :data:`CONTACT_HALF_MM` behind and ahead of the large
    target (:func:`~dozervision.profile.variables.region_stats`, the profile variables'
    exact area means) lift the chassis line: z_c = targets.height + (g_r + g_f) / 2, pitch =
    atan2(g_f - g_r, 2 a). None where the map does not know both strips (less than
    ``min_known_share`` of either).
    """
    from dozervision.profile.variables import Rects, region_stats

    hd = math.radians(heading_deg)
    ux, uy, a = math.cos(hd), math.sin(hd), CONTACT_HALF_MM
    rects = Rects(np.array([x_c_mm - a * ux, x_c_mm + a * ux]),
                  np.array([y_c_mm - a * uy, y_c_mm + a * uy]), np.full(2, ux), np.full(2, uy),
                  np.full(2, CONTACT_STRIP_MM / 2), np.full(2, robot_width_mm / 2))
    stats = region_stats(source, rects)
    if not (np.all(stats.known_share >= min_known_share) and np.all(np.isfinite(stats.mean_mm))):
        return None
    rear, front = (float(v) for v in stats.mean_mm)
    sig_p = math.degrees(math.sqrt(2.0) * SIGMA_MAP_MM / (2 * a))
    return MapPrediction(model.nominal_z_mm + 0.5 * (rear + front),
                         math.degrees(math.atan2(front - rear, 2 * a)),
                         SIGMA_MAP_MM / math.sqrt(2.0), sig_p)


def fuse(*pairs: tuple[float, float, float, float], gate: float = FUSE_GATE
         ) -> list[tuple[float, float]]:
    """The image's and the map's estimates of each quantity, (image, sigma, map, sigma) each,
    combined by inverse-variance weights: [(value, sigma), ...]. When any of them disagree by
    more than ``gate`` times their combined sigma, the map is out of date there and every
    quantity keeps the image's value."""
    if any((m - i) ** 2 > gate * gate * (si * si + sm * sm) for i, si, m, sm in pairs):
        return [(i, si) for i, si, _, _ in pairs]
    out = []
    for i, si, m, sm in pairs:
        wi, wm = 1.0 / (si * si), 1.0 / (sm * sm)
        out.append(((wi * i + wm * m) / (wi + wm), math.sqrt(1.0 / (wi + wm))))
    return out


def lost(state: HeightState) -> HeightState:
    """The state after a lost frame: the calibration kept, the filters restarted."""
    if state.z_track is None:
        return state
    return HeightState(state.samples, state.calibration)
