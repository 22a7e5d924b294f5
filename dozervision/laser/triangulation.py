"""Triangulation with the exact model: each stripe pixel's camera ray meets its laser plane.

The exact model (SPEC pipeline 4, the default): the scan camera is calibrated (intrinsics and
floor pose), and the laser plane of every stepper position comes from
the stepper geometry (:class:`~dozervision.laser.plane.LaserGeometry`). A stripe point (u, v) of
the frame taken at microstep m is the point where the ray of pixel (u, v) meets the plane of m:
a 3-D world point, X along the task space, Y across it, Z the height above the floor (world
frame of SPEC.md, mm).

* :func:`triangulate_frame` - one extracted :class:`~.stripe.Stripe` -> (N, 3) points;
* :func:`stripe_band` - the search band of every image line for a set of microsteps, from the
  floor line of each plane (its intersection with Z = 0) to the line of the tallest expected
  material (Z = ``h_max_mm``), both projected into the image, plus a margin;
* :func:`extract_scan` - every frame of a scan directory: laser-off subtracted, band computed,
  stripe extracted (the (u, v) px and microstep of every point, kept for calibration);
* :func:`triangulate_scan` - :func:`extract_scan` then :func:`triangulate_frame` for every frame:
  all the scan's points and the count per frame.

Pixel coordinates are full-image px of the image as captured (distorted), u to the right, v
down, pixel centres at integers; the camera model removes the distortion when it forms a ray.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dozervision.camera.model import CameraModel
from dozervision.errors import UserError
from dozervision.laser.plane import LaserGeometry, stripe_orientation
from dozervision.laser.scandir import Scan, read_scan
from dozervision.laser.stripe import DEFAULT_ESTIMATOR, Stripe, extract_stripe

__all__ = [
    "DEFAULT_BAND_MARGIN_PX",
    "DEFAULT_H_MAX_MM",
    "ScanStripes",
    "extract_scan",
    "stripe_band",
    "triangulate_frame",
    "triangulate_points",
    "triangulate_scan",
]

DEFAULT_H_MAX_MM = 60.0  # tallest material the search band allows for, mm above the floor
DEFAULT_BAND_MARGIN_PX = 8.0  # band margin beyond the floor and h_max lines, px


def triangulate_points(
    uv: np.ndarray, microsteps: np.ndarray | float, camera: CameraModel, laser: LaserGeometry
) -> np.ndarray:
    """World points (..., 3) mm where the rays of pixels ``uv`` (..., 2) meet their planes.

    ``uv``: distorted full-image px; ``microsteps``: the stepper position of each point
    (broadcasting against ``uv``'s leading shape). NaN where a ray is parallel to its plane or
    meets it behind the camera. The camera needs a floor pose (world frame).
    """
    if not camera.has_floor_pose:
        raise UserError("the camera file has no floor pose: run `dozervision calibrate-floor` "
                        "first")
    origin, dirs = camera.pixel_to_ray(np.asarray(uv, dtype=np.float64))
    return laser.ray_plane(origin, dirs, microsteps)


def triangulate_frame(
    stripe: Stripe, camera: CameraModel, laser: LaserGeometry, microstep: float,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """The world points (N, 3) mm of one frame's stripe taken at stepper position ``microstep``.

    One point per valid line of ``stripe`` (``stripe.points_uv(mask)`` order: line order, only
    lines with a stripe position and, if given, ``mask`` true), each the intersection of that
    pixel's camera ray with the laser plane of ``microstep`` (world frame, mm). Rows are NaN
    where a ray misses the plane (parallel, or behind the camera).
    """
    uv = stripe.points_uv(mask)
    if len(uv) == 0:
        return np.empty((0, 3))
    return triangulate_points(uv, float(microstep), camera, laser)


def _world_y_range(camera: CameraModel, z_mm: tuple[float, float]) -> tuple[float, float]:
    """World Y range (mm) the image border sees on the planes Z = z_mm[0] and z_mm[1]."""
    w, h = camera.image_size
    t = np.linspace(0.0, 1.0, 17)
    u, v = t * (w - 1), t * (h - 1)
    zu, zv = np.zeros_like(u), np.zeros_like(v)
    border = np.concatenate([np.stack([u, zu], 1), np.stack([u, zu + h - 1], 1),
                             np.stack([zv, v], 1), np.stack([zv + w - 1, v], 1)])
    ys = []
    for z in z_mm:
        p = camera.pixel_to_world(border, z)
        ys.append(p[np.isfinite(p[:, 1]), 1])
    y = np.concatenate(ys)
    if y.size == 0:
        raise ValueError("the camera's image does not see the floor")
    span = float(y.max() - y.min())
    return float(y.min() - 0.1 * span), float(y.max() + 0.1 * span)


def stripe_band(
    camera: CameraModel,
    laser: LaserGeometry,
    microsteps: np.ndarray | float,
    *,
    orientation: str | None = None,
    z_range_mm: tuple[float, float] = (0.0, DEFAULT_H_MAX_MM),
    margin_px: float = DEFAULT_BAND_MARGIN_PX,
    samples: int = 257,
) -> np.ndarray:
    """Search band of every image line for each microstep: (F, n_lines, 2) inclusive px limits.

    For each microstep m the laser plane crosses the planes Z = ``z_range_mm[0]`` (the floor)
    and Z = ``z_range_mm[1]`` (the tallest expected material, mm) in two world lines; both are
    projected into the (distorted) image, sampled at ``samples`` points across the world Y the
    image sees, and interpolated at every image line (row v for ``"rows"``, column u for
    ``"columns"``). The band is the stretch between the two positions widened by ``margin_px``
    on either side; it is NaN (the line is not searched) on lines neither projected line
    reaches. ``orientation`` defaults to :func:`~dozervision.laser.plane.stripe_orientation`.
    The band of a single microstep (a scalar) is (n_lines, 2).
    """
    ms = np.asarray(microsteps, dtype=np.float64)
    scalar = ms.ndim == 0
    ms = ms.reshape(-1)
    if orientation is None:
        orientation = stripe_orientation(laser, camera, ms)
    w, h = camera.image_size
    n_lines = h if orientation == "rows" else w
    z = np.asarray(z_range_mm, dtype=np.float64)
    y0, y1 = _world_y_range(camera, (float(z.min()), float(z.max())))
    y = np.linspace(y0, y1, samples)
    # world lines: (F, 2 heights, samples, 3)
    x = laser.floor_x(ms[:, None, None], y[None, None, :], z[None, :, None])
    yy = np.broadcast_to(y, x.shape)
    zz = np.broadcast_to(z[None, :, None], x.shape)
    uv = camera.world_to_pixel(np.stack([x, yy, zz], axis=-1))
    # in front of the camera only
    cam_z = camera.world_to_camera(np.stack([x, yy, zz], axis=-1))[..., 2]
    uv[cam_z <= 0] = np.nan
    line_c, pos_c = (1, 0) if orientation == "rows" else (0, 1)
    lines = np.arange(n_lines, dtype=np.float64)
    pos = np.full((len(ms), 2, n_lines), np.nan)
    for f in range(len(ms)):
        for k in range(2):
            ln, ps = uv[f, k, :, line_c], uv[f, k, :, pos_c]
            ok = np.isfinite(ln) & np.isfinite(ps)
            if ok.sum() < 2:
                continue
            order = np.argsort(ln[ok])
            pos[f, k] = np.interp(lines, ln[ok][order], ps[ok][order], left=np.nan, right=np.nan)
    lo = np.nanmin(pos, axis=1) - margin_px
    hi = np.nanmax(pos, axis=1) + margin_px
    band = np.stack([lo, hi], axis=-1)
    band[~np.isfinite(pos).any(axis=1)] = np.nan
    return band[0] if scalar else band


@dataclass(frozen=True, eq=False)
class ScanStripes:
    """The stripe points of every frame of a scan, before triangulation.

    ``uv`` (N, 2): distorted full-image px of every stripe point, frames in manifest order and
    lines in order within a frame; ``frame`` (N,): the index of each point's frame (into
    ``microsteps``); ``microsteps`` (F,): absolute stepper position of each frame; ``line``
    (N,): the image line (row v for ``"rows"``) of each point; ``ambiguous`` (N,): the line had
    a second beam piece; ``counts`` (F,): points per frame; ``orientation``: of the stripe.
    """

    uv: np.ndarray
    frame: np.ndarray
    line: np.ndarray
    ambiguous: np.ndarray
    microsteps: np.ndarray
    counts: np.ndarray
    orientation: str

    @property
    def point_microsteps(self) -> np.ndarray:
        """The stepper position of every point (N,), microsteps."""
        return self.microsteps[self.frame]

    def triangulate(self, camera: CameraModel, laser: LaserGeometry) -> np.ndarray:
        """All points (N, 3), world mm, with this camera and laser geometry."""
        if len(self.uv) == 0:
            return np.empty((0, 3))
        return triangulate_points(self.uv, self.point_microsteps.astype(np.float64), camera,
                                  laser)


def _as_scan(scan_dir: str | os.PathLike | Scan) -> Scan:
    return scan_dir if isinstance(scan_dir, Scan) else read_scan(Path(scan_dir))


def extract_scan(
    scan_dir: str | os.PathLike | Scan,
    camera: CameraModel,
    laser: LaserGeometry,
    *,
    estimator: str = DEFAULT_ESTIMATOR,
    band: str | np.ndarray | None = None,
    h_max_mm: float = DEFAULT_H_MAX_MM,
    margin_px: float = DEFAULT_BAND_MARGIN_PX,
    orientation: str | None = None,
    **extract_kw,
) -> ScanStripes:
    """Extract the stripe of every frame of a scan directory (laser-off subtracted).

    ``band``: None, the geometric band of :func:`stripe_band` for each frame's microstep (floor
    line to ``h_max_mm`` mm, plus ``margin_px`` px), computed with ``laser`` and ``camera``;
    ``"full"``, every whole line (use it while the geometry is still only nominal); or an array
    for :func:`~dozervision.laser.stripe.extract_stripe` (one (lo, hi), an (n_lines, 2) band for all
    frames, or (F, n_lines, 2)). ``orientation`` defaults to the geometry's. Other keywords go to
    :func:`~dozervision.laser.stripe.extract_stripe` (``threshold_fraction``, ``min_peak``, ...).
    """
    scan = _as_scan(scan_dir)
    if scan.image_size is not None:
        camera.check_image_size(*scan.image_size, str(scan.manifest_path))
    ms = scan.microsteps
    if orientation is None:
        orientation = stripe_orientation(laser, camera, ms)
    if band is None:
        bands = stripe_band(camera, laser, ms, orientation=orientation,
                            z_range_mm=(0.0, h_max_mm), margin_px=margin_px) if len(ms) else None
    elif isinstance(band, str):
        if band != "full":
            raise ValueError(f"band must be None, 'full' or an array, got {band!r}")
        bands = None
    else:
        b = np.asarray(band, dtype=np.float64)
        bands = b if b.ndim == 3 else np.broadcast_to(b, (len(ms),) + b.shape)
    off = scan.load_laser_off()
    uvs, frames, lines, amb, counts = [], [], [], [], np.zeros(len(ms), np.int64)
    for k, fr in enumerate(scan.frames):
        img = scan.load_frame(fr)
        s = extract_stripe(img, off, orientation=orientation,
                           band=None if bands is None else bands[k], estimator=estimator,
                           **extract_kw)
        keep = s.valid
        uvs.append(s.points_uv())
        lines.append(np.flatnonzero(keep))
        amb.append(s.ambiguous[keep])
        frames.append(np.full(int(keep.sum()), k, np.int64))
        counts[k] = int(keep.sum())
    if uvs:
        uv = np.concatenate(uvs)
        frame = np.concatenate(frames)
        line = np.concatenate(lines)
        ambiguous = np.concatenate(amb)
    else:
        uv, frame, line = np.empty((0, 2)), np.empty(0, np.int64), np.empty(0, np.int64)
        ambiguous = np.empty(0, bool)
    return ScanStripes(uv, frame, line, ambiguous, ms, counts, orientation)


def triangulate_scan(
    scan_dir: str | os.PathLike | Scan,
    camera: CameraModel,
    laser: LaserGeometry,
    *,
    estimator: str = DEFAULT_ESTIMATOR,
    band: str | np.ndarray | None = None,
    h_max_mm: float = DEFAULT_H_MAX_MM,
    margin_px: float = DEFAULT_BAND_MARGIN_PX,
    **extract_kw,
) -> tuple[np.ndarray, np.ndarray]:
    """All stripe points of a scan, triangulated with the exact model.

    Reads the scan directory, subtracts the laser-off image, extracts the stripe of every frame
    within its search band (see :func:`extract_scan` for ``band``, ``h_max_mm``, ``margin_px``
    and the extraction keywords) and meets every stripe pixel's ray with its frame's plane.
    Returns ``(points, counts)``: (N, 3) world points, mm, frames in manifest order (NaN rows
    where a ray misses its plane), and the number of points of each frame (F,).
    """
    stripes = extract_scan(scan_dir, camera, laser, estimator=estimator, band=band,
                           h_max_mm=h_max_mm, margin_px=margin_px, **extract_kw)
    return stripes.triangulate(camera, laser), stripes.counts
