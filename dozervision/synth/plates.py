"""Synthetic target plates with exact truth: flat or tilted discs in a camera's image.

A :class:`Plate` is a disc of radius ``radius_mm`` centred on a world point, on a plane
tilted ``tilt_deg`` from the horizontal towards the azimuth ``azimuth_deg`` (from +X towards
+Y): the robot's plates as it pitches and rolls on the pile, a plate mounted off level, or
hundreds of pebbles in the sun. :func:`render_plates` draws them, supersampled and exact
(every sub-pixel's ray met with the plate's own plane, through the camera's distortion), on
a background that may hold a lamp, a dark hole or a white pillar (:class:`Patch`);
:func:`plate_centre_px` is the image of a plate's centre, the truth a centre measurement is
judged against. World frame of the rig (mm, Z up); pixels full-image (u right, v down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from dozervision.camera.model import CameraModel

__all__ = ["Patch", "Plate", "plate_centre_px", "plate_normal", "render_plates"]


@dataclass(frozen=True)
class Plate:
    """A disc: centre (world mm), radius mm, tilt from the horizontal and its azimuth (deg),
    grey level 0..255."""

    x_mm: float
    y_mm: float
    z_mm: float
    radius_mm: float
    grey: float = 220.0
    tilt_deg: float = 0.0
    azimuth_deg: float = 0.0

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.x_mm, self.y_mm, self.z_mm])


@dataclass(frozen=True)
class Patch:
    """A horizontal patch of the floor scene at height ``z_mm``: a disc (``half_width_mm`` 0)
    of radius ``radius_mm`` or an axis-aligned rectangle of half-sizes (radius, half_width),
    drawn before the plates at grey level ``grey`` (a lamp 255, a hole 0, a pillar 250)."""

    x_mm: float
    y_mm: float
    z_mm: float
    radius_mm: float
    grey: float
    half_width_mm: float = 0.0


def plate_normal(plate: Plate) -> np.ndarray:
    """The plate's upward unit normal (world)."""
    t, a = math.radians(plate.tilt_deg), math.radians(plate.azimuth_deg)
    return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


def plate_centre_px(camera: CameraModel, plate: Plate) -> tuple[float, float]:
    """The image (distorted px) of the plate's centre: the truth for a centre measurement."""
    u, v = camera.world_to_pixel(plate.centre[None, :])[0]
    return float(u), float(v)


def render_plates(
    camera: CameraModel, plates: list[Plate], background: float = 40.0,
    patches: tuple[Patch, ...] = (), supersample: int = 4, blur_px: float = 0.6,
    noise: float = 2.0, seed: int = 0,
) -> np.ndarray:
    """A uint8 grey image of the camera's size: ``background`` with ``patches``, then the
    ``plates`` (each covering what is behind it), each sub-pixel's coverage exact, averaged
    over ``supersample``^2 sub-pixels, blurred (Gaussian, ``blur_px``) and with Gaussian noise
    of sd ``noise`` grey levels."""
    w, h = camera.image_size
    img = np.full((h, w), float(background))
    for patch in patches:
        _draw(img, camera, _patch_box(camera, patch, w, h), supersample,
              lambda o, d, p=patch: _patch_cover(o, d, p), patch.grey)
    for plate in plates:
        _draw(img, camera, _plate_box(camera, plate, w, h), supersample,
              lambda o, d, p=plate: _plate_cover(o, d, p), plate.grey)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = img + np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


_SOFT_MM = 0.3  # half-width of the coverage ramp at a rim, mm (well under a sub-pixel)


def _draw(img: np.ndarray, camera: CameraModel, box: tuple[int, int, int, int] | None,
          s: int, cover, grey: float) -> None:
    if box is None:
        return
    u0, v0, u1, v1 = box
    u = u0 + (np.arange((u1 - u0) * s) + 0.5) / s - 0.5
    v = v0 + (np.arange((v1 - v0) * s) + 0.5) / s - 0.5
    uu, vv = np.meshgrid(u, v)
    origin, d = camera.pixel_to_ray(np.stack([uu.ravel(), vv.ravel()], axis=-1))
    cov = cover(origin, d).reshape(len(v), len(u))
    cov = cov.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
    win = img[v0:v1, u0:u1]
    win[...] = win * (1.0 - cov) + grey * cov


def _plate_cover(origin: np.ndarray, d: np.ndarray, plate: Plate) -> np.ndarray:
    n = plate_normal(plate)
    t = ((plate.centre - origin) @ n) / (d @ n)
    pts = origin + t[:, None] * d
    r = np.linalg.norm(pts - plate.centre, axis=1)
    return np.clip(0.5 - (r - plate.radius_mm) / (2 * _SOFT_MM), 0.0, 1.0)


def _patch_cover(origin: np.ndarray, d: np.ndarray, patch: Patch) -> np.ndarray:
    t = (patch.z_mm - origin[2]) / d[:, 2]
    x, y = origin[0] + t * d[:, 0] - patch.x_mm, origin[1] + t * d[:, 1] - patch.y_mm
    if patch.half_width_mm <= 0:
        dist = np.hypot(x, y) - patch.radius_mm
    else:
        dist = np.maximum(np.abs(x) - patch.radius_mm, np.abs(y) - patch.half_width_mm)
    return np.clip(0.5 - dist / (2 * _SOFT_MM), 0.0, 1.0)


def _box(camera: CameraModel, pts: np.ndarray, w: int, h: int) -> tuple[int, int, int, int] | None:
    uv = camera.world_to_pixel(pts)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - 3
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 4
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w), min(v1, h)
    return (u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None


def _plate_box(camera: CameraModel, plate: Plate, w: int, h: int):
    n = plate_normal(plate)
    a = np.cross(n, [0.0, 0.0, 1.0] if abs(n[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    phi = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    rim = plate.centre + 1.05 * plate.radius_mm * (np.cos(phi)[:, None] * a
                                                   + np.sin(phi)[:, None] * b)
    return _box(camera, rim, w, h)


def _patch_box(camera: CameraModel, patch: Patch, w: int, h: int):
    hw = patch.half_width_mm if patch.half_width_mm > 0 else patch.radius_mm
    xs = patch.x_mm + np.array([-1, 1, 1, -1]) * 1.05 * patch.radius_mm
    ys = patch.y_mm + np.array([-1, -1, 1, 1]) * 1.05 * hw
    return _box(camera, np.stack([xs, ys, np.full(4, patch.z_mm)], axis=-1), w, h)
