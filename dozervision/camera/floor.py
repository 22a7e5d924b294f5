"""Floor pose: a chessboard lying on the floor -> world -> camera [R|t] (A.1, A.9).

World frame (SPEC.md): origin at the board's first inner corner, X along its first row, Z up
out of the floor, Y completing a right-handed frame; so inner corner (i, j) of the canonical
order lies at world (i * square, -j * square, 0) mm.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from dozervision.camera.chessboard import board_points
from dozervision.camera.model import CameraModel
from dozervision.errors import UserError

MAX_BOARD_MOTION_PX = 2.0
#: the plausibility checks of a floor pose against the rig (:func:`floor_pose_warnings`)
HEIGHT_TOLERANCE = 0.10  # camera height vs the rig's nominal height, relative
MAX_TILT_DEG = 15.0  # optical axis from straight down (an overhead camera)
RMS_FACTOR = 5.0  # floor reprojection RMS vs the intrinsic calibration's ...
RMS_FLOOR_PX = 0.1  # ... and above this, px (a tiny intrinsic RMS is not a yardstick)
TASK_SPACE_OUTSIDE = 0.02  # fraction of the task space that may lie outside the image


@dataclass(frozen=True)
class FloorResult:
    camera: CameraModel  # with the floor pose
    rms_px: float  # RMS 2-D reprojection error of the floor corners, px
    error_mm: tuple[float, float, float, float]  # mean|dX| sd|dX| mean|dY| sd|dY|, mm
    resolution_mm_per_px: float  # median pixel footprint on the floor under the board
    images_used: int
    camera_height_mm: float
    warnings: tuple[str, ...] = field(default_factory=tuple)  # see floor_pose_warnings


def floor_world_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """World coordinates (N, 3) mm of the floor board's inner corners, canonical order."""
    return board_points(pattern, square_mm) * [1.0, -1.0, 1.0]  # board rows run along -Y


def check_board_still(stack: np.ndarray, names: list[str]) -> None:
    """The floor board must be in one place in every image (corners ``stack``, (images, N, 2)
    px). The image that moved is named: the one farthest from the median of all images (with
    two images neither is the majority, so both are named)."""
    if len(stack) < 2:
        return
    ref = np.median(stack, axis=0)
    off = np.max(np.linalg.norm(stack - ref, axis=-1), axis=1)
    if len(stack) == 2:
        apart = float(np.max(np.linalg.norm(stack[1] - stack[0], axis=-1)))
        if apart > MAX_BOARD_MOTION_PX:
            raise UserError(
                f"{names[1]}: the floor board is {apart:.1f} px away from where {names[0]} "
                "shows it; give images of the board in one place")
        return
    k = int(np.argmax(off))
    if off[k] > MAX_BOARD_MOTION_PX:
        raise UserError(
            f"{names[k]}: the floor board is {off[k]:.1f} px away from where the other "
            "images show it; give images of the board in one place")


def calibrate_floor(
    camera: CameraModel,
    corners_px: list[np.ndarray],
    pattern: tuple[int, int],
    square_mm: float,
    names: list[str] | None = None,
) -> FloorResult:
    """Solve the floor pose from the corners of one or more images of the same floor board.

    Several images of the board in the same place are averaged corner by corner (their noise
    averages out); a board that moved between images is an error.
    """
    names = names or [f"image {k}" for k in range(len(corners_px))]
    stack = np.stack([np.asarray(c, dtype=np.float64).reshape(-1, 2) for c in corners_px])
    check_board_still(stack, names)
    mean = stack.mean(axis=0)
    world = floor_world_points(pattern, square_mm)
    img = mean.reshape(-1, 1, 2)
    k_mat, dist = np.asarray(camera.camera_matrix), np.asarray(camera.dist_coeffs)
    ok, rvec, tvec = cv2.solvePnP(world, img, k_mat, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise UserError("the floor pose could not be solved from the board's corners")
    rvec, tvec = cv2.solvePnPRefineLM(world, img, k_mat, dist, rvec, tvec)
    rot = cv2.Rodrigues(rvec)[0]
    t = tvec.ravel()
    posed = camera.with_floor_pose(rot, t)
    if posed.centre_world_mm[2] <= 0:
        raise UserError(
            "the floor board is seen from below (camera under the floor?): check the image"
        )
    proj = posed.world_to_pixel(world)
    rms = float(np.sqrt(np.mean(np.sum((proj - mean) ** 2, axis=-1))))
    # A.2.1's figure: corners back-projected onto Z = 0 against their true world position
    back = posed.pixel_to_world(mean, 0.0)
    dx, dy = np.abs(back[:, 0] - world[:, 0]), np.abs(back[:, 1] - world[:, 1])
    err = (float(dx.mean()), float(dx.std()), float(dy.mean()), float(dy.std()))
    res = float(np.median(posed.floor_resolution_mm_per_px(mean, 0.0)))
    info = replace(posed.info, floor_rms_px=rms, floor_error_mm=err)
    posed = replace(posed, info=info)
    return FloorResult(posed, rms, err, res, len(corners_px), float(posed.centre_world_mm[2]))


def floor_pose_warnings(
    result: FloorResult, intrinsic_rms_px: float, *, expected_height_mm: float | None = None,
    task_space_mm: tuple[float, float, float, float] | None = None,
) -> list[str]:
    """What makes a floor pose implausible for the rig (each a one-line warning).

    * the camera height above the board differs from ``expected_height_mm`` (the rig file's
      nominal height of this camera, None: not checked) by more than HEIGHT_TOLERANCE;
    * the optical axis is more than MAX_TILT_DEG from straight down (world Z must point up
      to an overhead camera; a board held up at an angle makes a tilted "floor");
    * the floor reprojection RMS is more than RMS_FACTOR x ``intrinsic_rms_px`` (and above
      RMS_FLOOR_PX): the intrinsics are another camera's, or the board is not flat;
    * more than TASK_SPACE_OUTSIDE of the task space ``task_space_mm`` = (x_min, x_max,
      y_min, y_max) at Z = 0 lies behind the camera or outside the image: the world frame is
      not where the rig puts it (``--pattern 5x7`` for a 7x5 board turns it by 90 deg).
    """
    cam = result.camera
    out = []
    h = result.camera_height_mm
    if expected_height_mm is not None and abs(h / expected_height_mm - 1) > HEIGHT_TOLERANCE:
        out.append(
            f"the camera is {h:.0f} mm above the floor board, but the rig file says "
            f"{expected_height_mm:.0f} mm ({100 * (h / expected_height_mm - 1):+.0f} %): is "
            "the board lying flat on the floor, and is the camera file this camera's?")
    axis = np.asarray(cam.rotation).T @ np.array([0.0, 0.0, 1.0])  # optical axis, world frame
    tilt = float(np.degrees(np.arccos(np.clip(-axis[2], -1.0, 1.0))))
    if tilt > MAX_TILT_DEG:
        out.append(
            f"the camera looks {tilt:.0f} deg away from straight down at the floor board "
            f"(more than {MAX_TILT_DEG:g}): was the board lying flat on the floor?")
    rms = result.rms_px
    if (np.isfinite(intrinsic_rms_px) and rms > RMS_FACTOR * intrinsic_rms_px
            and rms > RMS_FLOOR_PX):
        out.append(
            f"the floor board's reprojection RMS {rms:.3f} px is {rms / intrinsic_rms_px:.0f}x "
            f"the intrinsic calibration's {intrinsic_rms_px:.3f} px: is the camera file this "
            "camera's, and the board flat?")
    if task_space_mm is not None:
        outside = task_space_outside(cam, task_space_mm)
        if outside > TASK_SPACE_OUTSIDE:
            x0, x1, y0, y1 = task_space_mm
            out.append(
                f"{100 * outside:.0f} % of the task space (X {x0:g}..{x1:g} mm, Y {y0:g}..{y1:g}"
                " mm) is outside the camera's view: the world frame is not where the rig "
                "expects it; check --pattern (columns along the board's first row, world X) "
                "and that the board lies at the task space's corner")
    return out


def task_space_outside(camera: CameraModel,
                       task_space_mm: tuple[float, float, float, float]) -> float:
    """The fraction of the floor rectangle (x_min, x_max, y_min, y_max) mm at Z = 0 that lies
    behind ``camera`` or outside its image (sampled on a 41 x 21 grid)."""
    x0, x1, y0, y1 = task_space_mm
    gx, gy = np.meshgrid(np.linspace(x0, x1, 41), np.linspace(y0, y1, 21))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=-1)
    p_cam = camera.world_to_camera(pts)
    w, h = camera.image_size
    # beyond the image corners' field angle the distortion polynomial may fold points back
    # into the image: those are outside whatever pixel they land on
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], dtype=np.float64)
    r_max = float(np.max(np.linalg.norm(camera.pixel_to_normalized(corners), axis=-1)))
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.linalg.norm(p_cam[:, :2] / p_cam[:, 2:3], axis=-1)
        uv = camera.camera_to_pixel(p_cam)
        inside = ((p_cam[:, 2] > 0) & (r <= r_max) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1)
                  & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1))
    return float(1.0 - inside.mean())
