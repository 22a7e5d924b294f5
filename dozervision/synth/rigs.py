"""True cameras of the synthetic reference rig (what a calibration should recover).

Numbers follow the reference rig of SPEC.md and the thesis's Tables A.1-A.2: a 640x480
tracking camera with f ~ 817 px about 2.37 m above the floor (~3 mm/px). The principal point
is deliberately off the image centre and fx != fy, so a calibration that merely returns the
image centre or a square pixel is caught. Distortion is that of Table A.1 with its p2 taken as
a plausible -0.001 (the table's -0.10 would displace the corners by ~30 px).
"""

from __future__ import annotations

import cv2
import numpy as np

from dozervision.camera.model import CameraModel


def floor_pose(
    centre_world_mm: tuple[float, float, float], tilt_deg: tuple[float, float], yaw_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera rotation and translation of an overhead camera looking down at Z = 0.

    The camera's x axis is near world +X and its y axis near world -Y (so image v runs along
    -Y), tilted by small angles about X and Y and turned by ``yaw_deg`` about Z.
    """
    down = np.diag([1.0, -1.0, -1.0])  # camera z = -Z (looking down), camera y = -Y
    rx = cv2.Rodrigues(np.array([np.radians(tilt_deg[0]), 0.0, 0.0]))[0]
    ry = cv2.Rodrigues(np.array([0.0, np.radians(tilt_deg[1]), 0.0]))[0]
    rz = cv2.Rodrigues(np.array([0.0, 0.0, np.radians(yaw_deg)]))[0]
    r_cam_world = rx @ ry @ down @ rz.T
    c = np.asarray(centre_world_mm, dtype=np.float64)
    return r_cam_world, -r_cam_world @ c


def tracking_camera(with_floor_pose: bool = True) -> CameraModel:
    """The synthetic rig's true tracking camera (640x480, ~3 mm/px at the floor)."""
    k = np.array([[817.6, 0.0, 323.4], [0.0, 816.2, 236.9], [0.0, 0.0, 1.0]])
    dist = np.array([-0.10, 0.67, -0.0020, -0.0010, -0.0047])
    if not with_floor_pose:
        return CameraModel((640, 480), k, dist)
    # above the middle of the task space; world origin at the floor board's first corner
    rot, t = floor_pose((530.0, -330.0, 2373.0), (0.7, -3.9), 0.8)
    return CameraModel((640, 480), k, dist, rot, t)


def scan_camera(with_floor_pose: bool = True) -> CameraModel:
    """The synthetic rig's true laser-scan camera (1024x768, ~1.3 mm/px at the floor).

    The thesis's Dragonfly2 with its 8.5 mm lens (A.6.5): 4.65 um pixels give f ~ 1828 px. It
    hangs 2.35 m above the floor (at X 556, Y -210 mm, tilted ~1 deg so that it looks at the
    middle of the task space, X 600, Y -250), its long image side along world X, so its view
    (X -57..1275 mm, Y -763..254 mm on the floor) holds the 1200 x 500 mm task space with a
    margin (the task space's corners image at u 44..972, v 187..582). Image u runs along world
    +X and v along -Y: the laser stripe, a line across the task space along Y, runs down the
    image rows (one stripe position per row). Barrel distortion of a short lens (~11 px at the
    image corners), decentring terms, a principal point off the centre and fx != fy, like
    :func:`tracking_camera`.
    """
    k = np.array([[1831.7, 0.0, 515.2], [0.0, 1829.3, 381.6], [0.0, 0.0, 1.0]])
    dist = np.array([-0.162, 0.21, 0.0006, -0.0004, -0.09])
    if not with_floor_pose:
        return CameraModel((1024, 768), k, dist)
    rot, t = floor_pose((556.0, -210.0, 2350.0), (0.9, -1.2), -0.6)
    return CameraModel((1024, 768), k, dist, rot, t)
