"""Robot pose from the two targets, frame by frame, with the adaptive region of interest (A.2.2).

A pure step function: ``track_frame(model, state, grey, t_s, frame) -> (result, new_state)``.
:class:`TrackerModel` holds what is fixed for a run (camera, target geometry, limits);
:class:`TrackerState` what one frame hands to the next (the ROI, the last pose). The live loop
(:mod:`dozervision.tracking.session`) is a thin shell around it.

:class:`Pose` and :class:`FrameResult` are the one in-memory form of a frame's pose: the tracker
makes them, the pose log (:mod:`dozervision.tracking.poselog`) writes and reads them back, and
:func:`dozervision.tracking.session.pose_message` turns them into the POSE message for PC1.

ROI policy: the whole frame is searched until both targets are found; then a window centred on
the midpoint of the two targets, of half-size half their separation plus the large target's
radius plus a motion margin, follows them every frame. A frame in which they are not found
doubles the window about its centre, step by step, back to the full frame. Every frame gets
exactly one result: ``tracked`` (found in the window that followed them), ``reacquired`` (found
by a larger search after a lost frame, or first found), or ``lost`` (no pose; never a stale one).

Target heights (:mod:`dozervision.tracking.target_height`): the targets are found on the plane
of the rig's target height; unless the model is built with ``fixed_height``, each pose's targets
are then moved along their rays to the heights measured from their images (the first posed
frames, on the bare floor, calibrate each target's effective radius), and the pose carries the
heights, the pitch they imply and where they came from (``height_status``).

World frame and units: see docs/coordinate-frames.md: mm, heading in degrees from +X towards +Y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dozervision.camera.model import CameraModel
from dozervision.config import RigConfig
from dozervision.tracking import target_height as th
from dozervision.tracking.targets import (
    Blob,
    Ellipse,
    Finder,
    PlaneMapper,
    TargetFit,
    TargetGeometry,
    agree_tilt,
    find_blobs,
    refine_targets,
)

__all__ = [
    "LOST",
    "REACQUIRED",
    "STATUSES",
    "TRACKED",
    "FrameResult",
    "Pose",
    "TrackerModel",
    "TrackerState",
    "track_frame",
]

TRACKED, REACQUIRED, LOST = "tracked", "reacquired", "lost"
STATUSES = (TRACKED, REACQUIRED, LOST)  #: every frame's result has exactly one of these


@dataclass(frozen=True)
class Pose:
    """The robot's pose from one frame (world frame, mm; heading in deg; v_b in mm/s).

    ``x_c_mm, y_c_mm``: the large target (robot centre); ``x_b_mm, y_b_mm``: the small one (blade
    edge); ``heading_deg`` = atan2(y_b - y_c, x_b - x_c) (A.17); ``v_b_mm_s`` the backward
    difference of x_b over the previous frame's timestamp (NaN when the previous frame had no
    pose); ``x_a_mm`` = x_b + delta_a cos(heading), where h_a is taken. ``large`` and ``small``
    are the target fits the pose was measured from; a pose read back from a pose log has none.
    ``z_c_mm``, ``z_b_mm``: the large and small target's heights (world Z, mm); ``pitch_deg``
    = asin((z_b - z_c) / centre_to_blade), blade end up positive; ``height_status`` where
    they come from: "measured" (from this frame's images, filtered), "assumed" (the rig's
    target height, pitch 0: ``--fixed-height``, or while the heights calibrate) or "unknown"
    (NaN; a pose log written before the heights were logged).
    """

    t_s: float
    frame: int
    x_c_mm: float
    y_c_mm: float
    x_b_mm: float
    y_b_mm: float
    heading_deg: float
    v_b_mm_s: float
    x_a_mm: float
    large: TargetFit | None = None
    small: TargetFit | None = None
    z_c_mm: float = math.nan
    z_b_mm: float = math.nan
    pitch_deg: float = math.nan
    height_status: str = th.UNKNOWN

    @property
    def separation_mm(self) -> float:
        return math.hypot(self.x_b_mm - self.x_c_mm, self.y_b_mm - self.y_c_mm)


@dataclass(frozen=True)
class FrameResult:
    """What the tracker made of one frame: ``status`` one of :data:`STATUSES`, ``pose`` None
    when lost. ``roi`` = (u0, v0, u1, v1) px, the region searched; a frame read back from a
    pose log has no ``roi`` (None), ``candidates`` or ``fits``.
    """

    t_s: float
    frame: int
    status: str
    pose: Pose | None
    roi: tuple[int, int, int, int] | None = None
    candidates: tuple[Blob, ...] = ()
    fits: tuple[TargetFit, ...] = ()


@dataclass(frozen=True)
class TrackerState:
    """Carried from frame to frame: the next search region (None: full frame) and last pose."""

    roi: tuple[int, int, int, int] | None = None
    last_pose: Pose | None = None  # the previous frame's pose, None if it was lost
    # image motion (du, dv) px of the large and small target over the last frame, if known
    motion_px: tuple[tuple[float, float], tuple[float, float]] | None = None
    heights: th.HeightState = th.HeightState()  # the height calibration and filters


@dataclass(frozen=True)
class TrackerModel:
    """Everything fixed for a tracking run.

    ``fixed_level``: the rig config's fixed threshold (None: automatic local levels).
    ``margin_px``: motion margin added around the targets for the next frame's window.
    ``heights``: how the targets' heights are measured (None: ``fixed_height``, every target
    on the rig's target height, as the thesis assumes). ``height_map``: a pre-pass height map
    (a HeightMap or its prepared tables) whose material under the tracks predicts the heights
    (:func:`~dozervision.tracking.target_height.predict_from_map`, ``robot_width_mm`` wide).
    """

    camera: CameraModel
    finder: Finder
    centre_to_blade_mm: float
    pair_tolerance_mm: float
    delta_a_mm: float
    fixed_level: float | None
    margin_px: float
    heights: th.HeightModel | None = None
    height_map: object | None = None
    robot_width_mm: float = 200.0

    @classmethod
    def from_rig(cls, camera: CameraModel, rig: RigConfig, *, fixed_height: bool = False,
                 height_calibration_frames: int = th.DEFAULT_CALIBRATION_FRAMES,
                 height_map: object | None = None) -> TrackerModel:
        """Build from a calibrated camera (with floor pose) and the rig configuration.

        ``fixed_height``: every target on the rig's target height (no height measurement);
        ``height_calibration_frames``: posed frames at the start, the robot on the bare floor,
        that calibrate each target's effective radius (0: the rig's diameters as they are);
        ``height_map``: a pre-pass HeightMap fused with the image's heights (not with
        ``fixed_height``).
        """
        t = rig.targets
        mapper = PlaneMapper(camera, t.height_mm)
        geometry = TargetGeometry(
            large_diameter_mm=t.large_diameter_mm,
            small_diameter_mm=t.small_diameter_mm,
            height_mm=t.height_mm,
            height_variation_mm=t.height_variation_mm,
            polarity=t.polarity, level_min_contrast=t.level_contrast,
            level_relative=t.level_relative,
            # a target 30 mm lower than nominal looks 1.4 % smaller at 2.2 m: keep the margin
            radius_tolerance=0.03 + t.height_variation_mm / max(
                float(camera.centre_world_mm[2]) - t.height_mm, 1.0),
        )
        thr = rig.tracking_camera.threshold
        res_min = float(mapper.mm_per_px.min())
        # the robot moves at most max_speed; allow three frame periods of it, and 4 px
        margin = 4.0 + 3.0 * rig.robot.max_speed_mm_per_s * rig.tracking_camera.frame_period_s / (
            res_min)
        return cls(
            camera=camera, finder=Finder.create(mapper, geometry),
            centre_to_blade_mm=t.centre_to_blade_mm,
            pair_tolerance_mm=t.centre_to_blade_tolerance_mm,
            delta_a_mm=rig.robot.delta_a_mm,
            fixed_level=None if thr == "auto" else float(thr),
            margin_px=margin,
            heights=None if fixed_height else th.HeightModel.create(
                camera.centre_world_mm, mapper.z_mm, t.height_mm, t.centre_to_blade_mm,
                t.large_diameter_mm, t.small_diameter_mm, rig.robot.max_speed_mm_per_s,
                height_calibration_frames),
            height_map=None if fixed_height else height_map,
            robot_width_mm=rig.robot.robot_width_mm,
        )

    @property
    def full_frame(self) -> tuple[int, int, int, int]:
        w, h = self.camera.image_size
        return (0, 0, w, h)


def track_frame(
    model: TrackerModel, state: TrackerState, grey: np.ndarray, t_s: float, frame: int
) -> tuple[FrameResult, TrackerState]:
    """Find the robot in one grey frame (uint8, the calibrated size).

    Returns the frame's result and the state for the next frame. Pure: no I/O, no globals.
    """
    roi = state.roi or model.full_frame
    edges = model.heights is not None  # the heights are measured from the edge points
    pair = None
    blobs: list[Blob] = []
    fits: list[TargetFit] = []
    if state.roi is not None and state.last_pose is not None:
        # fast path: the edge profiles go straight to where each target's rim must be now
        # (last ellipse moved by the last frame's motion); the same edge, circle, radius and
        # pair checks as a full detection decide, and a miss falls back to the ROI search
        blobs = _predicted_blobs(model, state)
        fits = [f for f in refine_targets(grey, (0, 0), blobs, model.finder, edges) if f]
        pair = _best_pair(model, fits, state.last_pose)
    if pair is None:
        u0, v0, u1, v1 = roi
        region = grey[v0:v1, u0:u1]
        blobs = find_blobs(region, (u0, v0), model.finder, model.fixed_level)
        fits = [f for f in refine_targets(region, (u0, v0), blobs, model.finder, edges) if f]
        pair = _best_pair(model, fits, state.last_pose)
    if pair is None:
        nxt = TrackerState(_grow(model, state.roi), None, heights=th.lost(state.heights))
        return FrameResult(t_s, frame, LOST, None, roi, tuple(blobs), tuple(fits)), nxt
    large, small = agree_tilt(*pair)  # the two plates of one body tilt together
    heights, height_state = _heights(model, state.heights, large, small, t_s)
    pose = _pose(model, large, small, t_s, frame, state.last_pose, heights)
    followed = state.roi is not None and state.last_pose is not None
    status = TRACKED if followed else REACQUIRED
    motion = None
    if state.last_pose is not None:
        motion = (_shift(state.last_pose.large, large), _shift(state.last_pose.small, small))
    nxt = TrackerState(_window(model, large, small), pose, motion, height_state)
    return FrameResult(t_s, frame, status, pose, roi, tuple(blobs), tuple(fits)), nxt


def _predicted_blobs(model: TrackerModel, state: TrackerState) -> list[Blob]:
    """Each target's last circle, moved on by its last frame-to-frame motion (image px)."""
    last = state.last_pose
    motion = state.motion_px or ((0.0, 0.0), (0.0, 0.0))
    out = []
    for t, (du, dv) in zip((last.large, last.small), motion, strict=True):
        u, v = t.centre_px[0] + du, t.centre_px[1] + dv
        d_px = 2.0 * t.radius_mm / model.finder.mapper.resolution_mm_per_px(u, v)
        out.append(Blob(t.kind, Ellipse(u, v, d_px, d_px, 0.0), d_px, 1.0))
    return out


def _shift(a: TargetFit, b: TargetFit) -> tuple[float, float]:
    return (b.centre_px[0] - a.centre_px[0], b.centre_px[1] - a.centre_px[1])


def _best_pair(
    model: TrackerModel, fits: list[TargetFit], last: Pose | None
) -> tuple[TargetFit, TargetFit] | None:
    """The (large, small) pair whose world distance is the centre-to-blade distance.

    Among pairs within the tolerance, the one nearest the last pose if there is one, else the
    one whose distance matches best.
    """
    best, best_score = None, math.inf
    for lg in (f for f in fits if f.kind == "large"):
        for sm in (f for f in fits if f.kind == "small"):
            d = math.hypot(sm.centre_mm[0] - lg.centre_mm[0], sm.centre_mm[1] - lg.centre_mm[1])
            err = abs(d - model.centre_to_blade_mm)
            if err > model.pair_tolerance_mm:
                continue
            score = err
            if last is not None:
                score += math.hypot(lg.centre_mm[0] - last.x_c_mm, lg.centre_mm[1] - last.y_c_mm)
            if score < best_score:
                best, best_score = (lg, sm), score
    return best


def _heights(
    model: TrackerModel, state: th.HeightState, large: TargetFit, small: TargetFit, t_s: float,
) -> tuple[th.FrameHeights | None, th.HeightState]:
    """This frame's measured heights (None: fixed height, or still calibrating) and the next
    height state. The rims are the fits' edge points mapped onto the fitting plane, about
    the fits' circle centres there (a plate fitted as tilted: about their own circle)."""
    if model.heights is None or large.edge_px is None or small.edge_px is None:
        return None, state
    if large.rim is not None and small.rim is not None:  # both level: measured in the fits
        rims = [th.RimMeasure(complex(f.centre_mm[0], f.centre_mm[1]), *f.rim)
                for f in (large, small)]
    else:
        rims = _rims_from_edges(model, large, small)
    d = rims[1].centre - rims[0].centre
    heading = math.degrees(math.atan2(d.imag, d.real))
    predicted = None
    if model.height_map is not None and state.calibration is not None:
        # where the robot is: the large target moved along its ray to its last height
        z = model.heights.nominal_z_mm if state.z_track is None else state.z_track.value
        hm = model.heights
        xy = th.centre_at_height((rims[0].centre.real, rims[0].centre.imag), hm.camera_xyz_mm,
                                 hm.plane_z_mm, z)
        predicted = th.predict_from_map(model.height_map, hm, float(xy[0]), float(xy[1]),
                                        heading, model.robot_width_mm)
    return th.update(model.heights, state, rims[0], rims[1], heading, t_s, predicted)


def _rims_from_edges(model: TrackerModel, large: TargetFit, small: TargetFit
                     ) -> list[th.RimMeasure]:
    """The rims of a pair from their edge points on the fitting plane
    (:func:`~dozervision.tracking.target_height.measure_rims`): about the fits' circle centres
    when both are level, else (a plate fitted as tilted) each about its own circle there."""
    to_plane = model.finder.mapper.to_plane_complex
    fits = (large, small)
    centres = None
    if all(f.tilt_deg == 0.0 for f in fits):
        centres = np.array([complex(f.centre_mm[0], f.centre_mm[1]) for f in fits])
    # the rim points on the fitting plane (TargetFit.rim_plane), else the fit's edge points
    plane = [f.rim_plane if f.rim_plane is not None
             else f.edge_plane if f.edge_plane is not None
             else to_plane(f.edge_px[:, 0] + 1j * f.edge_px[:, 1]) for f in fits]
    if len(plane[0]) == len(plane[1]):
        return th.measure_rims(np.stack(plane), centres)
    return [th.measure_rims(plane[i][None, :], None if centres is None
                            else centres[i:i + 1])[0] for i in range(2)]


def _pose(
    model: TrackerModel, large: TargetFit, small: TargetFit, t_s: float, frame: int,
    last: Pose | None, heights: th.FrameHeights | None = None,
) -> Pose:
    """The pose of a pair: at the measured ``heights`` (their centres), else on the plane."""
    if heights is None:
        x_c, y_c = large.centre_mm[0], large.centre_mm[1]
        x_b, y_b = small.centre_mm[0], small.centre_mm[1]
        z = model.finder.mapper.z_mm
        z_c, z_b, pitch, status = z, z, 0.0, th.ASSUMED
    else:
        (x_c, y_c), (x_b, y_b) = heights.centre_c_mm, heights.centre_b_mm
        z_c, z_b, pitch, status = heights.z_c_mm, heights.z_b_mm, heights.pitch_deg, th.MEASURED
    heading = math.atan2(y_b - y_c, x_b - x_c)  # A.17
    v_b = math.nan
    if last is not None and t_s > last.t_s:
        v_b = (x_b - last.x_b_mm) / (t_s - last.t_s)  # backward difference of x_b
    x_a = x_b + model.delta_a_mm * math.cos(heading)
    return Pose(t_s, frame, x_c, y_c, x_b, y_b, math.degrees(heading), v_b, x_a, large, small,
                z_c, z_b, pitch, status)


def _window(model: TrackerModel, large: TargetFit, small: TargetFit) -> tuple[int, int, int, int]:
    """Next frame's search window: about the targets' midpoint, their separation plus margins."""
    lu, lv = large.centre_px
    su, sv = small.centre_px
    r = 0.5 * large.ellipse.major_px + model.margin_px
    hu = 0.5 * abs(su - lu) + r
    hv = 0.5 * abs(sv - lv) + r
    return _clip_roi(model, 0.5 * (lu + su), 0.5 * (lv + sv), hu, hv)


def _grow(model: TrackerModel, roi: tuple[int, int, int, int] | None):
    """Double the window about its centre; the full frame (None) once it covers it."""
    if roi is None:
        return None
    u0, v0, u1, v1 = roi
    w, h = model.camera.image_size
    if u1 - u0 >= w and v1 - v0 >= h:
        return None
    grown = _clip_roi(model, 0.5 * (u0 + u1), 0.5 * (v0 + v1), u1 - u0, v1 - v0)
    if grown == model.full_frame:
        return None
    return grown


def _clip_roi(model: TrackerModel, cu: float, cv: float, hu: float, hv: float):
    w, h = model.camera.image_size
    u0, u1 = int(math.floor(cu - hu)), int(math.ceil(cu + hu))
    v0, v1 = int(math.floor(cv - hv)), int(math.ceil(cv + hv))
    return (max(u0, 0), max(v0, 0), min(u1, w), min(v1, h))
