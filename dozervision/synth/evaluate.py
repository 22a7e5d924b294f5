"""Measurements against the synthetic rig's ground truth, shared by the tests and `make bench`.

* a calibrated camera: :func:`camera_errors`;
* the tracker: :func:`track_sequence`, :func:`tracking_errors`, :func:`displacement_errors_pct`;
* a scan's height map: :func:`heightmap_errors`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import camera_from_json
from dozervision.camera.model import CameraModel
from dozervision.config import RigConfig, default_rig
from dozervision.tracking.tracker import FrameResult, TrackerModel, TrackerState, track_frame

FALSE_POSE_MM = 3.0  # a target reported this far from the truth is a false pose


# --------------------------------------------------------------------------------------------
# Cameras


@dataclass(frozen=True)
class CameraErrors:
    """A calibrated camera against the true one.

    ``intrinsics``: (name, true, recovered) of fx, fy, cx, cy in px; ``distortion``: the same
    of k1, k2, p1, p2, k3. ``centre_mm``: recovered minus true camera centre (world frame, mm).
    ``world_mm``: per plane height Z (mm), the distance (mm) between where the recovered and
    the true camera put the pixels of a grid over the image on that plane.
    """

    intrinsics: tuple[tuple[str, float, float], ...]
    distortion: tuple[tuple[str, float, float], ...]
    centre_mm: np.ndarray
    world_mm: dict[float, np.ndarray]


def camera_errors(
    recovered: CameraModel, true: CameraModel, heights_mm: tuple[float, ...] = (0.0, 190.0),
    grid: tuple[int, int] = (12, 9), margin_px: float = 20.0,
) -> CameraErrors:
    """Compare two cameras with floor poses (see :class:`CameraErrors`).

    What matters downstream is where a pixel lands on the floor and at the target height: the
    pixels compared are a ``grid`` (columns, rows) spanning the image ``margin_px`` in from its
    edges, mapped to world on each plane Z = ``heights_mm`` (exact ray-plane intersection).
    """
    intrinsics = tuple((name, getattr(true, attr), getattr(recovered, attr)) for name, attr in (
        ("fx (px)", "fx"), ("fy (px)", "fy"), ("cx (px)", "cx"), ("cy (px)", "cy")))
    distortion = tuple((n, float(true.dist_coeffs[k]), float(recovered.dist_coeffs[k]))
                       for k, n in enumerate(("k1", "k2", "p1", "p2", "k3")))
    w, h = true.image_size
    u, v = np.meshgrid(np.linspace(margin_px, w - 1 - margin_px, grid[0]),
                       np.linspace(margin_px, h - 1 - margin_px, grid[1]))
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    world = {float(z): np.linalg.norm(recovered.pixel_to_world(uv, z)
                                      - true.pixel_to_world(uv, z), axis=-1)
             for z in heights_mm}
    return CameraErrors(intrinsics, distortion,
                        recovered.centre_world_mm - true.centre_world_mm, world)


def track_sequence(
    directory: Path, camera: CameraModel | None = None, rig: RigConfig | None = None,
    **model_options,
) -> tuple[list[FrameResult], list]:
    """Track a cached synthetic sequence (``tracking_set``) frame by frame.

    With the true camera of the set unless ``camera`` (e.g. a calibration of it) is given;
    ``model_options`` go to :meth:`TrackerModel.from_rig` (``fixed_height``, ``height_map``).
    Returns the results and the true ``RobotState`` of every frame.
    """
    from dozervision.synth.tracking import read_truth

    meta = json.loads((directory / "truth.json").read_text())
    cam = camera_from_json(meta["camera"], str(directory / "truth.json")) if camera is None \
        else camera
    model = TrackerModel.from_rig(cam, rig or default_rig(), **model_options)
    truth = read_truth(directory)
    state = TrackerState()
    results = []
    for fname, st in zip(meta["files"], truth, strict=True):
        grey = cv2.imread(str(directory / fname), cv2.IMREAD_GRAYSCALE)
        res, state = track_frame(model, state, grey, st.t_s, st.frame)
        results.append(res)
    return results, truth


@dataclass(frozen=True)
class TrackingErrors:
    """Per-target errors of the poses reported (two entries per posed frame)."""

    centre_px: np.ndarray  # image of the circle centre vs the true one, px
    world_mm: np.ndarray  # world X, Y distance, mm
    heading_deg: np.ndarray  # one per posed frame, absolute, deg
    false_poses: int  # frames with a target more than FALSE_POSE_MM off

    def summary(self) -> dict[str, float]:
        return {
            "centre_px_median": float(np.median(self.centre_px)),
            "centre_px_p95": float(np.percentile(self.centre_px, 95)),
            "world_mm_median": float(np.median(self.world_mm)),
            "heading_deg_median": float(np.median(self.heading_deg)),
            "false_poses": self.false_poses,
        }


def pose_errors(pose, truth) -> tuple[list[float], list[float], float]:
    """One pose against the true ``RobotState``: centre errors (large, small) px, world errors
    (large, small) mm, and the absolute heading error in deg."""
    px = [math.dist(pose.large.centre_px, truth.large_px),
          math.dist(pose.small.centre_px, truth.small_px)]
    mm = [math.hypot(pose.x_c_mm - truth.x_c_mm, pose.y_c_mm - truth.y_c_mm),
          math.hypot(pose.x_b_mm - truth.x_b_mm, pose.y_b_mm - truth.y_b_mm)]
    heading = abs((pose.heading_deg - truth.heading_deg + 180.0) % 360.0 - 180.0)
    return px, mm, heading


def tracking_errors(results: list[FrameResult], truth: list) -> TrackingErrors:
    px, mm, hd, false = [], [], [], 0
    for r, t in zip(results, truth, strict=True):
        if r.pose is None:
            continue
        e_px, e_mm, e_hd = pose_errors(r.pose, t)
        px += e_px
        mm += e_mm
        false += max(e_mm) > FALSE_POSE_MM
        hd.append(e_hd)
    return TrackingErrors(np.array(px), np.array(mm), np.array(hd), false)


def displacement_errors_pct(results: list[FrameResult], truth: list) -> dict[str, float]:
    """Table A.3-style moves (``moves`` scene): per pair, (measured - true) / true in %.

    The robot stands still at pose ``NAMEa`` then ``NAMEb`` for several frames; the measured
    position of each is the mean over its frames.
    """
    by_label: dict[str, list] = {}
    for r, t in zip(results, truth, strict=True):
        if r.pose is not None and t.label:
            by_label.setdefault(t.label, []).append((r.pose, t))
    out = {}
    for name in sorted({lbl[:-1] for lbl in by_label}):
        if f"{name}a" not in by_label or f"{name}b" not in by_label:
            continue
        (p0, t0), (p1, t1) = zip(*by_label[f"{name}a"], strict=True), zip(
            *by_label[f"{name}b"], strict=True)
        meas = math.hypot(np.mean([p.x_c_mm for p in p1]) - np.mean([p.x_c_mm for p in p0]),
                          np.mean([p.y_c_mm for p in p1]) - np.mean([p.y_c_mm for p in p0]))
        true = math.hypot(t1[0].x_c_mm - t0[0].x_c_mm, t1[0].y_c_mm - t0[0].y_c_mm)
        out[name] = (meas - true) / true * 100.0
    return out


# --------------------------------------------------------------------------------------------
# Height maps


#: smooth cells (issue figure): the true height varies by less than this ...
SMOOTH_RANGE_MM = 0.5
#: ... within this distance of the cell's centre
SMOOTH_RADIUS_MM = 3.0


@dataclass(frozen=True)
class HeightMapErrors:
    """A height map against the true height field (mm; fractions 0..1 of the scanned cells).

    ``scanned``: cells of the map inside the swept area (the stretch between the first and
    last frame's floor stripe, within the camera's view); ``measured``/``known``: fraction of
    them with points / with a height (filled included). ``mae_*``: mean |map - true cell
    mean| over measured cells (``all``), measured smooth cells (``smooth``) and filled cells
    (``filled``, NaN if none); ``bias_mm``: mean signed error of the measured cells;
    ``p99_mm``: 99th percentile of |error| over measured cells.
    """

    scanned_cells: int
    measured: float
    known: float
    mae_all_mm: float
    mae_smooth_mm: float
    mae_filled_mm: float
    bias_mm: float
    p99_mm: float
    smooth_cells: int

    def as_dict(self) -> dict:
        return {k: (round(v, 5) if isinstance(v, float) else v)
                for k, v in self.__dict__.items()}


def true_cell_means(truth, hm, samples: int = 4) -> np.ndarray:
    """Mean true height (mm) of each cell of ``hm``: ``samples`` x ``samples`` points a cell."""
    off = ((np.arange(samples) + 0.5) / samples - 0.5) * hm.cell_mm
    xx = hm.x_mm[None, :, None, None] + off[None, None, None, :]
    yy = hm.y_mm[:, None, None, None] + off[None, None, :, None]
    xx, yy = np.broadcast_arrays(xx, yy)
    return truth.height_at(xx, yy).mean(axis=(2, 3))


def true_volume_cm3(truth, hm, cells: np.ndarray) -> float:
    """True volume (cm^3) above the floor over the ``cells`` (bool (ny, nx)) of ``hm``'s grid."""
    return float(np.nansum(true_cell_means(truth, hm)[cells]) * hm.cell_mm**2 / 1000.0)


def smooth_cells(truth, hm, range_mm: float = SMOOTH_RANGE_MM,
                 radius_mm: float = SMOOTH_RADIUS_MM) -> np.ndarray:
    """(ny, nx) bool: cells whose true height varies by < ``range_mm`` within ``radius_mm``."""
    from scipy import ndimage

    node = float(truth.x_mm[1] - truth.x_mm[0])
    r = int(round(radius_mm / node))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = xx**2 + yy**2 <= r * r
    h = np.asarray(truth.height_mm, dtype=np.float64)
    spread = ndimage.maximum_filter(h, footprint=disc) - ndimage.minimum_filter(h, footprint=disc)
    ix = np.rint((hm.x_mm - truth.x_mm[0]) / node).astype(np.intp)
    iy = np.rint((hm.y_mm - truth.y_mm[0]) / node).astype(np.intp)
    inside_x = (ix >= 0) & (ix < h.shape[1])
    inside_y = (iy >= 0) & (iy < h.shape[0])
    out = np.zeros(hm.shape, bool)
    sub = spread[np.ix_(iy[inside_y], ix[inside_x])] < range_mm
    out[np.ix_(inside_y, inside_x)] = sub
    return out


def scanned_cells(hm, camera: CameraModel, laser, microsteps: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: cells between the first and last frame's floor stripe that the camera
    sees (cell centre at Z = 0 inside the image):
    :func:`dozervision.laser.heightmap.scanned_area`, the area ``reprocess`` reports its
    coverage over too."""
    from dozervision.laser.heightmap import scanned_area

    return scanned_area(hm.grid, camera, laser, microsteps)


def heightmap_errors(hm, truth, microsteps: np.ndarray | None = None) -> HeightMapErrors:
    """``hm`` (a :class:`~dozervision.laser.heightmap.HeightMap`) against a scan's truth
    (:func:`~dozervision.synth.scan.read_scan_truth`); ``microsteps`` default to the truth's."""
    ms = truth.stripes.microsteps if microsteps is None else microsteps
    area = scanned_cells(hm, truth.camera, truth.laser, ms)
    true = true_cell_means(truth, hm)
    err = hm.height_mm - true
    meas = hm.measured & area & np.isfinite(true)
    smooth = meas & smooth_cells(truth, hm)
    fill = hm.filled & area & np.isfinite(true)
    e = err[meas]

    def mae(mask: np.ndarray) -> float:
        return float(np.abs(err[mask]).mean()) if mask.any() else math.nan

    n = int(area.sum())
    return HeightMapErrors(
        scanned_cells=n,
        measured=float((hm.measured & area).sum() / n) if n else 0.0,
        known=float((hm.known & area).sum() / n) if n else 0.0,
        mae_all_mm=mae(meas), mae_smooth_mm=mae(smooth), mae_filled_mm=mae(fill),
        bias_mm=float(e.mean()) if e.size else math.nan,
        p99_mm=float(np.percentile(np.abs(e), 99)) if e.size else math.nan,
        smooth_cells=int(smooth.sum()),
    )
