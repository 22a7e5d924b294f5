"""The reference rig's triangulation model (A.24-A.30, SPEC pipeline 4) and its calibration.

The model
---------
The line laser sits at height ``h_L`` above the floor (the reference surface) and turns about a
horizontal axis; at one stepper position its sheet meets the floor along the reference line, a
horizontal distance ``d_B,ref`` from the foot of the laser (the point of the floor under the
axis), and meets a surface of height ``a`` a distance ``d_B`` from the foot. The camera sees the
stripe on that surface displaced by ``c'`` px from the reference line, along the image axis in
which the stripe moves as the laser turns (:func:`dozervision.laser.stripe.offsets`). The thesis
writes, with ``M`` the magnification in mm of task space per image px:

* A.24: ``c = M c'``, the displacement in the task space;
* A.25: ``d_B,ref - d_B = M c' cos(alpha) / sin(beta)``: the ratio of the two angles of the
  triangle of Fig. A.10 turns the displacement seen by the camera into the horizontal shift of
  the stripe along the task space;
* A.26: ``a = M c' (cos(alpha) / sin(beta)) h_L / d_B,ref``: similar triangles (the sheet drops
  ``h_L`` over ``d_B,ref``, so it drops ``a`` over ``d_B,ref - d_B``).

Neither ``d_B,ref`` nor the angle ratio is known a priori; both change as the laser turns, so
the thesis calibrated them as functions of the reference line's image position ``p`` (px, the
reference line's position along the same image axis as ``c'``; A.6.3, Figs. A.12, A.13):

* ``d_B,ref(p)`` from stripe positions measured in the task space (Fig. A.12): here a
  polynomial fitted to (p, d_B,ref) pairs, which the caller measures or derives from the scan
  camera's floor calibration (:func:`floor_distance_mm`);
* A.27: ``h_uncal = M c' h_L / d_B,ref(p)``, the height with the ratio set to 1;
* A.28: the relative error ``f(p) = (h_known - h_uncal) / h_known`` on objects of known height,
  fitted as a linear function of ``p`` (Fig. A.13);
* A.29, A.30: hence ``h = h_uncal / (1 - f(p))`` and ``cos(alpha) / sin(beta) = 1 / (1 - f(p))``.

So the height is ``c'`` times a gain ``G(p) = M h_L / (d_B,ref(p) (1 - f(p)))`` mm/px that
depends only on where the reference line lies in the image. ``M`` (a constant, by default the
slope ``|d d_B,ref / dp|`` of the d_B,ref calibration, i.e. mm of task space per px along the
scan axis at the middle of the calibrated range) and ``h_L`` only set the scale that ``f``
corrects; errors in them, or in ``d_B,ref``, are absorbed by ``f`` as far as its polynomial can
follow them.

What it leaves out (why the exact ray-plane model of :mod:`dozervision.laser.triangulation` is the
default): the gain changes along the stripe as well (lens distortion, perspective, an axis not
quite square to the task space), which a function of ``p`` alone cannot follow (the optional
``line_degree`` adds an additive term in the point's line index, beyond the thesis); and it is
linear in ``c'`` while the true relation is not: a raised point is nearer the camera, so its
image displacement grows like ``1 / (1 - h / Z_camera)`` (about 1 % at 25 mm with the scan camera
2.35 m up, 6 % at 60 mm with a camera 1 m up). A fit over objects of several heights splits that
curvature between them. ``tests/test_reference_model.py`` measures both on the synthetic rig
(``python tests/test_reference_model.py`` prints the figures). There, calibrated on one
rendered four-bar scan and validated on another: the thesis's form (f linear in p) 0.11 mm
mean absolute error on the bar tops (thesis: 0.26 mm), ``f_degree=2`` 0.075 mm, the exact
ray-plane model with the true geometry 0.058 mm on the same stripe points. The bars sample four
strips of the width only: over the whole width (exact planes) the same calibrations give
0.22 mm and 0.08 mm at 25.4 mm, and every form is > 1 mm off at 60 mm (the curvature above).
Calibrated at one height h0, the relative error at h is (h - h0) / (Z_camera - h) to < 0.1 %.
Prefer ``f_degree=2``; use ``line_degree`` only with objects of several heights at several
positions along the stripe (with the four bars, height and position go together).

Calibrating
-----------
:func:`fit_reference_model` takes points already assigned to known heights;
:func:`fit_from_known_heights` takes whole stripes (c', p per image) and only the list of known
heights, assigns the points itself (first by the uncalibrated A.27 height, then by the fitted
model) and on the synthetic four-bar scan reaches the same error as a truth-selected fit.

Calibration file (JSON, :meth:`ReferenceModel.to_json`; see :data:`JSON_KEYS`)
----------------------------------------------------------------------------
``{"format": "dozervision-reference-model", "version": 1, "h_l_mm": ..., "m_mm_per_px": ...,
"c_sign": -1, "orientation": "rows", "d_bref": {poly}, "f": {poly}, "f_line": {poly} | null,
"fit": {...}}`` where a ``{poly}`` is ``{"coef": [...], "centre_px": ..., "scale_px": ...}``,
the value ``numpy.polyval(coef, (x - centre_px) / scale_px)``, coefficients highest power first.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "JSON_FORMAT",
    "JSON_KEYS",
    "Observation",
    "Poly1D",
    "ReferenceModel",
    "assign_known_heights",
    "fit_from_known_heights",
    "fit_reference_model",
    "floor_distance_mm",
    "floor_line",
    "height_mm",
    "load_reference_model",
    "provisional_model",
    "raised_surface_sign",
    "save_reference_model",
    "scan_floor_lines",
    "stripe_points",
]

JSON_FORMAT = "dozervision-reference-model"
JSON_VERSION = 1

JSON_KEYS: dict[str, str] = {
    "format": f'"{JSON_FORMAT}"',
    "version": f"{JSON_VERSION} (files of a newer version are refused)",
    "h_l_mm": "h_L, height of the laser axis above the floor, mm (A.26)",
    "m_mm_per_px": "M, magnification, mm of task space per px of c' (A.24), > 0",
    "c_sign": "+1 or -1: sign of c' for a raised surface (the side the stripe moves to)",
    "orientation": '"rows" or "columns" (the stripe extraction\'s), or null: informational',
    "d_bref": "{poly}: d_B,ref(p), horizontal distance laser foot -> reference line, mm, "
              "of the reference line's image position p, px (Fig. A.12)",
    "f": "{poly}: f(p), the relative height error with the ratio set to 1 (A.28); "
         "cos a / sin b = 1 / (1 - f) (A.30)",
    "f_line": "{poly} or null: an additive term of f in the point's line index, px "
              "(not in the thesis; null = the thesis's model)",
    "fit": "diagnostics of the calibration: n_points, n_used, rms_mm, mean_abs_mm, "
           "heights_mm (informational, may be {})",
}
"""The keys of a reference-model calibration file and what each holds (units)."""


# --------------------------------------------------------------------------------------------
# Polynomials


@dataclass(frozen=True)
class Poly1D:
    """``polyval(coef, (x - centre_px) / scale_px)``: a polynomial of an image coordinate, px.

    ``coef`` highest power first (numpy's order); the value's unit is the caller's (mm for
    d_B,ref, a fraction for f). The normalisation keeps the fit well conditioned.
    """

    coef: tuple[float, ...]
    centre_px: float = 0.0
    scale_px: float = 1.0

    def __post_init__(self) -> None:
        coef = tuple(float(c) for c in self.coef)
        if not coef or not all(math.isfinite(c) for c in coef):
            raise ValueError(f"polynomial coefficients must be finite and non-empty: {self.coef}")
        if not (math.isfinite(self.centre_px) and math.isfinite(self.scale_px)
                and self.scale_px > 0):
            raise ValueError("centre_px must be finite and scale_px finite and > 0")
        object.__setattr__(self, "coef", coef)
        object.__setattr__(self, "centre_px", float(self.centre_px))
        object.__setattr__(self, "scale_px", float(self.scale_px))

    @property
    def degree(self) -> int:
        return len(self.coef) - 1

    def __call__(self, x: np.ndarray | float) -> np.ndarray:
        t = (np.asarray(x, dtype=np.float64) - self.centre_px) / self.scale_px
        return np.polyval(self.coef, t)

    def derivative(self, x: np.ndarray | float) -> np.ndarray:
        """d value / dx, value units per px."""
        if self.degree == 0:
            return np.zeros(np.shape(x))
        t = (np.asarray(x, dtype=np.float64) - self.centre_px) / self.scale_px
        return np.polyval(np.polyder(self.coef), t) / self.scale_px

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, degree: int) -> Poly1D:
        """Least-squares polynomial of ``degree`` through (x px, y) samples."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        ok = np.isfinite(x) & np.isfinite(y)
        x, y = x[ok], y[ok]
        if x.size < degree + 1:
            raise ValueError(f"{x.size} samples: too few for a degree-{degree} polynomial")
        centre, scale = _norm(x)
        coef = np.polyfit((x - centre) / scale, y, degree)
        return cls(tuple(coef), centre, scale)

    def to_json(self) -> dict:
        return {"coef": list(self.coef), "centre_px": self.centre_px, "scale_px": self.scale_px}

    @classmethod
    def from_json(cls, d: Any, where: str = "poly") -> Poly1D:
        if not isinstance(d, dict) or "coef" not in d:
            raise ValueError(f"{where}: expected an object with coef, centre_px, scale_px")
        try:
            return cls(tuple(float(c) for c in d["coef"]), float(d.get("centre_px", 0.0)),
                       float(d.get("scale_px", 1.0)))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


def _norm(x: np.ndarray) -> tuple[float, float]:
    """Centre and half-range (>= 1) of samples x, px."""
    lo, hi = float(np.min(x)), float(np.max(x))
    return 0.5 * (lo + hi), max(0.5 * (hi - lo), 1.0)


# --------------------------------------------------------------------------------------------
# The model


@dataclass(frozen=True)
class ReferenceModel:
    """A calibrated reference model (A.24-A.30): see the module docstring.

    - ``h_l_mm``: h_L, the laser axis's height above the floor, mm.
    - ``m_mm_per_px``: M, mm of task space per px of c' (> 0).
    - ``c_sign``: +1 or -1, the sign of c' for a raised surface (on the synthetic rig the stripe
      moves towards the laser, to smaller u: -1).
    - ``d_bref``: d_B,ref(p), mm, of the reference line's image position p, px.
    - ``f``: f(p) of A.28 (dimensionless); ``f_line``: optional additive term of f in the
      point's line index (px), None for the thesis's model.
    - ``orientation``: the stripe orientation c' and p were measured in (informational).
    - ``fit``: calibration diagnostics (n_points, n_used, rms_mm, mean_abs_mm, heights_mm).
    """

    h_l_mm: float
    m_mm_per_px: float
    d_bref: Poly1D
    f: Poly1D
    c_sign: int = 1
    f_line: Poly1D | None = None
    orientation: str | None = None
    fit: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.h_l_mm) and self.h_l_mm > 0):
            raise ValueError(f"h_l_mm must be > 0, got {self.h_l_mm}")
        if not (math.isfinite(self.m_mm_per_px) and self.m_mm_per_px > 0):
            raise ValueError(f"m_mm_per_px must be > 0, got {self.m_mm_per_px}")
        if self.c_sign not in (1, -1):
            raise ValueError(f"c_sign must be +1 or -1, got {self.c_sign}")
        if self.orientation not in (None, "rows", "columns"):
            raise ValueError(f"orientation must be 'rows', 'columns' or None, got "
                             f"{self.orientation!r}")
        object.__setattr__(self, "h_l_mm", float(self.h_l_mm))
        object.__setattr__(self, "m_mm_per_px", float(self.m_mm_per_px))
        object.__setattr__(self, "c_sign", int(self.c_sign))

    # --- the calibrated functions ---------------------------------------------------------------
    def d_bref_mm(self, ref_position_px: np.ndarray | float) -> np.ndarray:
        """d_B,ref (mm) at reference-line image positions ``ref_position_px`` (px)."""
        return self.d_bref(ref_position_px)

    def f_value(self, ref_position_px: np.ndarray | float,
                line_px: np.ndarray | float | None = None) -> np.ndarray:
        """f of A.28 at the reference position(s) (and line index, if ``f_line`` is set)."""
        f = self.f(ref_position_px)
        if self.f_line is not None:
            if line_px is None:
                raise ValueError("this model has a line term: give line_px")
            f = f + self.f_line(line_px)
        return f

    def ratio(self, ref_position_px: np.ndarray | float,
              line_px: np.ndarray | float | None = None) -> np.ndarray:
        """cos(alpha) / sin(beta) = 1 / (1 - f) (A.30), dimensionless."""
        return 1.0 / (1.0 - self.f_value(ref_position_px, line_px))

    def gain_mm_per_px(self, ref_position_px: np.ndarray | float,
                       line_px: np.ndarray | float | None = None) -> np.ndarray:
        """Height per px of c' (mm/px), signed like ``c_sign``: ``M ratio h_L / d_B,ref``."""
        return (self.c_sign * self.m_mm_per_px * self.ratio(ref_position_px, line_px)
                * self.h_l_mm / self.d_bref(ref_position_px))

    # --- files ----------------------------------------------------------------------------------
    def to_json(self) -> dict:
        """The calibration as a JSON-able dict (keys: :data:`JSON_KEYS`)."""
        return {
            "format": JSON_FORMAT,
            "version": JSON_VERSION,
            "h_l_mm": self.h_l_mm,
            "m_mm_per_px": self.m_mm_per_px,
            "c_sign": self.c_sign,
            "orientation": self.orientation,
            "d_bref": self.d_bref.to_json(),
            "f": self.f.to_json(),
            "f_line": None if self.f_line is None else self.f_line.to_json(),
            "fit": _jsonable(self.fit),
        }

    @classmethod
    def from_json(cls, d: Any, source: str = "<reference model>") -> ReferenceModel:
        """Inverse of :meth:`to_json`; ValueError naming ``source`` on a malformed document."""
        if not isinstance(d, dict):
            raise ValueError(f"{source}: not a JSON object")
        if d.get("format") != JSON_FORMAT:
            raise ValueError(f"{source}: not a reference-model calibration (format "
                             f"{d.get('format')!r})")
        try:
            version = int(d.get("version", 0))
        except (TypeError, ValueError):
            raise ValueError(f"{source}: bad version {d.get('version')!r}") from None
        if version > JSON_VERSION or version < 1:
            raise ValueError(f"{source}: version {version} not supported (this reads "
                             f"{JSON_VERSION})")
        for key in ("h_l_mm", "m_mm_per_px", "d_bref", "f"):
            if key not in d:
                raise ValueError(f"{source}: missing key {key!r}")
        try:
            return cls(
                h_l_mm=float(d["h_l_mm"]), m_mm_per_px=float(d["m_mm_per_px"]),
                d_bref=Poly1D.from_json(d["d_bref"], f"{source}: d_bref"),
                f=Poly1D.from_json(d["f"], f"{source}: f"),
                c_sign=int(d.get("c_sign", 1)),
                f_line=(None if d.get("f_line") is None
                        else Poly1D.from_json(d["f_line"], f"{source}: f_line")),
                orientation=d.get("orientation"),
                fit=dict(d.get("fit") or {}),
            )
        except (TypeError, ValueError) as exc:
            msg = str(exc)
            raise ValueError(msg if msg.startswith(source) else f"{source}: {msg}") from None


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save_reference_model(model: ReferenceModel, path: str | os.PathLike) -> Path:
    """Write ``model`` as JSON to ``path`` (:mod:`dozervision.laser.laser_files`); returns the
    path."""
    from dozervision.laser.laser_files import write_laser_file

    return write_laser_file(model.to_json(), path)


def load_reference_model(path: str | os.PathLike) -> ReferenceModel:
    """Read a calibration written by :func:`save_reference_model`; ValueError naming the file."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not JSON ({exc.msg}, line {exc.lineno})") from None
    return ReferenceModel.from_json(doc, str(p))


# --------------------------------------------------------------------------------------------
# Heights


def height_mm(
    c_prime_px: np.ndarray | float,
    ref_position_px: np.ndarray | float,
    model: ReferenceModel,
    line_px: np.ndarray | float | None = None,
) -> np.ndarray:
    """Heights (mm) above the floor from the stripe offsets c' (px), A.26 with A.30.

    ``a = M c' (cos a / sin b)(p) h_L / d_B,ref(p)``, ``p = ref_position_px``: the reference
    line's image position (px) at each point (e.g. ``line.position_at(lines)`` of
    :class:`dozervision.laser.stripe.ReferenceLine`, or one value per image). ``line_px``: each
    point's line index, needed only by models with a line term. All arguments broadcast; NaN in
    gives NaN out.
    """
    c = np.asarray(c_prime_px, dtype=np.float64)
    return c * model.gain_mm_per_px(ref_position_px, line_px)


def floor_line(stripe: Any, *, degree: int = 2) -> Any:
    """The stripe's reference line on the floor (:func:`dozervision.laser.stripe.
    fit_reference_line`, robust, of ``degree``: the bare floor is most of every stripe, stones
    are its outliers), or None when too few of its points are left to fit one."""
    from dozervision.laser.stripe import fit_reference_line

    try:
        return fit_reference_line(stripe, degree=degree)
    except ValueError:
        return None


def scan_floor_lines(
    scan: Any, orientation: str, *, line_degree: int = 2, **extract_kw: Any,
) -> Iterator[tuple[Any, Any]]:
    """Per frame of a :class:`~dozervision.laser.scandir.Scan`, in order: its stripe over whole
    image lines (no laser planes bound a search band in this model; laser-off image
    subtracted, ``extract_kw`` to :func:`~dozervision.laser.stripe.extract_stripe`) and its
    :func:`floor_line` (None when it has none): the reference model's input, for its
    calibration and for its heights alike."""
    from dozervision.laser.stripe import extract_stripe

    off = scan.load_laser_off()
    for fr in scan.frames:
        s = extract_stripe(scan.load_frame(fr), off, orientation=orientation, **extract_kw)
        yield s, floor_line(s, degree=line_degree)


def stripe_points(
    stripe: Any, model: ReferenceModel, camera: Any, *, line_degree: int = 2,
    line: Any = None,
) -> np.ndarray:
    """World points (N, 3) mm of one image's stripe with the reference model.

    The reference line is ``line`` or else fitted to the stripe (:func:`floor_line`, degree
    ``line_degree``), each point's height is A.26 with A.30 (:func:`height_mm`), and its world
    X, Y are where its pixel's ray meets the plane Z = that height (the camera's floor pose:
    the reference model itself gives heights only). One row per valid line of ``stripe`` (its
    ``points_uv()`` order); an image whose stripe has no floor line to fit gives no points.
    """
    from dozervision.laser.stripe import offsets

    uv = stripe.points_uv()
    if len(uv) == 0:
        return np.empty((0, 3))
    line = line if line is not None else floor_line(stripe, degree=line_degree)
    if line is None:
        return np.empty((0, 3))
    lines = np.flatnonzero(stripe.valid).astype(np.float64)
    c = offsets(stripe, line)[stripe.valid]
    z = height_mm(c, line.position_at(lines), model,
                  lines if model.f_line is not None else None)
    return camera.pixel_to_world(uv, z)


def raised_surface_sign(camera: Any, laser: Any, orientation: str, h_mm: float,
                        microstep: float) -> int:
    """The side (+1/-1 along the stripe's search axis) a surface ``h_mm`` high moves the
    stripe to: the sign of c' for raised material (``c_sign``), from a nominal
    :class:`~dozervision.laser.plane.LaserGeometry` at ``microstep``, in the middle of the task
    space's width (the axis point's Y)."""
    ms = float(microstep)
    y = np.array([laser.axis_point_mm[1]])
    p0 = camera.world_to_pixel(np.stack([laser.floor_x(ms, y, 0.0), y, [0.0]], 1))
    p1 = camera.world_to_pixel(np.stack([laser.floor_x(ms, y, h_mm), y, [h_mm]], 1))
    axis = 0 if orientation == "rows" else 1
    return 1 if float(p1[0, axis] - p0[0, axis]) > 0 else -1


def floor_distance_mm(
    camera: Any,
    uv_px: np.ndarray,
    axis_point_mm: Sequence[float],
    axis_dir: Sequence[float] = (0.0, 1.0, 0.0),
) -> np.ndarray:
    """d_B,ref samples: horizontal distance (mm) from the laser's foot line to floor pixels.

    ``camera``: a :class:`~.CameraModel` with a floor pose; ``uv_px`` (..., 2)
    pixels of the reference line; ``axis_point_mm`` a point of the stepper axis and
    ``axis_dir`` its direction (world; only the horizontal part is used: the foot line is the
    axis's vertical projection on the floor). The rig's nominal values suffice: the f fit of
    :func:`fit_reference_model` absorbs a smooth error of d_B,ref.
    """
    pts = camera.pixel_to_world(np.asarray(uv_px, dtype=np.float64), 0.0)
    a = np.asarray(axis_dir, dtype=np.float64)[:2]
    norm = float(np.hypot(*a))
    if norm < 1e-9:
        raise ValueError("the laser axis must not be vertical")
    a = a / norm
    rel = pts[..., :2] - np.asarray(axis_point_mm, dtype=np.float64)[:2]
    return np.abs(rel[..., 0] * a[1] - rel[..., 1] * a[0])


# --------------------------------------------------------------------------------------------
# Calibration


Observation = tuple
"""One image's (or any group's) calibration points: ``(c_prime_px, ref_position_px,
known_height_mm)`` or ``(c_prime_px, ref_position_px, known_height_mm, line_px)``; arrays that
broadcast against each other (a scalar height for a whole object, say)."""


def _stack(observations: Sequence[Observation]) -> tuple[np.ndarray, ...]:
    cs, ps, hs, ls = [], [], [], []
    has_line = None
    for k, ob in enumerate(observations):
        if len(ob) not in (3, 4):
            raise ValueError(f"observation {k}: expected (c', p, h) or (c', p, h, line)")
        line = ob[3] if len(ob) == 4 else None
        if has_line is None:
            has_line = line is not None
        elif has_line != (line is not None):
            raise ValueError("give the line index in every observation or in none")
        arrs = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in
                                     (ob[0], ob[1], ob[2]) + ((line,) if has_line else ())))
        cs.append(arrs[0].ravel())
        ps.append(arrs[1].ravel())
        hs.append(arrs[2].ravel())
        if has_line:
            ls.append(arrs[3].ravel())
    if not cs:
        raise ValueError("no observations")
    c, p, h = np.concatenate(cs), np.concatenate(ps), np.concatenate(hs)
    line = np.concatenate(ls) if has_line else None
    return c, p, h, line


def _default_h_l_mm(h_l_mm: float | None) -> float:
    """h_L, mm: as given, else the packaged rig's ``[laser] height_above_floor``."""
    if h_l_mm is not None:
        return float(h_l_mm)
    from dozervision.config import default_rig

    return default_rig().laser.height_above_floor_mm


def _usable(observations: Sequence[Observation], n_coef: int, line_degree: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The observations' finite points of positive known height: (c', p, h, line or None)."""
    c, p, h, line = _stack(observations)
    ok = np.isfinite(c) & np.isfinite(p) & np.isfinite(h) & (h > 0)
    if line is not None:
        ok &= np.isfinite(line)
    if line_degree > 0 and line is None:
        raise ValueError("line_degree > 0 needs the line index in the observations")
    if ok.sum() < n_coef + 1:
        raise ValueError(f"{int(ok.sum())} usable points of known height: too few")
    return c[ok], p[ok], h[ok], (None if line is None else line[ok])


@dataclass(frozen=True, eq=False)
class _FDesign:
    """The linear least-squares problem for f's coefficients: ``design @ coef ~ target``,
    rows weighted by ``w``; ``p_norm`` and ``line_norm`` (centre, scale) of the two
    polynomials' variables."""

    design: np.ndarray
    target: np.ndarray
    w: np.ndarray
    p_norm: tuple[float, float]
    line_norm: tuple[float, float]


def _f_design(p: np.ndarray, h: np.ndarray, h_uncal: np.ndarray, line: np.ndarray | None,
              f_degree: int, line_degree: int, weighting: str) -> _FDesign:
    """``h_known f = h_known - h_uncal`` (A.28-A.29 rearranged), linear in f's coefficients:
    a polynomial in p, plus one in the line index without constant if ``line_degree`` > 0."""
    pc, ps = _norm(p)
    cols = [np.vander((p - pc) / ps, f_degree + 1)]
    lc = ls = 0.0
    if line_degree > 0:
        lc, ls = _norm(line)
        cols.append(np.vander((line - lc) / ls, line_degree + 1)[:, :-1])  # no constant
    if weighting not in ("height", "relative"):
        raise ValueError(f"weighting must be 'height' or 'relative', got {weighting!r}")
    w = h if weighting == "height" else np.ones_like(h)
    design = np.concatenate(cols, axis=1) * w[:, None]
    target = (h - h_uncal) * (w / h)
    return _FDesign(design, target, w, (pc, ps), (lc, ls))


def _trimmed_solve(fd: _FDesign, h: np.ndarray, h_uncal: np.ndarray, n_coef: int,
                   trim: float | None, iterations: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least squares, then drop points beyond ``trim`` robust sd of height residual and repeat
    (up to ``iterations`` times): (coefficients, points used, height residuals mm)."""
    use = np.ones(h.size, bool)
    coef = np.zeros(fd.design.shape[1])
    for _ in range((max(int(iterations), 0) if trim is not None else 0) + 1):
        if use.sum() < n_coef + 1:
            raise ValueError("too few points left after trimming outliers")
        coef = np.linalg.lstsq(fd.design[use], fd.target[use], rcond=None)[0]
        f_all = fd.design @ coef / fd.w
        resid = h_uncal / (1.0 - f_all) - h
        med = np.median(resid[use])
        sd = max(1.4826 * float(np.median(np.abs(resid[use] - med))), 0.05)
        new = np.abs(resid - med) <= (trim if trim is not None else np.inf) * sd
        if trim is None or np.array_equal(new, use):
            break
        use = new
    return coef, use, resid


def fit_reference_model(
    observations: Sequence[Observation],
    *,
    d_bref: Poly1D | tuple[np.ndarray, np.ndarray],
    h_l_mm: float | None = None,
    m_mm_per_px: float | None = None,
    d_bref_degree: int = 1,
    f_degree: int = 1,
    line_degree: int = 0,
    orientation: str | None = None,
    trim: float | None = 4.0,
    iterations: int = 3,
    weighting: str = "height",
) -> ReferenceModel:
    """Calibrate the reference model (A.27-A.30) from points on objects of known height.

    - ``observations``: :data:`Observation` tuples, e.g. one per scan image: the c' (px) of
      the stripe points on the tops of the known objects, the reference line's image position
      p (px) at each, and their known heights (mm, > 0; points at height <= 0 are ignored).
    - ``d_bref``: the d_B,ref calibration (Fig. A.12): a :class:`Poly1D` (p px -> mm) or
      ``(p_px, d_mm)`` samples to fit a polynomial of ``d_bref_degree`` to (see
      :func:`floor_distance_mm`).
    - ``h_l_mm``: h_L, mm; default the rig config's ``[laser] height_above_floor``.
    - ``m_mm_per_px``: M; default ``|d d_B,ref / dp|`` at the middle of the observed p range.
    - ``f_degree``: degree of f(p) (1: the thesis's linear fit); ``line_degree`` > 0 adds an
      additive polynomial in the line index (needs the line in every observation).
    - ``trim``, ``iterations``: points whose height residual exceeds ``trim`` robust sd
      (1.4826 MAD, at least 0.05 mm) are dropped and the fit repeated, up to ``iterations``
      times (stripe points at object edges and mis-assigned points); ``trim=None`` keeps
      every point.

    f is fitted by least squares on height, not on relative error as in A.28: with
    ``h = h_uncal / (1 - f)``, ``h_known f = h_known - h_uncal`` is linear in f's coefficients
    and its residual is ``(1 - f)`` times the height residual, so tall objects weigh as much as
    their height errors do. ``weighting="relative"`` fits f to the relative errors as A.28
    does (each point's row divided by its known height). ``c_sign`` comes from the data (the
    sign of the median ``c' / h``). The model's ``fit`` holds n_points, n_used, rms_mm,
    mean_abs_mm of the used points and the distinct known heights.
    """
    n_coef = f_degree + 1 + max(line_degree, 0)
    c, p, h, line = _usable(observations, n_coef, line_degree)
    h_l_mm = _default_h_l_mm(h_l_mm)
    if not isinstance(d_bref, Poly1D):
        d_bref = Poly1D.fit(d_bref[0], d_bref[1], d_bref_degree)
    d = d_bref(p)
    if np.any(~(d > 0)):
        raise ValueError("d_B,ref is not positive over the observed reference positions")
    if m_mm_per_px is None:
        mid = 0.5 * (float(p.min()) + float(p.max()))
        m_mm_per_px = float(abs(d_bref.derivative(mid)))
        if not m_mm_per_px > 0:
            raise ValueError("d_B,ref does not change with p: give m_mm_per_px")
    c_sign = 1 if np.median(c / h) >= 0 else -1
    h_uncal = c_sign * m_mm_per_px * c * h_l_mm / d  # A.27
    fd = _f_design(p, h, h_uncal, line, f_degree, line_degree, weighting)
    coef, use, resid = _trimmed_solve(fd, h, h_uncal, n_coef, trim, iterations)
    f_poly = Poly1D(tuple(coef[:f_degree + 1]), *fd.p_norm)
    f_line = None
    if line_degree > 0:
        f_line = Poly1D(tuple(coef[f_degree + 1:]) + (0.0,), *fd.line_norm)
    r = resid[use]
    stats = {"n_points": int(h.size), "n_used": int(use.sum()),
             "rms_mm": float(np.sqrt(np.mean(r * r))), "mean_abs_mm": float(np.mean(np.abs(r))),
             "heights_mm": sorted({round(float(x), 4) for x in h})[:32]}
    return ReferenceModel(h_l_mm=float(h_l_mm), m_mm_per_px=m_mm_per_px, d_bref=d_bref,
                          f=f_poly, c_sign=c_sign, f_line=f_line, orientation=orientation,
                          fit=stats)


def provisional_model(
    d_bref: Poly1D | tuple[np.ndarray, np.ndarray],
    *,
    c_sign: int,
    h_l_mm: float | None = None,
    m_mm_per_px: float | None = None,
    d_bref_degree: int = 1,
    orientation: str | None = None,
) -> ReferenceModel:
    """The model before the ratio's calibration: cos a / sin b = 1, i.e. A.27's h_uncal.

    ``M`` defaults to ``|d d_B,ref / dp|`` at the middle of the d_B,ref samples (or of the
    polynomial's normalisation range).
    """
    h_l_mm = _default_h_l_mm(h_l_mm)
    if not isinstance(d_bref, Poly1D):
        d_bref = Poly1D.fit(d_bref[0], d_bref[1], d_bref_degree)
    if m_mm_per_px is None:
        m_mm_per_px = float(abs(d_bref.derivative(d_bref.centre_px)))
    return ReferenceModel(h_l_mm=float(h_l_mm), m_mm_per_px=m_mm_per_px, d_bref=d_bref,
                          f=Poly1D((0.0,)), c_sign=c_sign, orientation=orientation)


def assign_known_heights(
    c_prime_px: np.ndarray,
    ref_position_px: np.ndarray,
    known_heights_mm: Sequence[float],
    model: ReferenceModel,
    *,
    rel_tol: float | None = None,
    line_px: np.ndarray | None = None,
) -> np.ndarray:
    """The known height (mm) each stripe point is on, NaN for the floor and the unassigned.

    Each point's height by ``model`` goes to the nearest known height (in ratio) if within
    ``rel_tol`` of it (relative); ``rel_tol=None`` accepts up to halfway (geometrically) to the
    neighbouring known heights, for a provisional model whose scale may be off by ~15 %.
    Points below half the smallest known height (the floor) are never assigned.
    """
    known = np.sort(np.asarray(known_heights_mm, dtype=np.float64).ravel())
    if known.size == 0 or np.any(~(known > 0)):
        raise ValueError("known heights must be > 0 mm")
    h = height_mm(c_prime_px, ref_position_px, model, line_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(h[..., None] / known)  # NaN for h <= 0
    k = np.argmin(np.where(np.isfinite(lr), np.abs(lr), np.inf), axis=-1)
    dist = np.take_along_axis(np.abs(lr), k[..., None], axis=-1)[..., 0]
    if rel_tol is None:
        gaps = np.diff(np.log(known))  # beyond the ends: up to a factor of 2
        lo = np.concatenate([[math.log(2.0)], gaps / 2])
        hi = np.concatenate([gaps / 2, [math.log(2.0)]])
        half = np.minimum(lo, hi)
        ok = dist < half[k]
    else:
        ok = dist < math.log1p(rel_tol)
    ok &= h > 0.5 * known[0]
    return np.where(ok, known[k], np.nan)


def fit_from_known_heights(
    stripes: Sequence[tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]],
    known_heights_mm: Sequence[float],
    *,
    d_bref: Poly1D | tuple[np.ndarray, np.ndarray],
    c_sign: int,
    h_l_mm: float | None = None,
    m_mm_per_px: float | None = None,
    rounds: int = 3,
    rel_tol: float = 0.03,
    **fit_kw: Any,
) -> ReferenceModel:
    """Calibrate from whole stripes with objects of known heights, no segmentation given.

    ``stripes``: per image, ``(c', p)`` or ``(c', p, line)`` for every stripe point (NaN
    allowed). The points are assigned to the known heights by the provisional model (A.27,
    ratio 1), the model is fitted (:func:`fit_reference_model`, ``fit_kw``), and the points
    are assigned again by the fitted model within ``rel_tol``, ``rounds`` times. ``c_sign``:
    the side a raised surface moves the stripe to (-1 when it moves to smaller positions).
    Points at object edges whose c' falls between two known heights are dropped by the
    tolerance; what remains near a known height by chance (a stone on the floor of the right
    height) is an outlier for the fit's trimming.
    """
    model = provisional_model(d_bref, c_sign=c_sign, h_l_mm=h_l_mm, m_mm_per_px=m_mm_per_px,
                              orientation=fit_kw.get("orientation"))
    use_line = int(fit_kw.get("line_degree", 0)) > 0
    for r in range(max(int(rounds), 1)):
        obs = []
        for s in stripes:
            c, p = np.asarray(s[0], np.float64), np.asarray(s[1], np.float64)
            line = np.asarray(s[2], np.float64) if len(s) > 2 else None
            lp = line if (model.f_line is not None) else None
            known = assign_known_heights(c, p, known_heights_mm, model,
                                         rel_tol=None if r == 0 else rel_tol, line_px=lp)
            sel = np.isfinite(known)
            if use_line:
                if line is None:
                    raise ValueError("line_degree > 0 needs (c', p, line) stripes")
                obs.append((c[sel], p[sel], known[sel], line[sel]))
            else:
                obs.append((c[sel], p[sel], known[sel]))
        model = fit_reference_model(obs, d_bref=model.d_bref, h_l_mm=model.h_l_mm,
                                    m_mm_per_px=model.m_mm_per_px, **fit_kw)
    return model
