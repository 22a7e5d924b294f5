"""Camera model: intrinsics, lens distortion, floor pose, and exact pixel <-> world mappings.

Frames and units
----------------
* Pixel coordinates ``(u, v)`` in px, origin at the centre of the top-left pixel, ``v`` down
  (OpenCV's convention).
* Normalised image coordinates ``(x', y')`` = camera-frame ``(x/z, y/z)`` (A.2, A.3).
* Camera frame: x right, y down, z along the optical axis, in mm.
* World frame (SPEC.md): origin at the floor board's first inner corner, X along the board's
  first row, Z up out of the floor, Y completing a right-handed frame; mm. The floor pose maps
  world -> camera, ``p_cam = R @ p_world + t`` (A.1).

Distortion follows OpenCV's model (A.4-A.8), with the rational (k4-k6) and thin-prism
(s1-s4) terms when present. Every function here is vectorised over any leading shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from dozervision.errors import UserError

__all__ = [
    "CameraModel",
    "distort_normalized",
    "undistort_normalized",
]

# OpenCV's distortion vector layout: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]
_VALID_DIST_LENGTHS = (4, 5, 8, 12, 14)


def _as_points(points: np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.shape[-1:] != (dim,):
        raise ValueError(f"{name} must have shape (..., {dim}), got {arr.shape}")
    return arr


def _full_dist(dist: np.ndarray) -> np.ndarray:
    """Pad an OpenCV distortion vector to its 14-element form (zeros for absent terms)."""
    d = np.zeros(14)
    d[: dist.size] = dist
    if d[12] != 0.0 or d[13] != 0.0:
        raise ValueError("tilted-sensor distortion (tauX, tauY) is not supported")
    return d


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply lens distortion to undistorted normalised coordinates (A.4-A.6).

    ``xy`` has shape (..., 2); returns distorted normalised coordinates of the same shape.
    """
    xy = _as_points(xy, 2, "xy")
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = _full_dist(np.ravel(dist))[:12]
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
    return np.stack([xd, yd], axis=-1)


def _distort_jacobian(xy: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, ...]:
    """Analytic Jacobian of :func:`distort_normalized`: (dxd/dx, dxd/dy, dyd/dx, dyd/dy)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d[:12]
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    a = 1 + k1 * r2 + k2 * r4 + k3 * r4 * r2
    b = 1 + k4 * r2 + k5 * r4 + k6 * r4 * r2
    da = k1 + 2 * k2 * r2 + 3 * k3 * r4
    db = k4 + 2 * k5 * r2 + 3 * k6 * r4
    radial = a / b
    d_radial = (da * b - a * db) / (b * b)  # d(radial)/d(r2)
    prism_x = 2 * (s1 + 2 * s2 * r2)
    prism_y = 2 * (s3 + 2 * s4 * r2)
    j11 = radial + 2 * x * x * d_radial + 2 * p1 * y + 6 * p2 * x + x * prism_x
    j12 = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y + y * prism_x
    j21 = 2 * x * y * d_radial + 2 * p1 * x + 2 * p2 * y + x * prism_y
    j22 = radial + 2 * y * y * d_radial + 6 * p1 * y + 2 * p2 * x + y * prism_y
    return j11, j12, j21, j22


def undistort_normalized(
    xy_distorted: np.ndarray, dist: np.ndarray, tol: float = 1e-12, max_iter: int = 30
) -> np.ndarray:
    """Invert the distortion model exactly (A.4-A.5 solved for x', y').

    ``xy_distorted`` has shape (..., 2). OpenCV's iterative undistortion (in C) does the bulk;
    every result is then checked against the forward model, and points not yet within ``tol``
    (normalised units; 1e-12 is ~1e-9 px) get Newton steps with the analytic Jacobian. Points
    that still do not converge — only outside the region where the lens model is invertible —
    come back as NaN rather than as a wrong value.
    """
    target = _as_points(xy_distorted, 2, "xy_distorted")
    d = _full_dist(np.ravel(dist))
    if not np.any(d):
        return target.copy()
    flat = np.ascontiguousarray(target.reshape(-1, 1, 2))
    n_terms = 12 if d[8:12].any() else (8 if d[5:8].any() else 5)
    xy = cv2.undistortPoints(flat, _EYE3, d[:n_terms], None, _EYE3, _EYE3, _UNDISTORT_CRITERIA)
    xy = xy.reshape(-1, 2)
    flat_target = flat.reshape(-1, 2)
    bad = ~(np.max(np.abs(distort_normalized(xy, d) - flat_target), axis=-1) < tol)
    if bad.any():
        idx = np.flatnonzero(bad)
        sub, goal = xy[idx], flat_target[idx]
        sub = np.where(np.isfinite(sub), sub, goal)
        for _ in range(max_iter):
            res = distort_normalized(sub, d) - goal
            ok = np.max(np.abs(res), axis=-1) < tol
            if ok.all():
                break
            j11, j12, j21, j22 = _distort_jacobian(sub, d)
            det = j11 * j22 - j12 * j21
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                step = np.stack(
                    [(j22 * res[:, 0] - j12 * res[:, 1]) / det,
                     (j11 * res[:, 1] - j21 * res[:, 0]) / det],
                    axis=-1,
                )
            sub = np.where(ok[:, None], sub, sub - step)
        ok = np.max(np.abs(distort_normalized(sub, d) - goal), axis=-1) < tol
        xy[idx] = np.where(ok[:, None], sub, np.nan)
    return xy.reshape(target.shape)


_EYE3 = np.eye(3)
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-14)


def _frozen(arr: np.ndarray | None, shape: tuple[int, ...] | None = None) -> np.ndarray | None:
    if arr is None:
        return None
    out = np.array(arr, dtype=np.float64)
    if shape is not None:
        out = out.reshape(shape)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class CalibrationInfo:
    """How a camera model was obtained (kept in the calibration file, informational)."""

    date: str = ""
    rms_px: float = float("nan")  # RMS of the 2-D per-point reprojection error, px
    views_used: int = 0
    pattern: tuple[int, int] = (0, 0)  # inner corners, columns x rows
    square_mm: float = float("nan")
    # standard deviation of each intrinsic, by name (fx, fy, cx, cy, k1, ...), px or unitless
    std_intrinsics: dict[str, float] = field(default_factory=dict)
    per_view_rms_px: tuple[float, ...] = ()
    floor_rms_px: float = float("nan")
    floor_error_mm: tuple[float, float, float, float] = ()  # mean|dX| sd|dX| mean|dY| sd|dY|
    flags: str = ""


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera: image size, intrinsics, distortion and (once known) floor pose.

    ``rotation`` (3x3) and ``translation_mm`` (3,) map world -> camera (A.1); both are None
    until ``calibrate-floor`` has been run.
    """

    image_size: tuple[int, int]  # (width, height), px
    camera_matrix: np.ndarray  # 3x3, px
    dist_coeffs: np.ndarray  # OpenCV order k1 k2 p1 p2 k3 [k4 k5 k6 [s1..s4]]
    rotation: np.ndarray | None = None
    translation_mm: np.ndarray | None = None
    info: CalibrationInfo = field(default_factory=CalibrationInfo)

    def __post_init__(self) -> None:
        w, h = (int(v) for v in self.image_size)
        object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "camera_matrix", _frozen(self.camera_matrix, (3, 3)))
        dist = np.ravel(np.asarray(self.dist_coeffs, dtype=np.float64))
        if dist.size not in _VALID_DIST_LENGTHS:
            raise ValueError(f"distortion must have 4, 5, 8, 12 or 14 terms, got {dist.size}")
        _full_dist(dist)
        object.__setattr__(self, "dist_coeffs", _frozen(dist))
        if (self.rotation is None) != (self.translation_mm is None):
            raise ValueError("floor pose needs both rotation and translation")
        if self.rotation is not None:
            rot = _frozen(self.rotation, (3, 3))
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
                raise ValueError("rotation is not a proper rotation matrix")
            object.__setattr__(self, "rotation", rot)
            object.__setattr__(self, "translation_mm", _frozen(self.translation_mm, (3,)))

    # --- intrinsics -------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @property
    def has_floor_pose(self) -> bool:
        return self.rotation is not None

    def with_floor_pose(self, rotation: np.ndarray, translation_mm: np.ndarray) -> CameraModel:
        return replace(self, rotation=rotation, translation_mm=translation_mm)

    def check_image_size(self, width: int, height: int, source: str) -> None:
        """Raise a UserError when ``source`` is not of the calibrated image size."""
        if (int(width), int(height)) != self.image_size:
            cw, ch = self.image_size
            raise UserError(
                f"{source}: image is {width}x{height} px but the camera was calibrated "
                f"for {cw}x{ch} px"
            )

    def _require_pose(self) -> tuple[np.ndarray, np.ndarray]:
        if self.rotation is None or self.translation_mm is None:
            raise UserError(
                "the camera file has no floor pose: run `dozervision calibrate-floor` first"
            )
        return self.rotation, self.translation_mm

    @property
    def centre_world_mm(self) -> np.ndarray:
        """Camera centre in the world frame, mm (C = -R^T t)."""
        rot, t = self._require_pose()
        return -rot.T @ t

    # --- pixel <-> normalised -------------------------------------------------------------------
    def pixel_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted normalised coordinates (A.10-A.11)."""
        uv = _as_points(uv, 2, "uv")
        k = self.camera_matrix
        y_d = (uv[..., 1] - k[1, 2]) / k[1, 1]
        x_d = (uv[..., 0] - k[0, 2] - k[0, 1] * y_d) / k[0, 0]
        return undistort_normalized(np.stack([x_d, y_d], axis=-1), self.dist_coeffs)

    def normalized_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (..., 2) -> distorted pixels (A.4-A.8)."""
        xd = distort_normalized(xy, self.dist_coeffs)
        k = self.camera_matrix
        u = k[0, 0] * xd[..., 0] + k[0, 1] * xd[..., 1] + k[0, 2]
        v = k[1, 1] * xd[..., 1] + k[1, 2]
        return np.stack([u, v], axis=-1)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels -> the pixels an ideal (distortion-free) camera with K would see."""
        xy = self.pixel_to_normalized(uv)
        k = self.camera_matrix
        return np.stack(
            [k[0, 0] * xy[..., 0] + k[0, 1] * xy[..., 1] + k[0, 2], k[1, 1] * xy[..., 1] + k[1, 2]],
            axis=-1,
        )

    def undistort_image(self, image: np.ndarray) -> np.ndarray:
        """Remove lens distortion from a whole image (same K). Slow-ish: not for hot loops."""
        h, w = image.shape[:2]
        self.check_image_size(w, h, "image")
        return cv2.undistort(image, self.camera_matrix, self.dist_coeffs)

    # --- camera frame --------------------------------------------------------------------------
    def camera_to_pixel(self, p_cam_mm: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) in mm -> distorted pixels (A.2-A.8)."""
        p = _as_points(p_cam_mm, 3, "p_cam_mm")
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[..., :2] / p[..., 2:3]
        return self.normalized_to_pixel(xy)

    # --- world frame ---------------------------------------------------------------------------
    def world_to_camera(self, p_world_mm: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera frame (A.1), mm."""
        rot, t = self._require_pose()
        p = _as_points(p_world_mm, 3, "p_world_mm")
        return p @ rot.T + t

    def world_to_pixel(self, p_world_mm: np.ndarray) -> np.ndarray:
        """World points (..., 3) in mm -> distorted pixels."""
        return self.camera_to_pixel(self.world_to_camera(p_world_mm))

    def pixel_to_ray(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (..., 2) -> rays in the world frame: (origin (3,), unit directions (..., 3)).

        Without a floor pose the rays are in the camera frame (origin 0).
        """
        xy = self.pixel_to_normalized(uv)
        d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
        d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
        if self.rotation is None:
            return np.zeros(3), d_cam
        return self.centre_world_mm, d_cam @ self.rotation  # R^T d for row vectors

    def pixel_to_world(self, uv: np.ndarray, z_mm: float | np.ndarray = 0.0) -> np.ndarray:
        """Pixels (..., 2) -> world points (..., 3) on the plane Z = z_mm (mm).

        The exact ray-plane intersection; it generalises A.10-A.16 (which fix Z) to any
        height, after removing distortion. ``z_mm`` may be an array broadcastable to the
        points' leading shape.
        """
        self._require_pose()
        origin, d = self.pixel_to_ray(uv)
        z = np.asarray(z_mm, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (z - origin[2]) / d[..., 2]
        pts = origin + s[..., None] * d
        pts[..., 2] = np.broadcast_to(z, pts.shape[:-1])
        return pts

    def floor_resolution_mm_per_px(self, uv: np.ndarray, z_mm: float = 0.0) -> np.ndarray:
        """Size of one pixel on the plane Z = z_mm at pixels ``uv``: sqrt of its area, mm/px."""
        uv = _as_points(uv, 2, "uv")
        pu = self.pixel_to_world(uv + [0.5, 0.0], z_mm) - self.pixel_to_world(uv - [0.5, 0.0], z_mm)
        pv = self.pixel_to_world(uv + [0.0, 0.5], z_mm) - self.pixel_to_world(uv - [0.0, 0.5], z_mm)
        area = np.abs(pu[..., 0] * pv[..., 1] - pu[..., 1] * pv[..., 0])
        return np.sqrt(area)
