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

from dozervision.camera import CameraModel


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
