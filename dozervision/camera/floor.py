"""Floor pose: a chessboard lying on the floor -> world -> camera [R|t] (A.1, A.9).

World frame (SPEC.md): origin at the board's first inner corner, X along its first row, Z up
out of the floor, Y completing a right-handed frame; so inner corner (i, j) of the canonical
order lies at world (i * square, -j * square, 0) mm.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from dozervision.camera.chessboard import board_points
from dozervision.camera.model import CameraModel
from dozervision.errors import UserError

MAX_BOARD_MOTION_PX = 2.0


@dataclass(frozen=True)
class FloorResult:
    camera: CameraModel  # with the floor pose
    rms_px: float  # RMS 2-D reprojection error of the floor corners, px
    error_mm: tuple[float, float, float, float]  # mean|dX| sd|dX| mean|dY| sd|dY|, mm
    resolution_mm_per_px: float  # median pixel footprint on the floor under the board
    images_used: int
    camera_height_mm: float


def floor_world_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """World coordinates (N, 3) mm of the floor board's inner corners, canonical order."""
    return board_points(pattern, square_mm) * [1.0, -1.0, 1.0]  # board rows run along -Y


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
    mean = stack.mean(axis=0)
    moved = np.max(np.linalg.norm(stack - mean, axis=-1), axis=1)
    if np.any(moved > MAX_BOARD_MOTION_PX):
        k = int(np.argmax(moved))
        raise UserError(
            f"{names[k]}: the floor board is {moved[k]:.1f} px away from where the other "
            "images show it; give images of the board in one place"
        )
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
