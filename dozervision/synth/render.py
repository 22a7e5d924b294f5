"""Ray generation and the sensor model of the synthetic rig.

Each output pixel is the mean of ``S x S`` sub-pixel samples. For every sample the exact
undistorted ray is computed once per camera (distortion inverted exactly, so the image is what
the lens model predicts, not an approximation of it) and cached. Scenes turn rays into
radiance (grey levels 0-255 as floats); :func:`sensor` then applies what a real camera adds.
"""

from __future__ import annotations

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


def sensor(ideal: np.ndarray, model: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Ideal radiance (H, W) float grey levels -> an 8-bit camera image."""
    img = ideal.astype(np.float64) * model.gain
    if model.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), model.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if model.vignetting:
        h, w = img.shape
        yy, xx = np.mgrid[0:h, 0:w]
        hw, hh = (w - 1) / 2, (h - 1) / 2
        r2 = ((xx - hw) ** 2 + (yy - hh) ** 2) / (hw**2 + hh**2)
        img *= 1.0 - model.vignetting * r2
    if model.noise_sd > 0:
        img = img + rng.normal(0.0, model.noise_sd, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
