"""Ray generation, lighting and the sensor model of the synthetic rig.

Each output pixel is the mean of ``S x S`` sub-pixel samples. For every sample the exact
undistorted ray is computed once per camera (distortion inverted exactly, so the image is what
the lens model predicts, not an approximation of it) and cached. Scenes turn rays into
radiance (grey levels 0-255 as floats), lit unevenly by a :class:`Lighting`; :func:`sensor`
then applies what a real camera adds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from dozervision.camera.model import CameraModel


@dataclass(frozen=True)
class SensorModel:
    """What the camera adds to the ideal image. Grey levels on a 0-255 scale."""

    blur_sigma_px: float = 0.6  # optical point spread (Gaussian sd), px
    vignetting: float = 0.25  # relative fall-off at the image corner (cos^4-like, quadratic)
    noise_sd: float = 2.0  # additive Gaussian read/shot noise, grey levels
    gain: float = 1.0


@dataclass(frozen=True)
class Lighting:
    """Uneven illumination of the scene: a lamp above ``centre_xy_mm`` (world, mm).

    The light falls off as ``1 / (1 + r^2 / falloff_mm^2)`` with the horizontal distance ``r``
    from the lamp (1.0 under it); with the defaults it loses ~30 % across the task space and
    ~40 % at the far corner of the view, on top of the sensor's vignetting.
    ``falloff_mm = inf`` is uniform light.
    """

    centre_xy_mm: tuple[float, float] = (80.0, -40.0)
    falloff_mm: float = 1900.0

    def factor(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Relative illumination (0..1] at world points (X, Y) mm."""
        x_mm, y_mm = np.asarray(x_mm), np.asarray(y_mm)
        if not math.isfinite(self.falloff_mm):
            return np.ones(np.broadcast(x_mm, y_mm).shape, dtype=np.float32)
        dx = x_mm - self.centre_xy_mm[0]
        dy = y_mm - self.centre_xy_mm[1]
        return (1.0 / (1.0 + (dx * dx + dy * dy) / self.falloff_mm**2)).astype(np.float32)


@lru_cache(maxsize=4)
def _sample_grid(
    size: tuple[int, int], k_bytes: bytes, d_bytes: bytes, supersample: int
) -> np.ndarray:
    k = np.frombuffer(k_bytes).reshape(3, 3)
    d = np.frombuffer(d_bytes)
    cam = CameraModel(size, k, d)
    w, h = size
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5  # sub-pixel sample centres, px
    u = (np.arange(w)[:, None] + offs[None, :]).ravel()
    v = (np.arange(h)[:, None] + offs[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)  # (h*s, w*s): a supersampled image grid
    xy = cam.pixel_to_normalized(np.stack([uu, vv], axis=-1))
    xy.setflags(write=False)
    return xy


def sample_rays(camera: CameraModel, supersample: int = 3) -> np.ndarray:
    """Undistorted normalised coordinates (x', y') of every sub-pixel sample.

    Returns an array of shape (H*S, W*S, 2), laid out as a supersampled image: the camera-frame
    ray of a sample is (x', y', 1). Cached per camera.
    """
    return _sample_grid(
        camera.image_size,
        np.asarray(camera.camera_matrix, dtype=np.float64).tobytes(),
        np.asarray(camera.dist_coeffs, dtype=np.float64).tobytes(),
        int(supersample),
    )


def downsample(radiance: np.ndarray, supersample: int) -> np.ndarray:
    """Average S x S blocks of a supersampled image (the pixel's area integral)."""
    s = supersample
    h, w = radiance.shape[0] // s, radiance.shape[1] // s
    return radiance.reshape(h, s, w, s).mean(axis=(1, 3))


def radial_r2(size: tuple[int, int]) -> np.ndarray:
    """Squared distance (H, W) float64 of every pixel from the image centre, 1 at the corners.

    ``size`` is (width, height) px; the vignetting of :class:`SensorModel` is
    ``1 - vignetting * radial_r2``.
    """
    w, h = size
    yy, xx = np.mgrid[0:h, 0:w]
    hw, hh = (w - 1) / 2, (h - 1) / 2
    return ((xx - hw) ** 2 + (yy - hh) ** 2) / (hw**2 + hh**2)


def sensor(ideal: np.ndarray, model: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Ideal radiance (H, W) float grey levels -> an 8-bit camera image."""
    img = ideal.astype(np.float64) * model.gain
    if model.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), model.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if model.vignetting:
        h, w = img.shape
        img *= 1.0 - model.vignetting * radial_r2((w, h))
    if model.noise_sd > 0:
        img = img + rng.normal(0.0, model.noise_sd, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
