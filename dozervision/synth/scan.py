"""Synthetic laser scans: the scan camera's view of a swept laser stripe on a known height field.

A scene is a height field Z = h(X, Y) >= 0 over the floor (world frame of SPEC.md, mm; the task
space is X 0..1200, Y 0..-500), the true scan camera (:func:`.rigs.scan_camera`) and the true
laser geometry (:class:`~dozervision.laser.plane.LaserGeometry`). Scenes (:data:`SCENES`):

* ``floor``: the bare floor;
* ``pile``: a ~20 mm high, 0.7 m long pile of 4-10 mm stones (X 100..800, Y -440..-60 mm; the
  thesis's second trial layout, Ch. 5) with bare floor beside and beyond it and a few loose
  stones on that floor;
* ``beams``: the validation scene of A.6.4, four straight metal bars lying along X (so every
  stripe crosses all four) of 6.35, 12.7, 19.05 and 25.4 mm height (1/4, 1/2, 3/4 and 1 in
  bar stock: the thesis gives no heights, only "different"), 25.4 mm wide, X 100..1100 mm.

Rendering
---------
Every sub-pixel sample ray of the camera (:func:`.render.sample_rays`, ``S x S`` per pixel) is
followed to its first intersection with the height field: conservative marching with max-filtered
height rasters (a ray steps as far as the local maximum height allows), a fine fixed step near the
surface, then Illinois regula falsi to 1e-9 mm. Camera occlusion is therefore exact. For every
surface point the renderer keeps (once per scene, since none of this depends on the stepper):
its polar position (r, phi) about the laser axis, its albedo, the Lambert factor towards the
laser's apex, the 1/range fall-off of the fan, whether the apex sees it (laser shadows: a ray from
the point to the apex marched through the height field) and a fixed multiplicative speckle.
A frame at microstep m with plane angle theta then costs a few vectorised operations on the samples
whose phi lies within 5 beam sigmas of theta (kept sorted by phi):

    stripe = peak * albedo * lambert * (h_L / range) * lit * speckle * exp(-dist^2 / 2 sigma^2),
    dist = r sin(phi - theta)  (distance of the surface point to the laser plane, mm),

plus a slight per-frame change of the speckle, summed into pixels, added to the ambient image
(albedo x ambient light: the laser-off image) and passed through the sensor model (blur,
vignetting, noise, 8-bit; :func:`.render.sensor`). ``peak`` is the stripe's radiance (grey
levels, before the sensor) on an albedo-1 floor at microstep 0; it falls with cos^2 of the plane
angle towards the far end (Lambert x range), about 2.7x at the default geometry.

Ground truth
------------
The stripe's centre in a line of the image is where the surface point seen through the line's
pixels lies exactly on the laser plane (the plane-surface curve projected into the image). The
stripe runs along the image rows with :func:`.rigs.scan_camera` (u along world X), so truth is
one sub-pixel u per image row v (``orientation = "rows"``; "columns" would give a v per column);
it is found by bracketing sign changes of the plane distance between neighbouring pixel centres
of the line and refining with exact rays. Crossings hidden from the laser (shadows) are counted
but carry no position. See :func:`scan_set` for the files.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import camera_from_json, camera_to_json, save_camera
from dozervision.camera.model import CameraModel
from dozervision.config import default_rig
from dozervision.laser.plane import LaserGeometry, stripe_orientation
from dozervision.laser.scandir import frame_name, rig_metadata, scan_id_from_text, write_manifest
from dozervision.synth.render import Lighting, SensorModel, radial_r2, sample_rays
from dozervision.synth.rigs import scan_camera
from dozervision.synth.store import cached, write_png

__all__ = [
    "BEAM_HEIGHTS_MM",
    "SCENES",
    "Box",
    "BoxesField",
    "RealLook",
    "FlatField",
    "FloorTexture",
    "GridField",
    "HeightField",
    "ScanRenderer",
    "ScanScene",
    "ScanTruth",
    "StripeLook",
    "StripeTruth",
    "first_hits",
    "laser_visible",
    "make_beams",
    "make_pile",
    "make_scan_scene",
    "read_scan_truth",
    "scan_renderer",
    "scan_set",
    "true_laser_geometry",
]

SCENES = ("floor", "pile", "beams")
BEAM_HEIGHTS_MM = (6.35, 12.7, 19.05, 25.4)
TRUTH_CELL_MM = 0.5  # node spacing of the truth height grid
_TASK_X = (0.0, 1200.0)
_TASK_Y = (-500.0, 0.0)


# ---------------------------------------------------------------------------------------------
# Height fields
# ---------------------------------------------------------------------------------------------


def _bilinear(grid: np.ndarray, x0: float, y0: float, cell: float, x: np.ndarray, y: np.ndarray,
              outside: float = 0.0) -> np.ndarray:
    """Bilinear interpolation of ``grid`` (ny, nx), node (i, j) at (x0 + i cell, y0 + j cell).

    Points outside the grid get ``outside``. Returns float64 of the points' shape.
    """
    ny, nx = grid.shape
    fx = (np.asarray(x, dtype=np.float64) - x0) / cell
    fy = (np.asarray(y, dtype=np.float64) - y0) / cell
    inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
    i = np.clip(np.floor(fx), 0, nx - 2).astype(np.intp)
    j = np.clip(np.floor(fy), 0, ny - 2).astype(np.intp)
    wx = fx - i
    wy = fy - j
    flat = grid.ravel()
    k = j * nx + i
    h0 = flat[k] * (1 - wx) + flat[k + 1] * wx
    h1 = flat[k + nx] * (1 - wx) + flat[k + nx + 1] * wx
    out = h0 * (1 - wy) + h1 * wy
    return np.where(inside, out, outside)


@dataclass(frozen=True, eq=False)
class FloorTexture:
    """Albedo (0..1) of the bare floor: painted board with a faint grain and slow variation.

    A seeded random grid of 1 mm cells (blurred) plus a low-frequency variation, interpolated
    bilinearly; ``mean`` outside the textured region (beyond the camera's view).
    """

    seed: int = 0
    mean: float = 0.72
    grain: float = 0.05  # relative sd of the 1 mm grain
    slow: float = 0.06  # relative amplitude of the slow variation
    x0: float = -200.0
    y0: float = -900.0
    size_mm: tuple[int, int] = (1700, 1300)
    grid: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng([self.seed, 0xF100])
        nx, ny = self.size_mm[0] + 1, self.size_mm[1] + 1
        g = rng.standard_normal((ny, nx)).astype(np.float32)
        g = cv2.GaussianBlur(g, (0, 0), 0.8)
        g /= max(float(g.std()), 1e-6)
        slow = cv2.resize(rng.uniform(-1, 1, (8, 10)).astype(np.float32), (nx, ny),
                          interpolation=cv2.INTER_CUBIC)
        alb = self.mean * (1.0 + self.grain * g + self.slow * slow)
        object.__setattr__(self, "grid", np.clip(alb, 0.05, 1.0).astype(np.float32))

    def albedo(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _bilinear(self.grid, self.x0, self.y0, 1.0, x, y, outside=self.mean)


class HeightField:
    """A surface Z = h(X, Y) >= 0 over the floor (world mm); 0 outside ``bounds_mm``.

    Subclasses provide :meth:`height`, :meth:`normal`, :meth:`albedo`, ``max_height_mm``,
    ``bounds_mm`` = (x0, x1, y0, y1) of the support and ``params`` (JSON, for caching and truth).
    """

    name: str = "field"
    max_height_mm: float = 0.0
    bounds_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    floor: FloorTexture

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Unit surface normals (..., 3) at surface points ``p`` (..., 3)."""
        raise NotImplementedError

    def albedo(self, p: np.ndarray) -> np.ndarray:
        """Albedo (0..1) at surface points ``p`` (..., 3)."""
        raise NotImplementedError

    def params(self) -> dict:
        raise NotImplementedError

    def nodes(self, cell: float, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Heights at the nodes of a grid of ``cell`` mm over the support (+ margin).

        Returns (x_mm (nx,), y_mm (ny,), height_mm (ny, nx) float32).
        """
        x0, x1, y0, y1 = self.bounds_mm
        xs = np.arange(x0 - margin, x1 + margin + cell / 2, cell)
        ys = np.arange(y0 - margin, y1 + margin + cell / 2, cell)
        xx, yy = np.meshgrid(xs, ys)
        return xs, ys, self.height(xx, yy).astype(np.float32)

    def truth_grid(self, cell: float = TRUTH_CELL_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The true heights at the nodes of a ``cell`` grid over the task space (X 0..1200,
        Y -500..0 mm): (x_mm (nx,), y_mm (ny,), height_mm (ny, nx) float32)."""
        xs = np.arange(_TASK_X[0], _TASK_X[1] + cell / 2, cell)
        ys = np.arange(_TASK_Y[0], _TASK_Y[1] + cell / 2, cell)
        out = np.empty((ys.size, xs.size), np.float32)
        for j0 in range(0, ys.size, 256):
            xx, yy = np.meshgrid(xs, ys[j0:j0 + 256])
            out[j0:j0 + 256] = self.height(xx, yy)
        return xs, ys, out


@dataclass(frozen=True, eq=False)
class FlatField(HeightField):
    """The bare floor, Z = 0 everywhere."""

    floor: FloorTexture = field(default_factory=FloorTexture)
    name: str = "floor"
    max_height_mm: float = 0.0
    bounds_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def height(self, x, y):
        return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)

    def normal(self, p):
        n = np.zeros(np.shape(p))
        n[..., 2] = 1.0
        return n

    def albedo(self, p):
        return self.floor.albedo(p[..., 0], p[..., 1])

    def params(self):
        return {"kind": "flat", "floor_seed": self.floor.seed}


@dataclass(frozen=True)
class Box:
    """An axis-aligned bar standing on the floor: X x0..x1, Y y0..y1 (mm), top at ``top_mm``."""

    x0: float
    x1: float
    y0: float
    y1: float
    top_mm: float
    albedo: float = 0.55


@dataclass(frozen=True, eq=False)
class BoxesField(HeightField):
    """Axis-aligned boxes on the floor (vertical walls, flat tops): the metal beams.

    Heights are exact (no grid): a ray meets a wall where it meets it.
    """

    boxes: tuple[Box, ...] = ()
    floor: FloorTexture = field(default_factory=FloorTexture)
    name: str = "beams"

    @property
    def max_height_mm(self) -> float:  # type: ignore[override]
        return max((b.top_mm for b in self.boxes), default=0.0)

    @property
    def bounds_mm(self) -> tuple[float, float, float, float]:  # type: ignore[override]
        return (min(b.x0 for b in self.boxes), max(b.x1 for b in self.boxes),
                min(b.y0 for b in self.boxes), max(b.y1 for b in self.boxes))

    def _which(self, x: np.ndarray, y: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """Index of the box over (x, y) (-1: floor), boxes assumed disjoint."""
        idx = np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, -1, np.int16)
        for k, b in enumerate(self.boxes):
            inside = ((x >= b.x0 - tol) & (x <= b.x1 + tol) & (y >= b.y0 - tol)
                      & (y <= b.y1 + tol))
            idx[inside] = k
        return idx

    def height(self, x, y):
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        out = np.zeros(np.broadcast(x, y).shape)
        for b in self.boxes:
            inside = (x >= b.x0) & (x <= b.x1) & (y >= b.y0) & (y <= b.y1)
            out = np.where(inside, b.top_mm, out)
        return out

    def normal(self, p):
        p = np.asarray(p, dtype=np.float64)
        n = np.zeros(p.shape)
        n[..., 2] = 1.0
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        for b in self.boxes:
            near = ((x >= b.x0 - 1e-6) & (x <= b.x1 + 1e-6) & (y >= b.y0 - 1e-6)
                    & (y <= b.y1 + 1e-6) & (z > 1e-6) & (z < b.top_mm - 1e-6))
            if not near.any():
                continue
            d = np.stack([np.abs(x - b.x0), np.abs(x - b.x1), np.abs(y - b.y0),
                          np.abs(y - b.y1)], axis=-1)
            face = np.argmin(d, axis=-1)
            walls = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, -1.0, 0], [0, 1.0, 0]])
            n[near] = walls[face[near]]
        return n

    def albedo(self, p):
        p = np.asarray(p, dtype=np.float64)
        out = self.floor.albedo(p[..., 0], p[..., 1])
        idx = self._which(p[..., 0], p[..., 1], tol=1e-6)
        on_box = (idx >= 0) & (p[..., 2] > 1e-6)
        alb = np.array([b.albedo for b in self.boxes] + [0.0])
        return np.where(on_box, alb[idx], out)

    def params(self):
        return {"kind": "boxes", "boxes": [asdict(b) for b in self.boxes],
                "floor_seed": self.floor.seed}


@dataclass(frozen=True, eq=False)
class GridField(HeightField):
    """A height field sampled on a regular grid, interpolated bilinearly (the stone pile).

    Node (i, j) of ``heights`` (ny, nx) is at (x0 + i cell, y0 + j cell), mm; ``albedos`` the
    albedo at the nodes (a stone's albedo where it is the top surface). The grid's border must
    be at height 0 (the floor continues outside).
    """

    heights: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((2, 2), np.float32))
    albedos: np.ndarray = field(repr=False, default_factory=lambda: np.ones((2, 2), np.float32))
    x0: float = 0.0
    y0: float = 0.0
    cell: float = 0.5
    floor: FloorTexture = field(default_factory=FloorTexture)
    name: str = "grid"
    description: dict = field(default_factory=dict)

    @property
    def max_height_mm(self) -> float:  # type: ignore[override]
        return float(self.heights.max())

    @property
    def bounds_mm(self) -> tuple[float, float, float, float]:  # type: ignore[override]
        ny, nx = self.heights.shape
        return (self.x0, self.x0 + (nx - 1) * self.cell, self.y0, self.y0 + (ny - 1) * self.cell)

    def height(self, x, y):
        return _bilinear(self.heights, self.x0, self.y0, self.cell, x, y)

    def normal(self, p):
        p = np.asarray(p, dtype=np.float64)
        ny, nx = self.heights.shape
        fx = (p[..., 0] - self.x0) / self.cell
        fy = (p[..., 1] - self.y0) / self.cell
        inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
        i = np.clip(np.floor(fx), 0, nx - 2).astype(np.intp)
        j = np.clip(np.floor(fy), 0, ny - 2).astype(np.intp)
        wx, wy = fx - i, fy - j
        g = self.heights.ravel()
        k = j * nx + i
        h00, h10, h01, h11 = g[k], g[k + 1], g[k + nx], g[k + nx + 1]
        gx = ((h10 - h00) * (1 - wy) + (h11 - h01) * wy) / self.cell
        gy = ((h01 - h00) * (1 - wx) + (h11 - h10) * wx) / self.cell
        gx = np.where(inside, gx, 0.0)
        gy = np.where(inside, gy, 0.0)
        n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def albedo(self, p):
        p = np.asarray(p, dtype=np.float64)
        floor = self.floor.albedo(p[..., 0], p[..., 1])
        a = _bilinear(self.albedos, self.x0, self.y0, self.cell, p[..., 0], p[..., 1], -1.0)
        return np.where(p[..., 2] > 1e-3, np.where(a > 0, a, floor), floor)

    def params(self):
        return {"kind": "grid", "name": self.name, **self.description,
                "floor_seed": self.floor.seed}


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def make_pile(
    seed: int = 0,
    *,
    height_mm: float = 20.0,
    x_range: tuple[float, float] = (100.0, 800.0),
    y_range: tuple[float, float] = (-440.0, -60.0),
    stone_mm: tuple[float, float] = (4.0, 10.0),
    slope_mm: float = 45.0,
    loose_stones: int = 160,
    cell: float = 0.5,
    floor: FloorTexture | None = None,
) -> GridField:
    """A pile of stones: two jittered layers of ellipsoidal stones on a smooth mound, seeded.

    The mound rises from the floor over ``slope_mm`` at the footprint's edges to a plateau set so
    that the stone tops average ``height_mm``; stone diameters are uniform in ``stone_mm``
    (longest axis), flattened (height 0.5-0.85 of the width) and lying flat at random angles, a
    third to a half buried. Gaps between stones show a darker under-layer 2.5 mm below the mound.
    ``loose_stones`` single stones lie on the bare floor of the task space around the pile.
    """
    rng = np.random.default_rng([seed, 0x911E])
    floor = floor or FloorTexture(seed)
    grid = _PileGrid.over_task_space(cell)
    a_min, a_max = stone_mm[0] / 2, stone_mm[1] / 2
    mean_c = 0.5 * (a_min + a_max) * 0.8 * 0.675
    mound = _mound(grid, x_range, y_range, slope_mm, height_mm - 0.55 * mean_c, rng)
    heights = np.where(mound > 0.05, np.maximum(mound - 2.5, 0.0), 0.0).astype(np.float32)
    albedos = np.where(mound > 0.05, 0.22, -1.0).astype(np.float32)  # under-layer; -1: floor

    spacing = 0.5 * (stone_mm[0] + stone_mm[1]) * 0.92
    pile = _pile_centres(grid, mound, x_range, y_range, spacing, rng)
    loose = _loose_centres(grid, mound, loose_stones, rng)
    stones = _Stones.draw(np.concatenate([pile, loose]), len(pile), (a_min, a_max), rng)
    _rasterise_stones(grid, stones, a_max, heights, albedos)
    heights[[0, -1], :] = 0.0
    heights[:, [0, -1]] = 0.0
    desc = {"seed": seed, "height_mm": height_mm, "x_range": list(x_range),
            "y_range": list(y_range), "stone_mm": list(stone_mm), "slope_mm": slope_mm,
            "loose_stones": loose_stones, "cell": cell, "n_stones": int(len(stones.a))}
    return GridField(heights=heights, albedos=albedos, x0=grid.x0, y0=grid.y0, cell=cell,
                     floor=floor, name="pile", description=desc)


@dataclass(frozen=True)
class _PileGrid:
    """The pile's raster: nodes (i, j) at (x0 + i cell, y0 + j cell) mm, (ny, nx) nodes."""

    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def over_task_space(cls, cell: float) -> _PileGrid:
        """The task space with a 12 mm margin all round."""
        gx0, gx1 = _TASK_X[0] - 12.0, _TASK_X[1] + 12.0
        gy0, gy1 = _TASK_Y[0] - 12.0, _TASK_Y[1] + 12.0
        return cls(gx0, gy0, cell, int(round((gx1 - gx0) / cell)) + 1,
                   int(round((gy1 - gy0) / cell)) + 1)

    def at(self, grid: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear value of a raster ``grid`` at world (X, Y) mm, 0 outside."""
        return _bilinear(grid, self.x0, self.y0, self.cell, x, y)


@dataclass(frozen=True)
class _Stones:
    """Ellipsoidal stones, one per row: centre (X, Y) mm, semi-axes a >= b (horizontal) and c
    (vertical) mm, angle of a from X (rad), height zc of the centre mm, albedo (0..1)."""

    xy: np.ndarray  # (n, 2)
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    angle: np.ndarray
    zc: np.ndarray
    albedo: np.ndarray

    @classmethod
    def draw(cls, centres: np.ndarray, n_pile: int, a_range: tuple[float, float],
             rng: np.random.Generator) -> _Stones:
        """Random shapes for stones at ``centres`` (n, 3: X, Y, mound height), the first
        ``n_pile`` of them on the pile (partly buried), the rest resting on the floor."""
        n = len(centres)
        a = rng.uniform(a_range[0], a_range[1], n)
        b = a * rng.uniform(0.6, 1.0, n)
        c = b * rng.uniform(0.5, 0.85, n)
        ang = rng.uniform(0, np.pi, n)
        base = centres[:, 2]
        bury = np.where(np.arange(n) < n_pile, rng.uniform(-0.15, 0.45, n), 0.0)
        zc = np.maximum(base + c * bury - 0.2 * c, c * 0.92)  # resting stones: bottom near Z = 0
        alb = rng.uniform(0.35, 0.85, n).astype(np.float32)
        return cls(centres[:, :2], a, b, c, ang, zc, alb)


def _mound(grid: _PileGrid, x_range: tuple[float, float], y_range: tuple[float, float],
           slope_mm: float, plateau_mm: float, rng: np.random.Generator) -> np.ndarray:
    """The mound under the stones (ny, nx) float32 mm: smooth footprint edges rising over
    ``slope_mm`` to ``plateau_mm``, plus a gentle undulation (+-1.5 mm)."""
    xs = grid.x0 + np.arange(grid.nx) * grid.cell
    ys = grid.y0 + np.arange(grid.ny) * grid.cell
    ex = np.minimum(xs - x_range[0], x_range[1] - xs) / slope_mm
    ey = np.minimum(ys - y_range[0], y_range[1] - ys) / slope_mm
    edge = _smoothstep(ey)[:, None] * _smoothstep(ex)[None, :]
    und = cv2.resize(rng.uniform(-1, 1, (5, 12)).astype(np.float32), (grid.nx, grid.ny),
                     interpolation=cv2.INTER_CUBIC)
    return (edge * (plateau_mm + 1.5 * und)).astype(np.float32)


def _pile_centres(grid: _PileGrid, mound: np.ndarray, x_range: tuple[float, float],
                  y_range: tuple[float, float], spacing: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Stone centres (n, 3: X, Y, mound height) on two jittered grids over the footprint,
    kept where the mound is higher than 0.3 mm."""
    centres = []
    for off in (0.0, 0.5):
        gxs = np.arange(x_range[0] + off * spacing, x_range[1], spacing)
        gys = np.arange(y_range[0] + off * spacing, y_range[1], spacing)
        cx, cy = np.meshgrid(gxs, gys)
        cx = cx.ravel() + rng.uniform(-0.35, 0.35, cx.size) * spacing
        cy = cy.ravel() + rng.uniform(-0.35, 0.35, cy.size) * spacing
        m = grid.at(mound, cx, cy)
        keep = m > 0.3
        centres.append(np.stack([cx[keep], cy[keep], m[keep]], axis=1))
    return np.concatenate(centres)


def _loose_centres(grid: _PileGrid, mound: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``n`` stone centres (n, 3) on the bare floor of the task space (off the mound)."""
    loose = []
    while len(loose) < n:
        x = rng.uniform(_TASK_X[0] + 6, _TASK_X[1] - 6)
        y = rng.uniform(_TASK_Y[0] + 6, _TASK_Y[1] - 6)
        if float(grid.at(mound, np.array([x]), np.array([y]))[0]) < 0.01:
            loose.append((x, y, 0.0))
    return np.array(loose).reshape(-1, 3)


def _rasterise_stones(grid: _PileGrid, stones: _Stones, a_max: float, heights: np.ndarray,
                      albedos: np.ndarray) -> None:
    """Raise ``heights`` (in place) to every stone's top surface z = zc + c sqrt(1 - q) over
    its bounding patch, and give ``albedos`` the stone's albedo where it is the top."""
    cell, nx, ny = grid.cell, grid.nx, grid.ny
    half = int(math.ceil(a_max / cell)) + 1
    off = np.arange(-half, half + 1)
    oi, oj = np.meshgrid(off, off)
    oi, oj = oi.ravel(), oj.ravel()
    flat_h = heights.ravel()
    flat_a = albedos.ravel()
    sx, sy = stones.xy[:, 0], stones.xy[:, 1]
    n = len(stones.a)
    for s0 in range(0, n, 2000):
        sl = slice(s0, min(n, s0 + 2000))
        ci = np.rint((sx[sl] - grid.x0) / cell).astype(np.intp)
        cj = np.rint((sy[sl] - grid.y0) / cell).astype(np.intp)
        ii = ci[:, None] + oi[None, :]
        jj = cj[:, None] + oj[None, :]
        dx = grid.x0 + ii * cell - sx[sl][:, None]
        dy = grid.y0 + jj * cell - sy[sl][:, None]
        ca, sa = np.cos(stones.angle[sl])[:, None], np.sin(stones.angle[sl])[:, None]
        u = (dx * ca + dy * sa) / stones.a[sl, None]
        v = (-dx * sa + dy * ca) / stones.b[sl, None]
        q = u * u + v * v
        inside = (q < 1.0) & (ii > 0) & (ii < nx - 1) & (jj > 0) & (jj < ny - 1)
        z = stones.zc[sl, None] + stones.c[sl, None] * np.sqrt(np.clip(1.0 - q, 0.0, None))
        z = np.where(inside, z, 0.0).astype(np.float32)
        k = (np.clip(jj, 0, ny - 1) * nx + np.clip(ii, 0, nx - 1))[inside]
        zs = z[inside]
        np.maximum.at(flat_h, k, zs)
        top = zs >= flat_h[k]
        flat_a[k[top]] = np.broadcast_to(stones.albedo[sl, None], z.shape)[inside][top]


def make_beams(floor: FloorTexture | None = None) -> BoxesField:
    """The four metal bars of the A.6.4 validation (heights :data:`BEAM_HEIGHTS_MM`).

    Bars 25.4 mm wide lying along X from 100.25 to 1100.25 mm (edges off the truth grid's
    nodes), centred at Y = -440, -330, -170, -60 mm with heights 19.05, 6.35, 12.7, 25.4 mm:
    the tallest outermost, where its shadow to the side (away from the laser at Y = -250) is
    widest. Albedo 0.55 (dull steel; no specular reflection is modelled).
    """
    w = 25.4
    layout = ((-440.0, BEAM_HEIGHTS_MM[2]), (-330.0, BEAM_HEIGHTS_MM[0]),
              (-170.0, BEAM_HEIGHTS_MM[1]), (-60.0, BEAM_HEIGHTS_MM[3]))
    boxes = tuple(Box(100.25, 1100.25, yc - w / 2 + 0.05, yc + w / 2 + 0.05, h)
                  for yc, h in layout)
    return BoxesField(boxes=boxes, floor=floor or FloorTexture(0))


# ---------------------------------------------------------------------------------------------
# Ray marching
# ---------------------------------------------------------------------------------------------


class _Accel:
    """Max-filtered height rasters: for a point in cell c, level k bounds h over cells c +- w_k.

    A ray at height z above level k's bound at its point can move ``w_k * cell`` horizontally
    (and, going down, down to that bound) without meeting the surface.
    """

    def __init__(self, field: HeightField, cell: float = 0.5,
                 levels: tuple[int, ...] = (1, 4, 16, 64)) -> None:
        self.levels = levels
        self.cell = cell
        if field.max_height_mm <= 0:
            self.maps = []
            return
        xs, ys, h = field.nodes(cell, margin=2 * cell)
        cellmax = np.maximum(np.maximum(h[:-1, :-1], h[:-1, 1:]),
                             np.maximum(h[1:, :-1], h[1:, 1:]))
        pad = max(levels) + 2
        padded = np.pad(cellmax, pad).astype(np.float32)
        padded = cv2.dilate(padded, np.ones((3, 3), np.uint8))  # safety: one more cell
        self.maps = [cv2.dilate(padded, np.ones((2 * w + 1, 2 * w + 1), np.uint8)).ravel()
                     for w in levels]
        self.ny, self.nx = padded.shape
        self.ox = xs[0] - pad * cell
        self.oy = ys[0] - pad * cell

    def bounds(self, x: np.ndarray, y: np.ndarray) -> list[np.ndarray]:
        """Per level, the max height near each point (0 where nothing is near)."""
        i = np.floor((x - self.ox) / self.cell)
        j = np.floor((y - self.oy) / self.cell)
        inside = (i >= 0) & (i < self.nx) & (j >= 0) & (j < self.ny)
        k = (np.clip(j, 0, self.ny - 1) * self.nx + np.clip(i, 0, self.nx - 1)).astype(np.intp)
        return [np.where(inside, m[k], np.float32(0.0)) for m in self.maps]


def _march(
    field: HeightField, acc: _Accel, o: np.ndarray, d: np.ndarray, t0: np.ndarray,
    t_end: np.ndarray, fine_mm: float = 0.2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First crossing of rays o + t d (d unit, (N, 3)) into the surface for t in [t0, t_end].

    Returns (hit, t_lo, t_hi): for hit rays, f = z - h(x, y) > 0 at t_lo and <= 0 at t_hi (a
    bracket of the first crossing found); others reached t_end above the surface. Steps are
    proven free by the max rasters where possible, else ``fine_mm`` (horizontally and
    vertically); a crossing within a fine step is found unless the surface pokes through and
    out again inside it.
    """
    n = len(d)
    o = np.broadcast_to(o, (n, 3))
    hit = np.zeros(n, bool)
    t_lo = t0.astype(np.float64).copy()
    t_hi = np.full(n, np.nan)
    t = t_lo.copy()
    dxy = np.hypot(d[:, 0], d[:, 1])
    dz = d[:, 2]
    with np.errstate(divide="ignore"):
        inv_dxy = np.where(dxy > 1e-12, 1.0 / dxy, np.inf)
        fine_step = fine_mm * np.minimum(inv_dxy, 1.0 / np.maximum(np.abs(dz), 1e-12))
    last = np.zeros(n, bool)
    act = np.arange(n)
    radii = [w * acc.cell for w in acc.levels]
    while act.size:
        ta = t[act]
        q = o[act] + ta[:, None] * d[act]
        qz = q[:, 2]
        step = np.zeros(act.size)
        if acc.maps:
            bounds = acc.bounds(q[:, 0], q[:, 1])
            dza = dz[act]
            down = dza < 0
            inv_down = np.where(down, -1.0 / np.where(down, dza, -1.0), 0.0)
            for r, bnd in zip(radii, bounds, strict=True):
                m = qz - bnd
                # going down, stop at the bound's height unless that is the floor itself; a
                # ray already there (within 1 nm: its step to the bound may be below the
                # resolution of t, and t would never move) takes fine steps from here on
                to_bound = np.where(down & (bnd > 0), m * inv_down, np.inf)
                s = np.where(to_bound < 1e-6, 0.0, np.minimum(r * inv_dxy[act], to_bound))
                step = np.where(m > 0, np.maximum(step, s), step)
        else:
            # a flat floor: nothing to meet above Z = 0
            step = np.where(qz > 0, np.inf, 0.0)
        need = (step <= 0) | last[act]
        done = np.zeros(act.size, bool)
        if need.any():
            sub = np.flatnonzero(need)
            f = qz[sub] - field.height(q[sub, 0], q[sub, 1])
            crossed = f <= 0
            ci = act[sub[crossed]]
            hit[ci] = True
            t_hi[ci] = ta[sub[crossed]]
            done[sub[crossed]] = True
            free_end = ~crossed & last[act[sub]]
            done[sub[free_end]] = True
            go = sub[~crossed & ~last[act[sub]]]
            step[go] = fine_step[act[go]]
        moving = ~done
        mi = act[moving]
        t_lo[mi] = t[mi]
        nt = t[mi] + step[moving]
        over = nt >= t_end[mi]
        nt = np.where(over, t_end[mi], nt)
        last[mi] = over
        t[mi] = nt
        act = mi
    t_lo[~hit] = t_end[~hit]
    return hit, t_lo, t_hi


def _illinois(
    f: Callable[[np.ndarray, np.ndarray], np.ndarray], a: np.ndarray, b: np.ndarray,
    fa: np.ndarray, fb: np.ndarray, xtol: float, ftol: float = 0.0, max_iter: int = 80,
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised Illinois regula falsi: roots of f(idx, x) bracketed by [a, b] (fa fb <= 0).

    ``f(idx, x)`` evaluates the functions of the brackets ``idx`` at ``x``. Stops a bracket when
    it is narrower than ``xtol`` or |f| <= ``ftol``. Returns (x, f(x)).
    """
    a, b, fa, fb = (np.array(v, dtype=np.float64) for v in (a, b, fa, fb))
    x = np.where(np.abs(fa) <= np.abs(fb), a, b)
    fx = np.where(np.abs(fa) <= np.abs(fb), fa, fb)
    act = np.flatnonzero((np.abs(b - a) > xtol) & (np.abs(fx) > ftol))
    side = np.zeros(a.size, np.int8)
    for _ in range(max_iter):
        if act.size == 0:
            break
        aa, bb, fa_, fb_ = a[act], b[act], fa[act], fb[act]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = bb - fb_ * (bb - aa) / (fb_ - fa_)
        bad = ~np.isfinite(c) | (c <= np.minimum(aa, bb)) | (c >= np.maximum(aa, bb))
        c = np.where(bad, 0.5 * (aa + bb), c)
        fc = f(act, c)
        x[act], fx[act] = c, fc
        same_as_b = np.sign(fc) == np.sign(fb_)
        # c replaces the end of its own sign; the other end's f is halved if kept twice
        a_new = np.where(same_as_b, aa, c)
        b_new = np.where(same_as_b, c, bb)
        fa_new = np.where(same_as_b, np.where(side[act] == 1, fa_ * 0.5, fa_), fc)
        fb_new = np.where(same_as_b, fc, np.where(side[act] == -1, fb_ * 0.5, fb_))
        side[act] = np.where(same_as_b, 1, -1)
        a[act], b[act], fa[act], fb[act] = a_new, b_new, fa_new, fb_new
        keep = (np.abs(b_new - a_new) > xtol) & (np.abs(fc) > ftol)
        act = act[keep]
    return x, fx


def first_hits(
    field: HeightField, acc: _Accel, origin: np.ndarray, dirs: np.ndarray
) -> np.ndarray:
    """First surface points (N, 3) met by downward rays ``origin + t dirs`` (dirs (N, 3) unit).

    Every downward ray meets the surface at the latest on the floor (h >= 0). Points are exact
    to ~1e-9 mm along the ray.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(dirs, dtype=np.float64)
    oz = o[..., 2] if o.ndim > 1 else np.full(len(d), o[2])
    t_end = -oz / d[:, 2]
    top = field.max_height_mm + 0.01
    t0 = np.maximum((top - oz) / d[:, 2], 0.0)
    if field.max_height_mm <= 0:
        return np.broadcast_to(o, d.shape) + t_end[:, None] * d
    hit, lo, hi = _march(field, acc, o, d, t0, t_end)
    t = np.where(hit, hi, t_end)
    ob = np.broadcast_to(o, d.shape)

    def f(idx: np.ndarray, tt: np.ndarray) -> np.ndarray:
        p = ob[idx] + tt[:, None] * d[idx]
        return p[:, 2] - field.height(p[:, 0], p[:, 1])

    idx = np.flatnonzero(hit)
    if idx.size:
        f_hi = f(idx, hi[idx])
        exact = f_hi == 0.0
        ref = idx[~exact]
        if ref.size:
            f_lo = f(ref, lo[ref])
            sub_idx = ref

            def g(k: np.ndarray, tt: np.ndarray) -> np.ndarray:
                return f(sub_idx[k], tt)

            tr, _ = _illinois(g, lo[ref], hi[ref], f_lo, f_hi[~exact], xtol=1e-9, ftol=1e-10)
            t[ref] = tr
    return ob + t[:, None] * d


def laser_visible(
    field: HeightField, acc: _Accel, points: np.ndarray, apex: np.ndarray
) -> np.ndarray:
    """Whether the laser's apex sees surface points (N, 3): no surface between them (bool N).

    Marches from each point towards the apex until above the field's maximum height. A point on
    a surface turned away from the laser is not visible.
    """
    p = np.asarray(points, dtype=np.float64)
    n = len(p)
    if n == 0:
        return np.zeros(0, bool)
    if field.max_height_mm <= 0:
        return np.ones(n, bool)
    d = apex - p
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    top = field.max_height_mm + 0.01
    t_end = np.maximum((top - p[:, 2]) / d[:, 2], 0.0)
    t0 = np.minimum(np.full(n, 0.02), t_end)
    vis = np.ones(n, bool)
    todo = np.flatnonzero(t_end > t0)
    if todo.size:
        hit, _, _ = _march(field, acc, p[todo], d[todo], t0[todo], t_end[todo])
        vis[todo[hit]] = False
    return vis


# ---------------------------------------------------------------------------------------------
# Scenes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StripeLook:
    """The laser stripe and the light. Grey levels are on the 0-255 scale, before the sensor.

    ``beam_sigma_mm``: Gaussian sd of the light sheet's thickness (distance to the plane).
    ``peak_grey``: stripe radiance at the sheet's centre on an albedo-1 floor at microstep 0
    (farther along the sweep it falls as cos^2 of the plane angle). ``ambient_grey``: radiance of
    an albedo-1 surface under the lamp with the laser off (the red filter keeps it low).
    ``speckle_contrast``: sd/mean of the fixed multiplicative speckle (lognormal, correlation
    ``speckle_grain_px``); ``speckle_frame_contrast``: its independent change from frame to
    frame.
    """

    beam_sigma_mm: float = 0.7
    peak_grey: float = 330.0
    ambient_grey: float = 55.0
    speckle_contrast: float = 0.2
    speckle_frame_contrast: float = 0.05
    speckle_grain_px: float = 0.5
    lighting: Lighting = field(default_factory=lambda: Lighting((600.0, -250.0), 2500.0))


@dataclass(frozen=True)
class RealLook:
    """What real laser images have that the default renders do not (every option off by
    default; :meth:`ScanRenderer.frame_like` renders with them, the scan sets never do, so
    their files and cache keys are unchanged). Grey levels on the 0-255 scale.

    - ``colour``: a colour camera (BGR frames) with a red laser: the ambient light is slightly
      warm (channel gains ``ambient_bgr``), the laser lights the red channel and, through the
      filters' crosstalk, green and blue by ``crosstalk_bg`` of that; a bright enough stripe
      turns white (all three channels clip) inside a red halo.
    - ``laser_gain``: the stripe's radiance times this (> 1: its core clips over a width that
      grows with the gain, wider than the beam's nominal width at 5 and more).
    - ``bloom_px``: sd, px, of the blooming around clipped light (the charge that spills
      into neighbouring pixels), added before the sensor clips; 0: none.
    - ``specular``: a reflection of the stripe on a shiny surface, ``specular`` times as
      bright, ``specular_offset_px`` px along the search axis from it, on the lines
      ``specular_lines`` (fractions of the image's lines); 0: none.
    - ``clutter``: bright small spots in the scene's light (markers, glare on stones), about
      this many per 1000 px^2, radius 1-4 px, ``clutter_levels`` brighter than the scene;
      they are in the laser-off frame too (a laser-off subtraction removes them).
    """

    colour: bool = False
    ambient_bgr: tuple[float, float, float] = (0.85, 1.0, 1.1)
    crosstalk_bg: tuple[float, float] = (0.06, 0.12)
    laser_gain: float = 1.0
    bloom_px: float = 0.0
    specular: float = 0.0
    specular_offset_px: float = 40.0
    specular_lines: tuple[float, float] = (0.3, 0.6)
    clutter: float = 0.0
    clutter_levels: tuple[float, float] = (40.0, 160.0)


@dataclass(frozen=True, eq=False)
class ScanScene:
    """Everything that defines a synthetic scan.

    ``microsteps``: the absolute stepper positions of the full frame schedule (the rig's 275
    frames by default); a scan set may render a subset. ``seed`` drives the scene's randomness
    (floor, stones, speckle) and, with the frame index, the sensor noise.
    """

    name: str
    field: HeightField
    camera: CameraModel
    laser: LaserGeometry
    microsteps: tuple[int, ...]
    seed: int = 0
    look: StripeLook = field(default_factory=StripeLook)
    sensor: SensorModel = field(default_factory=SensorModel)
    supersample: int = 2

    @property
    def orientation(self) -> str:
        """"rows" (one stripe position per image row) or "columns", from the geometry."""
        return stripe_orientation(self.laser, self.camera, np.array(self.microsteps),
                                  y_range_mm=_TASK_Y)

    def to_json(self) -> dict:
        look = asdict(self.look)
        return {"name": self.name, "seed": self.seed, "field": self.field.params(),
                "camera": camera_to_json(self.camera), "laser": self.laser.to_json(),
                "microsteps": list(self.microsteps), "look": look,
                "sensor": asdict(self.sensor), "supersample": self.supersample,
                "orientation": self.orientation}


def true_laser_geometry() -> LaserGeometry:
    """The synthetic rig's true laser: the nominal rig geometry, slightly off.

    Against :meth:`LaserGeometry.from_rig`: the axis 14 mm further back (X -1147 mm), 3.5 mm
    higher (Z 1083.5 mm), 12 mm off the middle of the width (Y -238 mm) and 0.4 deg out of
    line with Y in the floor plane and 0.25 deg out of level; the start angle 0.31 deg larger;
    the angle per microstep exact (360/6400 deg). A calibration must find all of this.
    """
    nominal = LaserGeometry.from_rig()
    yaw, tilt = math.radians(0.4), math.radians(0.25)
    axis = (-math.sin(yaw) * math.cos(tilt), math.cos(yaw) * math.cos(tilt), math.sin(tilt))
    x, _, z = nominal.axis_point_mm
    return LaserGeometry((x - 14.0, -238.0, z + 3.5), axis, nominal.angle0_deg + 0.31,
                         nominal.deg_per_microstep)


def make_scan_scene(
    name: str = "beams", *, seed: int = 0, supersample: int = 2, saturated: bool = False,
    noise: bool = True, speckle: bool = True, camera: CameraModel | None = None,
    laser: LaserGeometry | None = None,
) -> ScanScene:
    """A scene of :data:`SCENES` with the true camera and laser and the rig's frame schedule.

    ``saturated``: the stripe three times brighter (most of it clips at 255). ``noise=False``:
    no sensor noise (blur, vignetting and 8-bit quantisation stay). ``speckle=False``: no speckle.
    """
    if name not in SCENES:
        raise ValueError(f"unknown scan scene {name!r}; known: {', '.join(SCENES)}")
    floor = FloorTexture(seed)
    if name == "floor":
        fld: HeightField = FlatField(floor=floor)
    elif name == "pile":
        fld = make_pile(seed, floor=floor)
    else:
        fld = make_beams(floor)
    look = StripeLook()
    if saturated:
        look = replace(look, peak_grey=3 * look.peak_grey)
    if not speckle:
        look = replace(look, speckle_contrast=0.0, speckle_frame_contrast=0.0)
    sensor = SensorModel(blur_sigma_px=0.6, vignetting=0.2, noise_sd=1.5 if noise else 0.0)
    return ScanScene(name=name, field=fld, camera=camera or scan_camera(),
                     laser=laser or true_laser_geometry(),
                     microsteps=tuple(int(m) for m in default_rig().laser.frame_microsteps()),
                     seed=seed, look=look, sensor=sensor, supersample=supersample)


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class StripeTruth:
    """Ground truth of the stripe in every rendered frame (F frames, L image lines).

    ``orientation``: "rows" (lines are image rows v = 0..H-1, positions are u) or "columns"
    (lines are columns u, positions are v). ``pos_px`` (F, L): the stripe centre's sub-pixel
    position along each line (pixel centres at integers, OpenCV convention), NaN where the line
    has no lit stripe; ``xyz_mm`` (F, L, 3): the world point there (on the laser plane and on the
    surface). ``n_lit`` / ``n_shadowed`` (F, L): how many plane-surface crossings the line has
    that the laser lights / that lie in a laser shadow; where ``n_lit > 1`` ``pos_px`` holds the
    first along the line and the line is ambiguous. ``clean`` (F, L): the lines where the
    stripe is a single, well-defined profile: this line and the one on either side have exactly
    one crossing each, all lit, their positions differ by at most 1.5 px, and the point is not
    on a steep face (surface normal's Z >= 0.5). Elsewhere (near depth and height edges,
    on walls, at shadow borders) image pixels mix the stripe with what is beside it and a
    per-line position is ill-defined; measure extraction accuracy on clean lines. ``all_*``:
    every crossing (lit or not) as flat arrays: frame index, line, position px, world point,
    lit flag.
    """

    orientation: str
    microsteps: np.ndarray
    pos_px: np.ndarray
    xyz_mm: np.ndarray
    n_lit: np.ndarray
    n_shadowed: np.ndarray
    clean: np.ndarray
    all_frame: np.ndarray
    all_line: np.ndarray
    all_pos_px: np.ndarray
    all_xyz_mm: np.ndarray
    all_lit: np.ndarray

    def image_points(self, k: int) -> np.ndarray:
        """(u, v) px of frame ``k``'s truth, one row per image line (NaN where none)."""
        lines = np.arange(self.pos_px.shape[1], dtype=np.float64)
        pos = self.pos_px[k]
        if self.orientation == "rows":
            return np.stack([pos, lines], axis=-1)
        return np.stack([lines, pos], axis=-1)

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{k: getattr(self, k) for k in _TRUTH_KEYS})

    @classmethod
    def load(cls, path: Path) -> StripeTruth:
        with np.load(path) as z:
            kw = {k: z[k] for k in _TRUTH_KEYS}
        kw["orientation"] = str(kw["orientation"])
        return cls(**kw)


_TRUTH_KEYS = ("orientation", "microsteps", "pos_px", "xyz_mm", "n_lit", "n_shadowed", "clean",
               "all_frame", "all_line", "all_pos_px", "all_xyz_mm", "all_lit")


class ScanRenderer:
    """Renders the frames of a :class:`ScanScene` (see the module docstring for the model).

    Construction does the expensive, stepper-independent part once: every sample ray's surface
    point, its albedo and laser terms and the laser-off image (a few seconds for the stone pile
    at 2 x 2 supersampling). :meth:`frame` then renders one microstep in tens of milliseconds.
    """

    def __init__(self, scene: ScanScene) -> None:
        self.scene = scene
        cam, laser, fld, look = scene.camera, scene.laser, scene.field, scene.look
        s = scene.supersample
        w, h = cam.image_size
        self.size = (w, h)
        self.acc = _Accel(fld)
        xy = sample_rays(cam, s).reshape(-1, 2)
        d = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d = d @ cam.rotation
        centre = cam.centre_world_mm
        p = first_hits(fld, self.acc, centre, d)
        del d
        albedo = fld.albedo(p)
        amb = look.ambient_grey * albedo * look.lighting.factor(p[:, 0], p[:, 1])
        self.ambient = amb.reshape(h, s, w, s).mean(axis=(1, 3))
        del amb

        # laser terms of every sample in front of the laser (any microstep can be rendered, not
        # only the schedule's)
        r, phi = laser.polar(p)
        theta = np.radians(laser.angle_deg(np.array(scene.microsteps)))
        self.delta = 5.0 * look.beam_sigma_mm / max(float(r.min()), 1.0)
        keep = np.flatnonzero(np.abs(phi) < math.pi / 2)
        pk = p[keep]
        apex = laser.point
        to_apex = apex - pk
        rng_mm = np.linalg.norm(to_apex, axis=1)
        lam = np.sum(fld.normal(pk) * to_apex, axis=1) / rng_mm
        lit = lam > 0
        lit[lit] = laser_visible(fld, self.acc, pk[lit], apex)
        cos0 = math.cos(float(theta[0]))
        gain = (look.peak_grey / (cos0 * cos0)) * albedo[keep] * np.maximum(lam, 0.0) \
            * (apex[2] / rng_mm) * lit
        if look.speckle_contrast > 0:
            gain *= self._speckle(keep, (h * s, w * s))
        rows, cols = np.divmod(keep, w * s)
        pix = (rows // s) * w + cols // s
        nz = gain > 0
        order = np.argsort(phi[keep][nz], kind="stable")
        self.phi = phi[keep][nz][order]
        self.r = r[keep][nz][order]
        self.gain = gain[nz][order].astype(np.float32)
        self.pix = pix[nz][order].astype(np.int32)
        self.lit_fraction = float(lit.mean()) if lit.size else 1.0
        self._pixel_hits: np.ndarray | None = None
        self._vignette = self._vignette_map(scene.sensor.vignetting)

    def _vignette_map(self, amount: float) -> np.ndarray:
        return (1.0 - amount * radial_r2(self.size)).astype(np.float32)

    def _speckle(self, keep: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Fixed lognormal speckle (mean 1, sd/mean ~ contrast) of the kept samples."""
        look = self.scene.look
        rng = np.random.default_rng([self.scene.seed, 0x5BEC])
        z = rng.standard_normal(shape, dtype=np.float32)
        sig = look.speckle_grain_px * self.scene.supersample
        if sig > 0:
            z = cv2.GaussianBlur(z, (0, 0), sig)
            z /= max(float(z.std()), 1e-6)
        c = math.sqrt(math.log1p(look.speckle_contrast**2))
        return np.exp(c * z.ravel()[keep] - 0.5 * c * c)

    # --- frames ---------------------------------------------------------------------------------
    def stripe(self, microstep: int, frame_key: int = 0) -> np.ndarray:
        """The stripe's ideal radiance (H, W) float64 at ``microstep`` (before the sensor)."""
        look = self.scene.look
        th = math.radians(float(self.scene.laser.angle_deg(microstep)))
        i0, i1 = np.searchsorted(self.phi, [th - self.delta, th + self.delta])
        dist = self.r[i0:i1] * np.sin(self.phi[i0:i1] - th)
        val = self.gain[i0:i1] * np.exp(-0.5 * (dist / look.beam_sigma_mm) ** 2)
        if look.speckle_frame_contrast > 0 and i1 > i0:
            rng = np.random.default_rng([self.scene.seed, int(frame_key), 0x5BED])
            c = math.sqrt(math.log1p(look.speckle_frame_contrast**2))
            val = val * np.exp(c * rng.standard_normal(i1 - i0) - 0.5 * c * c)
        w, h = self.size
        s = self.scene.supersample
        img = np.bincount(self.pix[i0:i1], weights=val, minlength=w * h) / (s * s)
        return img.reshape(h, w)

    def ideal(self, microstep: int | None, frame_key: int = 0) -> np.ndarray:
        """Ideal radiance (H, W): ambient plus the stripe (``microstep=None``: laser off)."""
        if microstep is None:
            return self.ambient.copy()
        return self.ambient + self.stripe(microstep, frame_key)

    def sensor(self, ideal: np.ndarray, key: int, model: SensorModel | None = None) -> np.ndarray:
        """The sensor model of :func:`.render.sensor`, seeded by ``key`` >= -1.

        ``model`` overrides the scene's sensor (e.g. a noise-free one) without a new renderer.
        """
        model = model or self.scene.sensor
        img = ideal.astype(np.float32) * np.float32(model.gain)
        if model.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), model.blur_sigma_px,
                                   borderType=cv2.BORDER_REFLECT)
        if model.vignetting:
            img *= self._vignette if model.vignetting == self.scene.sensor.vignetting else \
                self._vignette_map(model.vignetting)
        if model.noise_sd > 0:
            rng = np.random.default_rng([self.scene.seed, int(key) + 1, 0x5E45])
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(model.noise_sd)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def laser_off(self, sensor: SensorModel | None = None) -> np.ndarray:
        """The 8-bit laser-off image (``sensor`` overrides the scene's sensor model)."""
        return self.sensor(self.ambient, -1, sensor)

    def frame(self, microstep: int, index: int = 0, sensor: SensorModel | None = None
              ) -> np.ndarray:
        """The 8-bit image at ``microstep``; ``index`` (the frame's number) seeds its noise and
        the speckle's change; ``sensor`` overrides the scene's sensor model."""
        return self.sensor(self.ideal(microstep, index), index, sensor)

    # --- frames as real images look (RealLook) -------------------------------------------------
    def _clutter(self, look: RealLook) -> np.ndarray:
        """(H, W) the clutter spots' light, grey levels (fixed for the scene)."""
        w, h = self.size
        out = np.zeros((h, w), np.float32)
        if look.clutter <= 0:
            return out
        rng = np.random.default_rng([self.scene.seed, 0xC1A7])
        n = int(look.clutter * w * h / 1000.0)
        xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
        rad, lev = rng.uniform(1.0, 4.0, n), rng.uniform(*look.clutter_levels, n)
        for x, y, r, v in zip(xs, ys, rad, lev, strict=True):  # a few hundred spots, once
            cv2.circle(out, (int(x), int(y)), int(round(r)), float(v), -1)
        return cv2.GaussianBlur(out, (0, 0), 0.7)

    def _like(self, stripe: np.ndarray | None, key: int, look: RealLook,
              sensor: SensorModel | None) -> np.ndarray:
        """The sensor's image of ambient + clutter (+ ``stripe``) with the options of ``look``:
        grey (H, W) or BGR (H, W, 3) uint8."""
        amb = self.ambient + self._clutter(look) if look.clutter > 0 else self.ambient
        las = np.zeros_like(amb) if stripe is None else stripe
        if not look.colour:
            return self._sensor_bloom(amb + las, key, look, sensor)
        gains = (*look.crosstalk_bg, 1.0)
        chans = [self._sensor_bloom(g_a * amb + g_l * las, 3 * key + c + 3, look, sensor)
                 for c, (g_a, g_l) in enumerate(zip(look.ambient_bgr, gains, strict=True))]
        return np.dstack(chans)

    def _sensor_bloom(self, ideal: np.ndarray, key: int, look: RealLook,
                      sensor: SensorModel | None) -> np.ndarray:
        if look.bloom_px > 0:  # the light above full scale spills into the neighbours
            over = np.maximum(ideal - 255.0, 0.0)
            ideal = ideal + cv2.GaussianBlur(over, (0, 0), look.bloom_px)
        return self.sensor(ideal, key, sensor)

    def _specular(self, stripe: np.ndarray, look: RealLook) -> np.ndarray:
        """The stripe's reflection of :class:`RealLook` (``specular`` > 0), (H, W)."""
        horizontal = self.scene.orientation == "columns"  # positions along v: shift rows
        shift = int(round(look.specular_offset_px))
        moved = np.roll(stripe, shift, axis=0 if horizontal else 1)
        n = stripe.shape[1] if horizontal else stripe.shape[0]
        a, b = (int(f * n) for f in look.specular_lines)
        mask = np.zeros(n, np.float32)
        mask[a:b] = look.specular
        return moved * (mask[None, :] if horizontal else mask[:, None])

    def frame_like(self, microstep: int, index: int = 0, look: RealLook = RealLook(),
                   sensor: SensorModel | None = None) -> np.ndarray:
        """The frame at ``microstep`` as a real camera would give it (:class:`RealLook`): grey
        (H, W) or, with ``look.colour``, BGR (H, W, 3), uint8. The truth is :meth:`truth`'s
        (the reflection and the clutter are not stripe). ``RealLook()`` gives :meth:`frame`."""
        stripe = self.stripe(microstep, index) * look.laser_gain
        if look.specular > 0:
            stripe = stripe + self._specular(stripe, look)
        return self._like(stripe, index, look, sensor)

    def laser_off_like(self, look: RealLook = RealLook(),
                       sensor: SensorModel | None = None) -> np.ndarray:
        """The laser-off frame of :meth:`frame_like` (clutter included)."""
        return self._like(None, -1, look, sensor)

    # --- truth ----------------------------------------------------------------------------------
    def pixel_hits(self) -> np.ndarray:
        """Surface points (H, W, 3) seen through the pixel centres (computed once)."""
        if self._pixel_hits is None:
            cam = self.scene.camera
            w, h = cam.image_size
            vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
            origin, d = cam.pixel_to_ray(np.stack([uu, vv], axis=-1).reshape(-1, 2))
            self._pixel_hits = first_hits(self.scene.field, self.acc, origin, d).reshape(h, w, 3)
        return self._pixel_hits

    def truth(self, microsteps: Sequence[int]) -> StripeTruth:
        """Stripe truth of the frames at ``microsteps`` (see :class:`StripeTruth`).

        Along every image line, the plane distance of the surface seen through neighbouring
        pixel centres changes sign where the stripe crosses: each bracket is refined with
        exact rays (Illinois), the crossings are checked for laser shadows, and the first lit
        crossing of every (frame, line) is its truth.
        """
        sc = self.scene
        orient = sc.orientation
        ms = np.asarray(microsteps, dtype=np.int64)
        hits = self.pixel_hits()
        if orient == "columns":
            hits = hits.transpose(1, 0, 2)  # lines = columns
        line, pos, kk, g_a, g_b = _brackets(hits, sc.laser, ms)
        kf, ln, xs, pts, lit = self._refine_crossings(line, pos, kk, g_a, g_b, ms, orient)
        return _stripe_truth(orient, ms, hits.shape[0], kf, ln, xs, pts, lit, sc.field)

    def _refine_crossings(self, line: np.ndarray, pos: np.ndarray, kk: np.ndarray,
                          g_a: np.ndarray, g_b: np.ndarray, ms: np.ndarray, orient: str):
        """Sub-pixel crossings of the brackets (line, pixel pos..pos+1, frame kk, plane
        distances g_a, g_b mm at the two ends): (frame, line, position px, world point mm,
        lit by the laser), sorted by frame, line and position, each crossing once."""
        cam, laser, fld = self.scene.camera, self.scene.laser, self.scene.field

        def uv_of(idx: np.ndarray, x: np.ndarray) -> np.ndarray:
            ln = line[idx].astype(np.float64)
            return np.stack([x, ln] if orient == "rows" else [ln, x], axis=-1)

        def g(idx: np.ndarray, x: np.ndarray) -> np.ndarray:
            origin, d = cam.pixel_to_ray(uv_of(idx, x))
            p = first_hits(fld, self.acc, origin, d)
            return laser.signed_distance(p, ms[kk[idx]])

        x, gx = _illinois(g, pos.astype(np.float64), pos + 1.0, g_a, g_b, xtol=1e-7, ftol=1e-9)
        real = np.abs(gx) < 1e-5  # the rest bracket a depth jump seen from the camera
        idx = np.flatnonzero(real)
        origin, d = cam.pixel_to_ray(uv_of(idx, x[idx]))
        pts = first_hits(fld, self.acc, origin, d)
        to_apex = laser.point - pts
        lam = np.sum(fld.normal(pts) * to_apex, axis=1)
        lit = lam > 0
        lit[lit] = laser_visible(fld, self.acc, pts[lit], laser.point)
        kf, ln, xs = kk[idx], line[idx], x[idx]
        srt = np.lexsort((xs, ln, kf))
        kf, ln, xs, pts, lit = kf[srt], ln[srt], xs[srt], pts[srt], lit[srt]
        # drop duplicates of one crossing found from two neighbouring pairs (an exact node hit)
        dup = np.zeros(kf.size, bool)
        dup[1:] = (kf[1:] == kf[:-1]) & (ln[1:] == ln[:-1]) & (np.abs(xs[1:] - xs[:-1]) < 1e-6)
        return kf[~dup], ln[~dup], xs[~dup], pts[~dup], lit[~dup]


def _brackets(hits: np.ndarray, laser: LaserGeometry, ms: np.ndarray):
    """Neighbouring pixel centres of a line between which the laser plane of a frame passes.

    ``hits`` (lines, positions, 3) are the surface points seen through the pixel centres,
    ``ms`` the frames' microsteps. Returns (line, pos, frame index, g_a, g_b): the plane
    distances (mm) at pixel ``pos`` and ``pos + 1`` have opposite signs (or one is zero).
    """
    n_pos = hits.shape[1]
    r, phi = laser.polar(hits)
    theta = np.radians(laser.angle_deg(ms))
    order = np.argsort(theta)
    th_sorted = theta[order]
    a, b = phi[:, :-1], phi[:, 1:]
    k0 = np.searchsorted(th_sorted, np.minimum(a, b), side="left")
    k1 = np.searchsorted(th_sorted, np.maximum(a, b), side="right")
    cnt = (k1 - k0).ravel()
    pair = np.repeat(np.arange(cnt.size), cnt)
    first = np.repeat(np.cumsum(cnt) - cnt, cnt)
    kk = order[np.repeat(k0.ravel(), cnt) + (np.arange(pair.size) - first)]
    line, pos = np.divmod(pair, n_pos - 1)
    g_a = r[line, pos] * np.sin(phi[line, pos] - theta[kk])
    g_b = r[line, pos + 1] * np.sin(phi[line, pos + 1] - theta[kk])
    ok = (g_a * g_b <= 0) & ~((g_a == 0) & (g_b == 0))
    return line[ok], pos[ok], kk[ok], g_a[ok], g_b[ok]


def _stripe_truth(orient: str, ms: np.ndarray, n_lines: int, kf: np.ndarray, ln: np.ndarray,
                  xs: np.ndarray, pts: np.ndarray, lit: np.ndarray,
                  fld: HeightField) -> StripeTruth:
    """The :class:`StripeTruth` of the crossings (frame kf, line ln, position xs px, world
    point pts mm, lit flag), sorted by frame, line and position."""
    f_n = ms.size
    pos_px = np.full((f_n, n_lines), np.nan)
    xyz = np.full((f_n, n_lines, 3), np.nan)
    n_lit = np.zeros((f_n, n_lines), np.int16)
    n_dark = np.zeros((f_n, n_lines), np.int16)
    np.add.at(n_lit, (kf[lit], ln[lit]), 1)
    np.add.at(n_dark, (kf[~lit], ln[~lit]), 1)
    li = np.flatnonzero(lit)
    key = kf[li] * n_lines + ln[li]
    _, first_i = np.unique(key, return_index=True)
    sel = li[first_i]
    pos_px[kf[sel], ln[sel]] = xs[sel]
    xyz[kf[sel], ln[sel]] = pts[sel]
    steep = np.ones((f_n, n_lines), bool)
    steep[kf[sel], ln[sel]] = fld.normal(pts[sel])[:, 2] < 0.5
    single = (n_lit == 1) & (n_dark == 0) & ~steep
    clean = single.copy()
    for sgn in (-1, 1):
        other = np.roll(single, -sgn, axis=1)
        jump = np.abs(np.roll(pos_px, -sgn, axis=1) - pos_px)
        with np.errstate(invalid="ignore"):
            clean &= other & (jump <= 1.5)
    clean[:, [0, -1]] = False
    return StripeTruth(orient, ms, pos_px, xyz, n_lit, n_dark, clean, kf.astype(np.int32),
                       ln.astype(np.int32), xs, pts, lit)


def scan_renderer(
    name: str = "beams", *, seed: int = 0, supersample: int = 2, saturated: bool = False,
    noise: bool = True, speckle: bool = True,
) -> ScanRenderer:
    """A :class:`ScanRenderer` of :func:`make_scan_scene` (the last three kept in memory)."""
    return _renderer(name, int(seed), int(supersample), bool(saturated), bool(noise),
                     bool(speckle))


@lru_cache(maxsize=3)
def _renderer(name: str, seed: int, supersample: int, saturated: bool, noise: bool,
              speckle: bool) -> ScanRenderer:
    return ScanRenderer(make_scan_scene(name, seed=seed, supersample=supersample,
                                        saturated=saturated, noise=noise, speckle=speckle))


# ---------------------------------------------------------------------------------------------
# Scan sets on disk
# ---------------------------------------------------------------------------------------------

SYNTH_START_TIME = "2024-05-01T10:00:00.000+00:00"


def _select_frames(schedule: tuple[int, ...], frames: int | None) -> list[int]:
    """The schedule itself, or ``frames`` positions spread evenly over it (both ends kept)."""
    if frames is None or frames >= len(schedule):
        return list(schedule)
    if frames < 1:
        raise ValueError("frames must be >= 1")
    idx = np.unique(np.rint(np.linspace(0, len(schedule) - 1, frames)).astype(int))
    return [schedule[i] for i in idx]


def scan_set(
    name: str = "beams", *, seed: int = 0, frames: int | None = None, supersample: int = 2,
    saturated: bool = False, noise: bool = True, speckle: bool = True,
) -> Path:
    """A rendered synthetic scan directory (cached under ``$DOZERVISION_CACHE``). Returns it.

    ``frames``: None renders the rig's whole schedule (275 frames, microsteps 0..334); a number
    renders that many stepper positions spread evenly over it (both ends kept; a reduced scan
    for tests). The other arguments are those of :func:`make_scan_scene`.

    The directory is a scan in the :mod:`dozervision.laser.scandir` format (``laser_off.png``,
    ``frame_0000.png`` ..., ``manifest.json`` with the rig's values, ``camera: null``, capture
    times 0.1 s apart, a fixed start time) plus the ground truth:

    * ``truth.json``: scene name, seed, orientation ("rows"), the camera (a JSON entry of
      :func:`dozervision.camera.files.camera_to_json`), the laser geometry
      (``LaserGeometry.to_json``), the height field's parameters (for ``beams`` the bars'
      extents and heights), the file names below;
    * ``truth/height.npz``: ``x_mm`` (nx,), ``y_mm`` (ny,), ``height_mm`` (ny, nx) float32, the
      true heights at the nodes of a 0.5 mm grid over the task space (X 0..1200, Y -500..0);
    * ``truth/camera.json`` and ``truth/scan_camera.yaml`` (the true camera, also as a camera
      file for ``--camera``), ``truth/laser.json`` (true geometry), ``truth/scene.json`` (every
      scene parameter);
    * ``truth/stripes.npz``: the per-frame stripe truth, :class:`StripeTruth` (frame axis in
      manifest order); read everything back with :func:`read_scan_truth`.
    """
    if name not in SCENES:
        raise ValueError(f"unknown scan scene {name!r}; known: {', '.join(SCENES)}")
    schedule = tuple(int(m) for m in default_rig().laser.frame_microsteps())
    chosen = _select_frames(schedule, frames)
    params = {"name": name, "seed": seed, "microsteps": chosen, "supersample": supersample,
              "saturated": saturated, "noise": noise, "speckle": speckle}

    def build(out: Path) -> None:
        renderer = scan_renderer(name, seed=seed, supersample=supersample, saturated=saturated,
                                 noise=noise, speckle=speckle)
        scan_id = scan_id_from_text(f"synth-{name}-s{seed}-{len(chosen)}f")
        _write_scan(out, renderer, chosen, scan_id=scan_id)
        _write_truth(out, renderer, chosen)

    return cached(f"scan-{name}", params, build, producer=__name__)


def _write_scan(out: Path, renderer: ScanRenderer, microsteps: list[int], scan_id: int) -> None:
    """The scan itself, in the :mod:`dozervision.laser.scandir` format (see :func:`scan_set`)."""
    write_png(out / "laser_off.png", renderer.laser_off(), compression=1)
    rows = []
    for i, m in enumerate(microsteps):
        fname = frame_name(i)
        write_png(out / fname, renderer.frame(m, i), compression=1)
        rows.append({"file": fname, "microstep": m, "t_s": round(0.25 + 0.1 * i, 6)})
    write_manifest(
        out, rows, scan_id=scan_id, start_time=SYNTH_START_TIME, complete=True, camera=None,
        rig=rig_metadata(default_rig()), image_size=renderer.scene.camera.image_size,
        extra={"source": "synthetic (dozervision.synth.scan)"},
    )


def _write_truth(out: Path, renderer: ScanRenderer, microsteps: list[int]) -> None:
    """The ground truth of a scan: ``truth.json`` and ``truth/`` (see :func:`scan_set`)."""
    scene = renderer.scene
    tdir = out / "truth"
    tdir.mkdir()
    xs, ys, hgt = scene.field.truth_grid()
    np.savez_compressed(tdir / "height.npz", x_mm=xs, y_mm=ys, height_mm=hgt)
    (tdir / "camera.json").write_text(json.dumps(camera_to_json(scene.camera), indent=1))
    save_camera(scene.camera, tdir / "scan_camera.yaml")
    (tdir / "laser.json").write_text(json.dumps(scene.laser.to_json(), indent=1))
    (tdir / "scene.json").write_text(json.dumps(scene.to_json(), indent=1))
    renderer.truth(microsteps).save(tdir / "stripes.npz")
    truth = {
        "scene": scene.name, "seed": scene.seed, "orientation": scene.orientation,
        "camera": camera_to_json(scene.camera), "laser": scene.laser.to_json(),
        "field": scene.field.params(), "n_frames": len(microsteps),
        "beam_sigma_mm": scene.look.beam_sigma_mm,
        "files": {"height": "truth/height.npz", "stripes": "truth/stripes.npz",
                  "camera": "truth/camera.json", "camera_file": "truth/scan_camera.yaml",
                  "laser": "truth/laser.json", "scene": "truth/scene.json"},
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=1))


@dataclass(frozen=True, eq=False)
class ScanTruth:
    """The ground truth of a :func:`scan_set` directory (see there for the files)."""

    scene: str
    seed: int
    orientation: str
    camera: CameraModel
    laser: LaserGeometry
    x_mm: np.ndarray
    y_mm: np.ndarray
    height_mm: np.ndarray
    stripes: StripeTruth
    field_params: dict

    def height_at(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """True height (mm) at world (X, Y), bilinear on the 0.5 mm grid; NaN outside it."""
        cell = float(self.x_mm[1] - self.x_mm[0])
        return _bilinear(self.height_mm, float(self.x_mm[0]), float(self.y_mm[0]), cell,
                         x_mm, y_mm, outside=np.nan)


def read_scan_truth(directory: str | Path) -> ScanTruth:
    """Read the ground truth of a synthetic scan directory made by :func:`scan_set`."""
    d = Path(directory)
    meta = json.loads((d / "truth.json").read_text())
    with np.load(d / meta["files"]["height"]) as z:
        xs, ys, hgt = z["x_mm"], z["y_mm"], z["height_mm"]
    return ScanTruth(
        scene=meta["scene"], seed=meta["seed"], orientation=meta["orientation"],
        camera=camera_from_json(meta["camera"], str(d / "truth.json")),
        laser=LaserGeometry.from_json(meta["laser"], str(d / "truth.json")),
        x_mm=xs, y_mm=ys, height_mm=hgt,
        stripes=StripeTruth.load(d / meta["files"]["stripes"]), field_params=meta["field"],
    )
