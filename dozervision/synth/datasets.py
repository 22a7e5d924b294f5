"""Seeded synthetic chessboard image sets with ground truth, written to disk and cached.

A data set is a directory of PNG images plus ``truth.json`` (the true camera as a JSON entry
of :func:`dozervision.camera.files.camera_to_json`, the true pose of every view and the true
pixel position of every inner corner). Sets are cached by :func:`.store.cached`: a second
request with the same seed and parameters, drawn by the same code, reuses the files. The
tracking sequences are :func:`dozervision.synth.tracking.tracking_set`, the laser scans
:func:`dozervision.synth.scan.scan_set`.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import camera_to_json
from dozervision.camera.model import CameraModel
from dozervision.synth.planar import Chessboard, render_chessboard
from dozervision.synth.render import SensorModel, sensor
from dozervision.synth.rigs import tracking_camera
from dozervision.synth.store import cached, write_png


def _rot_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle_rad)[0]


def random_board_poses(
    camera: CameraModel,
    board: Chessboard,
    n: int,
    rng: np.random.Generator,
    distance_mm: tuple[float, float] = (600.0, 1100.0),
    min_tilt_deg: float = 30.0,
    max_tilt_deg: float = 50.0,
    max_roll_deg: float = 20.0,
    margin_px: float = 8.0,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board -> camera poses spread over the image (corners first) with the board fully in view.

    View k aims the board centre at a cell of a 3x3 grid over the image, the four image
    corners first, so a set of 9 or more views reaches every part of the image.
    """
    w, h = camera.image_size
    centre_b = np.array([(board.cols - 1) / 2, (board.rows - 1) / 2, 0.0]) * board.square_mm
    cells = [(0, 0), (2, 0), (0, 2), (2, 2), (1, 1), (1, 0), (0, 1), (2, 1), (1, 2)]
    poses = []
    for k in range(n):
        cx, cy = cells[k % len(cells)]
        for _attempt in range(500):
            u = (cx + rng.uniform(0.0, 1.0)) * w / 3
            v = (cy + rng.uniform(0.0, 1.0)) * h / 3
            d = rng.uniform(*distance_mm)
            tilt = np.radians(rng.uniform(min_tilt_deg, max_tilt_deg))
            phi = rng.uniform(0, 2 * np.pi)
            r = _rot_about([np.cos(phi), np.sin(phi), 0.0], tilt) @ _rot_about(
                [0, 0, 1.0], np.radians(rng.uniform(-max_roll_deg, max_roll_deg))
            )
            xy = camera.pixel_to_normalized(np.array([u, v]))
            ray = np.array([xy[0], xy[1], 1.0])
            t = d * ray / np.linalg.norm(ray) - r @ centre_b
            outline = board.outline_mm() @ r.T + t
            if np.any(outline[:, 2] <= 50.0):
                continue
            px = camera.camera_to_pixel(outline)
            if (
                np.all(np.isfinite(px))
                and px[:, 0].min() >= margin_px and px[:, 0].max() <= w - 1 - margin_px
                and px[:, 1].min() >= margin_px and px[:, 1].max() <= h - 1 - margin_px
            ):
                poses.append((r, t))
                break
        else:
            raise RuntimeError("could not place the board in view; board too large?")
    return poses


def _background(camera: CameraModel, rng: np.random.Generator, level: float) -> np.ndarray:
    """A smooth, uneven background (a room behind the board): low-frequency variation."""
    w, h = camera.image_size
    small = rng.uniform(level * 0.6, level * 1.3, (6, 8))
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _board_set_params(
    seed: int, n: int, pattern: tuple[int, int], square_mm: float, camera: CameraModel,
    sensor_model: SensorModel, **more: object,
) -> dict:
    """What defines a chessboard set (its cache key, with the code that draws it)."""
    return {
        "seed": seed, "n": n, "pattern": list(pattern), "square": square_mm,
        "camera": camera_to_json(camera), "sensor": asdict(sensor_model), **more,
    }


def calibration_set(
    seed: int = 1,
    n_views: int = 20,
    pattern: tuple[int, int] = (9, 6),
    square_mm: float = 30.0,
    camera: CameraModel | None = None,
    sensor_model: SensorModel | None = None,
    distance_mm: tuple[float, float] = (600.0, 1100.0),
) -> Path:
    """Chessboard views at random poses for intrinsic calibration (cached). Returns the dir.

    ``distance_mm``: the range of the board centre's distance from the camera (mm); the
    default suits the tracking camera (f ~ 817 px), the scan camera (f ~ 1830 px) needs about
    (1300, 2000).

    Files: ``view_00.png`` ... and ``truth.json`` with ``camera`` (intrinsics), ``pattern``,
    ``square_mm``, and per view ``rotation``/``translation_mm`` (board -> camera) and
    ``corners_px`` (true inner-corner pixels, canonical order).
    """
    camera = camera or tracking_camera(with_floor_pose=False)
    sensor_model = sensor_model or SensorModel()
    params = _board_set_params(seed, n_views, pattern, square_mm, camera, sensor_model,
                               distance_mm=list(distance_mm))

    def build(out: Path) -> None:
        rng = np.random.default_rng(seed)
        board = Chessboard(pattern[0], pattern[1], square_mm)
        views = []
        poses = random_board_poses(camera, board, n_views, rng, distance_mm=distance_mm)
        for k, (r, t) in enumerate(poses):
            ideal = render_chessboard(camera, board, r, t, _background(camera, rng, 90.0))
            write_png(out / f"view_{k:02d}.png", sensor(ideal, sensor_model, rng))
            corners = camera.camera_to_pixel(board.object_points() @ r.T + t)
            views.append({
                "file": f"view_{k:02d}.png", "rotation": r.tolist(),
                "translation_mm": t.tolist(), "corners_px": corners.tolist(),
            })
        intrinsics = CameraModel(camera.image_size, camera.camera_matrix, camera.dist_coeffs)
        truth = {"camera": camera_to_json(intrinsics), "pattern": list(pattern),
                 "square_mm": square_mm, "views": views}
        (out / "truth.json").write_text(json.dumps(truth))

    return cached("calib", params, build, producer=__name__)


def floor_set(
    seed: int = 1,
    n_images: int = 1,
    pattern: tuple[int, int] = (7, 5),
    square_mm: float = 150.0,
    camera: CameraModel | None = None,
    sensor_model: SensorModel | None = None,
) -> Path:
    """A chessboard lying on the floor (world origin at its first inner corner), cached.

    Files: ``floor_0.png`` ... (independent noise, same pose) and ``truth.json`` with the true
    ``camera`` including its floor pose and ``corners_world_mm`` / ``corners_px``.
    """
    camera = camera or tracking_camera(with_floor_pose=True)
    sensor_model = sensor_model or SensorModel()
    params = _board_set_params(seed, n_images, pattern, square_mm, camera, sensor_model)

    def build(out: Path) -> None:
        rng = np.random.default_rng(seed)
        board = Chessboard(pattern[0], pattern[1], square_mm)
        # board frame -> world: X along the first row, board Y (down the rows) = world -Y
        flip = np.diag([1.0, -1.0, -1.0])
        r_board = camera.rotation @ flip
        t_board = camera.translation_mm
        files = []
        for k in range(n_images):
            bg = _background(camera, rng, 70.0)
            ideal = render_chessboard(camera, board, r_board, t_board, bg)
            write_png(out / f"floor_{k}.png", sensor(ideal, sensor_model, rng))
            files.append(f"floor_{k}.png")
        world = board.object_points() @ flip.T
        truth = {"camera": camera_to_json(camera), "pattern": list(pattern),
                 "square_mm": square_mm, "files": files,
                 "corners_world_mm": world.tolist(),
                 "corners_px": camera.world_to_pixel(world).tolist()}
        (out / "truth.json").write_text(json.dumps(truth))

    return cached("floor", params, build, producer=__name__)
