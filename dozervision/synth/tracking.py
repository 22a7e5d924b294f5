"""Synthetic tracking scenes: the robot's two targets seen by the overhead tracking camera.

A scene is a function of the camera's sample rays (:func:`.render.sample_rays`): every sub-pixel
sample ray is followed from the camera down to the first surface it meets. The surfaces are
horizontal planes at known heights (world frame of SPEC.md: mm, Z up out of the floor) plus the
vertical walls of the robot's boxes:

* **occluder** (optional, per frame): a dark board at ``Occluder.z_mm`` (~600 mm);
* **targets**: two bright discs at exactly ``target_height_mm`` (190 mm), each on a dark matt
  plate (a larger concentric disc at the same height), so a target's local background is dark;
  in the ``climb`` scenario each frame's targets are at their own heights (``RobotState.z_c_mm``,
  ``z_b_mm``) and both plates are tilted by the robot's pitch (``pitch_deg``, about the robot's
  lateral axis): a disc is then drawn on its tilted plane (exact ray-plane intersection);
* **robot**: a dark body box and a blade box (lids and walls);
* **floor** (Z = 0, static): loose stones 4-10 mm under uneven light, plus, if asked for,
  bright distractors lying on it (pebbles, a cable, a ring the image size of the large target,
  a spare disc the image size of the small one).

Edges of the targets, plates, occluder and distractors are anti-aliased: each sample gets the
coverage ``clip(0.5 - d / w, 0, 1)`` of the signed distance ``d`` (mm, in the surface's plane)
from the edge, ``w`` being the width of the sample's footprint across the edge, on top of the
S x S supersampling. The rendered disc edges are then exact to a few thousandths of a pixel.

Ground truth of a target's image position is ``camera.world_to_pixel`` of its 3-D circle centre
(``RobotState.large_px`` / ``small_px``), *not* the centre of the image ellipse: perspective and
lens distortion shift the two apart by up to ~0.1 px, which a tracker aiming at 0.04 px must
correct.

Speed: the static background (floor and distractors) is rendered once per scene at the
supersampled resolution and kept; a frame re-renders only the image box the robot and the
occluder cover, downsamples it, pastes it into a copy of the background and applies the
sensor model (blur, vignetting, noise, 8-bit), whose noise is seeded by (scene seed, frame).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import camera_from_json, camera_to_json
from dozervision.camera.model import CameraModel
from dozervision.config import default_rig
from dozervision.synth.render import Lighting, SensorModel, downsample, radial_r2, sample_rays
from dozervision.synth.rigs import tracking_camera
from dozervision.synth.store import cached, write_png

__all__ = [
    "SCENARIOS",
    "Cable",
    "FloorDisc",
    "FloorLook",
    "Occluder",
    "Pebble",
    "Ring",
    "RobotLook",
    "RobotState",
    "TrackingRenderer",
    "TrackingScene",
    "live_frames",
    "make_scene",
    "make_state",
    "read_truth",
    "scenario",
    "tracking_set",
]

SCENARIOS = ("path", "distractors", "leave", "moves", "still", "climb", "pass")


# ---------------------------------------------------------------------------------------------
# Scene description
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotLook:
    """The robot's appearance. Robot frame: x forward (towards the blade), y left, mm.

    Grey levels are albedos on the 0-255 scale (multiplied by the light). The body and blade
    are boxes standing on the floor; the two target plates are concentric with the targets,
    ``plate_margin_mm`` wider in radius, at the target height.
    """

    body_x_mm: tuple[float, float] = (-130.0, 130.0)
    body_y_mm: tuple[float, float] = (-100.0, 100.0)
    body_top_mm: float = 140.0
    blade_x_mm: tuple[float, float] = (160.0, 185.0)
    blade_y_mm: tuple[float, float] = (-100.0, 100.0)
    blade_top_mm: float = 70.0
    body_grey: float = 50.0
    wall_grey: float = 40.0
    blade_grey: float = 60.0
    plate_margin_mm: float = 15.0
    plate_grey: float = 38.0
    target_grey: float = 225.0


@dataclass(frozen=True)
class FloorLook:
    """Loose stones on the floor: a power-Voronoi mosaic on a jittered grid, seeded."""

    cell_mm: float = 6.5  # mean stone spacing: stones of ~4-10 mm
    grey_range: tuple[float, float] = (85.0, 195.0)  # albedo; ~70-170 in the image
    rim_darkening: float = 0.12  # a stone is this much darker at its rim than at its middle
    crack_mm: float = 0.8  # dark gaps between stones
    crack_grey_factor: float = 0.45


@dataclass(frozen=True)
class Pebble:
    """A bright irregular pebble on the floor: an ellipse with a lumpy outline."""

    x_mm: float
    y_mm: float
    a_mm: float  # semi-axes
    b_mm: float
    angle_deg: float
    lump: float  # relative amplitude of the 3rd-harmonic outline perturbation
    lump_phase: float
    grey: float


@dataclass(frozen=True)
class Cable:
    """A bright straight cable on the floor from (x0, y0) to (x1, y1)."""

    x0_mm: float
    y0_mm: float
    x1_mm: float
    y1_mm: float
    width_mm: float
    grey: float


@dataclass(frozen=True)
class Ring:
    """A bright ring (a roll of tape) lying on the floor; radii in mm."""

    x_mm: float
    y_mm: float
    outer_mm: float
    inner_mm: float
    grey: float


@dataclass(frozen=True)
class FloorDisc:
    """A spare bright disc lying on the floor; radius in mm."""

    x_mm: float
    y_mm: float
    radius_mm: float
    grey: float


@dataclass(frozen=True)
class Occluder:
    """A dark board held at height ``z_mm``: a rectangle centred at (x, y), world frame, mm.

    ``half_length_mm`` runs along ``angle_deg`` (from world X), ``half_width_mm`` across it.
    """

    x_mm: float
    y_mm: float
    z_mm: float
    half_length_mm: float
    half_width_mm: float
    angle_deg: float
    grey: float = 35.0


@dataclass(frozen=True, eq=False)
class TrackingScene:
    """Everything static about a tracking sequence (the per-frame truth is :class:`RobotState`).

    ``camera`` is the true tracking camera with its floor pose. Target sizes and heights come
    from the rig config (``default_rig().targets``). ``seed`` drives the floor texture and the
    per-frame sensor noise.
    """

    name: str
    camera: CameraModel
    target_height_mm: float
    large_diameter_mm: float
    small_diameter_mm: float
    centre_to_blade_mm: float
    seed: int = 0
    fps: float = 16.0
    distractors: bool = False
    lighting: Lighting = field(default_factory=Lighting)
    sensor: SensorModel = field(default_factory=SensorModel)
    robot: RobotLook = field(default_factory=RobotLook)
    floor: FloorLook = field(default_factory=FloorLook)
    pebbles: tuple[Pebble, ...] = ()
    cables: tuple[Cable, ...] = ()
    rings: tuple[Ring, ...] = ()
    discs: tuple[FloorDisc, ...] = ()
    supersample: int = 3

    @property
    def large_radius_mm(self) -> float:
        return self.large_diameter_mm / 2.0

    @property
    def small_radius_mm(self) -> float:
        return self.small_diameter_mm / 2.0

    def to_json(self) -> dict:
        """All scene parameters as plain JSON (camera via ``camera_to_json``)."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "camera":
                out[f.name] = camera_to_json(value)
            elif dataclasses.is_dataclass(value):
                out[f.name] = asdict(value)
            elif isinstance(value, tuple):
                out[f.name] = [asdict(v) for v in value]
            else:
                out[f.name] = value
        return out

    @classmethod
    def from_json(cls, d: dict) -> TrackingScene:
        """Inverse of :meth:`to_json`."""
        def tup(v):
            return tuple(tuple(x) if isinstance(x, list) else x for x in v)

        def make(kind, v):
            return kind(**{k: tuple(x) if isinstance(x, list) else x for k, x in v.items()})

        kinds = {"lighting": Lighting, "sensor": SensorModel, "robot": RobotLook,
                 "floor": FloorLook}
        lists = {"pebbles": Pebble, "cables": Cable, "rings": Ring, "discs": FloorDisc}
        kw = {}
        for k, v in d.items():
            if k == "camera":
                kw[k] = camera_from_json(v)
            elif k in kinds:
                kw[k] = make(kinds[k], v)
            elif k in lists:
                kw[k] = tuple(make(lists[k], x) for x in v)
            else:
                kw[k] = tup(v) if isinstance(v, list) else v
        return cls(**kw)


@dataclass(frozen=True)
class RobotState:
    """Ground truth of one frame. World frame, mm.

    ``large_px`` / ``small_px`` are the true images (u, v) px of the circle centres,
    ``camera.world_to_pixel`` of the 3-D centres (not the image-ellipse centres).
    ``large_visible`` / ``small_visible``: the whole disc projects inside the image (every edge
    point within [0, W-1] x [0, H-1]) and the occluder hides none of it.
    ``large_occluded`` / ``small_occluded``: fraction (0..1) of the disc hidden by the occluder.
    ``occluded``: "" nothing of either target hidden, "full" both wholly hidden, else "partial".
    ``z_c_mm`` / ``z_b_mm``: the heights (world Z) of the large and small target centres (the
    scene's target height on a flat floor; NaN when read from a set written before they were
    recorded); ``pitch_deg``: the robot's pitch, positive = blade end up, so that
    z_b = z_c + centre_to_blade sin(pitch) and the blade target is centre_to_blade cos(pitch)
    ahead of the large one horizontally.
    """

    frame: int
    t_s: float
    x_c_mm: float
    y_c_mm: float
    heading_deg: float
    large_visible: bool
    small_visible: bool
    large_px: tuple[float, float]
    small_px: tuple[float, float]
    occluded: str = ""
    large_occluded: float = 0.0
    small_occluded: float = 0.0
    centre_to_blade_mm: float = 177.0
    label: str = ""
    occluder: Occluder | None = None
    z_c_mm: float = math.nan
    z_b_mm: float = math.nan
    pitch_deg: float = 0.0

    @property
    def horizontal_separation_mm(self) -> float:
        """Horizontal distance of the two target centres: centre_to_blade cos(pitch), mm."""
        return self.centre_to_blade_mm * math.cos(math.radians(self.pitch_deg))

    @property
    def x_b_mm(self) -> float:
        """Blade target centre X (mm): centre + the horizontal separation along the heading."""
        return self.x_c_mm + self.horizontal_separation_mm * math.cos(
            math.radians(self.heading_deg))

    @property
    def y_b_mm(self) -> float:
        """Blade target centre Y (mm)."""
        return self.y_c_mm + self.horizontal_separation_mm * math.sin(
            math.radians(self.heading_deg))


def make_scene(
    name: str = "path",
    *,
    seed: int = 0,
    fps: float = 16.0,
    distractors: bool = False,
    camera: CameraModel | None = None,
    path_xy_mm: np.ndarray | None = None,
    **overrides,
) -> TrackingScene:
    """A scene with the rig's target geometry; with ``distractors`` the floor gets them all.

    ``path_xy_mm`` (N, 2), when given, is the robot's path: some pebbles are put near it.
    ``overrides`` replace any other :class:`TrackingScene` field (lighting, sensor, ...).
    """
    tg = default_rig().targets
    camera = camera or tracking_camera(with_floor_pose=True)
    scene = TrackingScene(
        name=name, camera=camera, target_height_mm=tg.height_mm,
        large_diameter_mm=tg.large_diameter_mm, small_diameter_mm=tg.small_diameter_mm,
        centre_to_blade_mm=tg.centre_to_blade_mm, seed=seed, fps=fps, distractors=distractors,
    )
    if distractors:
        scene = replace(scene, **_distractors(scene, path_xy_mm))
    return replace(scene, **overrides) if overrides else scene


def _distractors(scene: TrackingScene, path_xy: np.ndarray | None) -> dict:
    """Pebbles (seeded; half of them beside the path), a cable, a ring and a spare disc."""
    rng = np.random.default_rng([scene.seed, 0xD157])
    cz = float(scene.camera.centre_world_mm[2])
    # a floor object looks as big as a target at height h when scaled by cz / (cz - h)
    floor_scale = cz / (cz - scene.target_height_mm)
    pebbles = []
    for k in range(10):
        if path_xy is not None and k % 2 == 0:
            p = path_xy[rng.integers(len(path_xy))]
            ang = rng.uniform(0, 2 * np.pi)
            x, y = p + rng.uniform(120.0, 260.0) * np.array([np.cos(ang), np.sin(ang)])
        else:
            x, y = rng.uniform(0.0, 1200.0), rng.uniform(-500.0, 0.0)
        size = rng.uniform(10.0, 35.0)  # longest dimension, mm
        a = size / 2
        pebbles.append(Pebble(
            float(x), float(y), a, a * rng.uniform(0.55, 0.95), float(rng.uniform(0, 180)),
            float(rng.uniform(0.0, 0.08)), float(rng.uniform(0, 2 * np.pi)),
            float(rng.uniform(230.0, 250.0)),
        ))
    return {
        "pebbles": tuple(pebbles),
        "cables": (Cable(-300.0, 80.0, 1700.0, -760.0, 7.0, 220.0),),
        "rings": (Ring(880.0, -470.0, scene.large_radius_mm * floor_scale, 30.0, 228.0),),
        "discs": (FloorDisc(330.0, -30.0, scene.small_radius_mm * floor_scale, 225.0),),
    }


def _rect_overlap_fraction(
    cx: float, cy: float, r: float, occ: Occluder, centre_xy: np.ndarray, scale: float
) -> float:
    """Fraction of the disc (centre, radius r, target plane) hidden by ``occ``.

    ``scale`` maps target-plane offsets from the camera's foot point to the occluder plane.
    """
    n = 48
    g = (np.arange(n) + 0.5) / n * 2 - 1
    gx, gy = np.meshgrid(g, g)
    inside = gx**2 + gy**2 <= 1.0
    px = cx + r * gx[inside]
    py = cy + r * gy[inside]
    ox = centre_xy[0] + (px - centre_xy[0]) * scale
    oy = centre_xy[1] + (py - centre_xy[1]) * scale
    c, s = math.cos(math.radians(occ.angle_deg)), math.sin(math.radians(occ.angle_deg))
    a = (ox - occ.x_mm) * c + (oy - occ.y_mm) * s
    b = -(ox - occ.x_mm) * s + (oy - occ.y_mm) * c
    hidden = (np.abs(a) <= occ.half_length_mm) & (np.abs(b) <= occ.half_width_mm)
    return float(hidden.mean())


def make_state(
    scene: TrackingScene,
    frame: int,
    x_c_mm: float,
    y_c_mm: float,
    heading_deg: float,
    *,
    t_s: float | None = None,
    occluder: Occluder | None = None,
    label: str = "",
    rise_c_mm: float = 0.0,
    pitch_deg: float = 0.0,
) -> RobotState:
    """The ground truth of the robot at (x_c, y_c, heading) in ``scene``: pixels and flags.

    ``rise_c_mm``: the large target's height above the scene's target height; ``pitch_deg``:
    the robot's pitch (blade end up positive), which lifts the small target by
    centre_to_blade sin(pitch) and tilts both plates (see :class:`RobotState`).
    """
    cam = scene.camera
    h = scene.target_height_mm
    th = math.radians(heading_deg)
    sep = scene.centre_to_blade_mm * math.cos(math.radians(pitch_deg))
    xb = x_c_mm + sep * math.cos(th)
    yb = y_c_mm + sep * math.sin(th)
    z_c = h + rise_c_mm
    z_b = z_c + scene.centre_to_blade_mm * math.sin(math.radians(pitch_deg))
    w, hgt = cam.image_size
    centre = cam.centre_world_mm
    scale = (centre[2] - occluder.z_mm) / (centre[2] - h) if occluder is not None else 1.0
    phi = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    out = {}
    for key, (x, y, z, r) in {"large": (x_c_mm, y_c_mm, z_c, scene.large_radius_mm),
                              "small": (xb, yb, z_b, scene.small_radius_mm)}.items():
        px = cam.world_to_pixel(np.array([x, y, z]))
        edge = cam.world_to_pixel(
            _disc_points(x, y, z, r, heading_deg, pitch_deg, phi))
        in_image = bool(
            np.all(np.isfinite(edge)) and edge[:, 0].min() >= 0 and edge[:, 0].max() <= w - 1
            and edge[:, 1].min() >= 0 and edge[:, 1].max() <= hgt - 1
        )
        frac = (_rect_overlap_fraction(x, y, r, occluder, centre[:2], scale)
                if occluder is not None else 0.0)
        out[key] = ((float(px[0]), float(px[1])), in_image and frac == 0.0, frac)
    fl, fs = out["large"][2], out["small"][2]
    occluded = "" if fl == 0 and fs == 0 else ("full" if fl == 1 and fs == 1 else "partial")
    return RobotState(
        frame=int(frame), t_s=float(frame / scene.fps if t_s is None else t_s),
        x_c_mm=float(x_c_mm), y_c_mm=float(y_c_mm), heading_deg=float(heading_deg),
        large_visible=out["large"][1], small_visible=out["small"][1],
        large_px=out["large"][0], small_px=out["small"][0], occluded=occluded,
        large_occluded=fl, small_occluded=fs, centre_to_blade_mm=scene.centre_to_blade_mm,
        label=label, occluder=occluder, z_c_mm=float(z_c), z_b_mm=float(z_b),
        pitch_deg=float(pitch_deg),
    )


def plate_normal(heading_deg: float, pitch_deg: float) -> np.ndarray:
    """Unit normal (world) of a target plate on a robot pitched by ``pitch_deg`` about its
    lateral axis (blade end up positive): the forward axis is (cos p cos hd, cos p sin hd,
    sin p), the lateral (-sin hd, cos hd, 0), the normal their cross product."""
    hd, p = math.radians(heading_deg), math.radians(pitch_deg)
    return np.array([-math.sin(p) * math.cos(hd), -math.sin(p) * math.sin(hd), math.cos(p)])


def _disc_points(x: float, y: float, z: float, r: float, heading_deg: float, pitch_deg: float,
                 phi: np.ndarray) -> np.ndarray:
    """(n, 3) points of the rim of a disc of radius ``r`` centred at (x, y, z) on its plate,
    tilted by the pitch about the robot's lateral axis, at angles ``phi`` (world mm)."""
    hd, p = math.radians(heading_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(p) * math.cos(hd), math.cos(p) * math.sin(hd), math.sin(p)])
    lat = np.array([-math.sin(hd), math.cos(hd), 0.0])
    return (np.array([x, y, z]) + r * np.cos(phi)[:, None] * fwd
            + r * np.sin(phi)[:, None] * lat)


# ---------------------------------------------------------------------------------------------
# Trajectories
# ---------------------------------------------------------------------------------------------


def _drive(
    points: np.ndarray,
    fps: float,
    *,
    v_max: float = 92.0,
    accel: float = 60.0,
    lateral_accel: float = 20.0,
    reverse: bool = False,
    hold_frames: int = 0,
) -> np.ndarray:
    """Drive along a dense polyline from rest to rest: (n, 3) rows of (x, y, heading_deg).

    Speed (mm/s) is limited by ``v_max``, by ``sqrt(lateral_accel * R)`` in bends of radius
    R, and by ``accel`` when starting and braking. The heading is the path tangent (plus 180
    deg when ``reverse``: the robot backs along the path). ``hold_frames`` still frames follow.
    """
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s_pts = np.concatenate([[0.0], np.cumsum(seg)])
    length = s_pts[-1]
    tang = np.gradient(points, s_pts, axis=0)
    ang = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    curv = np.abs(np.gradient(ang, s_pts))
    v_curve = np.minimum(v_max, np.sqrt(lateral_accel / np.maximum(curv, 1e-9)))
    sub = 20
    dt = 1.0 / fps / sub
    s, v, out = 0.0, 0.0, [0.0]
    while s < length - 1e-6:
        for _ in range(sub):
            target = min(float(np.interp(s, s_pts, v_curve)),
                         math.sqrt(2 * accel * max(length - s, 0.0)) + 1.0)
            v = min(v + accel * dt, target)
            s = min(s + v * dt, length)
        out.append(s)
        if len(out) > 100000:
            raise RuntimeError("path too long")
    s_frames = np.array(out + [length] * hold_frames)
    x = np.interp(s_frames, s_pts, points[:, 0])
    y = np.interp(s_frames, s_pts, points[:, 1])
    a = np.interp(s_frames, s_pts, ang) + (np.pi if reverse else 0.0)
    heading = (np.degrees(a) + 180.0) % 360.0 - 180.0
    return np.stack([x, y, heading], axis=1)


def _figure_eight(n: int = 4000) -> np.ndarray:
    """The "path" route: a figure of eight over most of the task space (X 170-1030 mm)."""
    phi = np.linspace(0, 2 * np.pi, n)
    return np.stack([600 + 430 * np.sin(phi), -250 + 160 * np.sin(2 * phi)], axis=1)


def _leave_route(n: int = 4000) -> np.ndarray:
    """Out across the image's left edge (X ~ -150 mm at target height), U-turn outside, back.

    Along Y = -150 mm from X = 550 to -300 (heading 180 deg), a half circle of radius 120 mm
    outside the view, then back along Y = -390 mm to X = 600 (heading 0 deg).
    """
    a = np.linspace(0, 1, n // 3)
    out = np.stack([550 - 850 * a, np.full_like(a, -150.0)], axis=1)
    phi = np.linspace(np.pi / 2, 3 * np.pi / 2, n // 3)[1:]
    turn = np.stack([-300 + 120 * np.cos(phi), -270 + 120 * np.sin(phi)], axis=1)
    back = np.stack([-300 + 900 * a[1:], np.full_like(a[1:], -390.0)], axis=1)
    return np.concatenate([out, turn, back])


# Table A.3 of the thesis: (x_c0, y_c0) -> (x_c1, y_c1) mm. Its Y runs the other way from the
# world frame here (the task space is Y 0..-500 mm), so Y is negated. Row 5 prints y_c0 = 53,
# 16 mm from its partner, against a calculated displacement of 399 mm in the same row; 453
# (401 mm) is taken as what was meant.
TABLE_A3_MM = (
    ((230, 66), (786, 66)), ((810, 261), (250, 273)), ((244, 472), (795, 479)),
    ((815, 460), (802, 51)), ((552, 453), (568, 52)), ((235, 444), (220, 72)),
    ((-68, 188), (638, 162)), ((-79, -110), (618, 396)), ((1237, -141), (5, 532)),
    ((-101, -113), (1028, 661)),
)


#: the climb: the pile's profile along the robot's line (world X mm -> height mm): up from
#: the floor over 300-800 mm, a 30 mm top to 950 mm, down again to the floor at 1350 mm
CLIMB_PILE_MM = ((300.0, 800.0), 30.0, (950.0, 1350.0))
CLIMB_LINE_Y_MM = -150.0  # the robot drives along this line, heading +X
CLIMB_CONTACT_MM = 100.0  # the tracks touch the ground this far behind and ahead of x_c
CLIMB_HOLD_FRAMES = 24  # still on the bare floor at the start (the calibration frames)


def climb_ground_mm(x_mm: np.ndarray | float) -> np.ndarray:
    """Height (mm) of the climb's pile at world X (cosine ramps up and down, a flat top)."""
    (u0, u1), top, (d0, d1) = CLIMB_PILE_MM
    x = np.asarray(x_mm, dtype=np.float64)
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip((x - u0) / (u1 - u0), 0.0, 1.0))
    down = 0.5 + 0.5 * np.cos(np.pi * np.clip((x - d0) / (d1 - d0), 0.0, 1.0))
    return top * np.where(x < 0.5 * (u1 + d0), up, down)


def climb_rows(fps: float) -> list[tuple[float, float, float, str, float, float]]:
    """The climb's frames: (x_c, y_c, heading, label, rise_c, pitch) from rest to rest.

    The robot stands :data:`CLIMB_HOLD_FRAMES` frames on the bare floor, then drives along
    Y = :data:`CLIMB_LINE_Y_MM` from X = 100 to 1250 mm over the pile (its tracks touch the
    ground :data:`CLIMB_CONTACT_MM` behind and ahead of x_c): the pitch is the slope between
    the two contacts, the large target rises by their mean height. Labels: "floor" for the
    still frames, "" for the rest.
    """
    line = np.stack([np.linspace(100.0, 1250.0, 2000), np.full(2000, CLIMB_LINE_Y_MM)], axis=1)
    drive = _drive(line, fps, hold_frames=8)
    a = CLIMB_CONTACT_MM
    rows = [(100.0, CLIMB_LINE_Y_MM, 0.0, "floor", 0.0, 0.0)] * CLIMB_HOLD_FRAMES
    for x, y, hd in drive:
        rear, front = float(climb_ground_mm(x - a)), float(climb_ground_mm(x + a))
        pitch = math.degrees(math.atan2(front - rear, 2 * a))
        rows.append((float(x), float(y), float(hd), "", 0.5 * (rear + front), pitch))
    return rows


#: the pass: the robot drives along Y = PASS_LINE_Y_MM, heading +X, from X = PASS_X_MM[0] to
#: PASS_X_MM[1], over the synthetic scan rig's stone pile (``dozervision.synth.scan.make_pile``
#: of seed PASS_PILE_SEED, the pile of ``synth-scan:pile``)
PASS_LINE_Y_MM = -250.0
PASS_X_MM = (100.0, 1000.0)
PASS_PILE_SEED = 0


def pass_ground_mm(pile_seed: int = PASS_PILE_SEED, width_mm: float = 200.0,
                   line_y_mm: float = PASS_LINE_Y_MM) -> tuple[np.ndarray, np.ndarray]:
    """The ground under the robot's tracks on the pass: (x_mm, height_mm) at the pile grid's
    node columns, the mean height of the scan pile over the robot's width (``width_mm``,
    centred on the line) smoothed along X over 40 mm (the tracks bridge single stones)."""
    from dozervision.synth.scan import make_pile

    pile = make_pile(pile_seed)
    h = np.asarray(pile.heights, dtype=np.float64)
    ys = pile.y0 + pile.cell * np.arange(h.shape[0])
    xs = pile.x0 + pile.cell * np.arange(h.shape[1])
    band = h[np.abs(ys - line_y_mm) <= width_mm / 2].mean(axis=0)
    r = max(1, int(round(20.0 / pile.cell)))
    k = np.ones(2 * r + 1) / (2 * r + 1)
    return xs, np.convolve(np.pad(band, r, mode="edge"), k, mode="valid")


def pass_rows(fps: float) -> list[tuple[float, float, float, str, float, float]]:
    """The pass's frames, as :func:`climb_rows` but over the scan pile: still on the floor for
    :data:`CLIMB_HOLD_FRAMES` frames, then along Y = :data:`PASS_LINE_Y_MM` over
    :data:`PASS_X_MM`; the tracks touch :func:`pass_ground_mm` :data:`CLIMB_CONTACT_MM`
    behind and ahead of x_c."""
    xs, ground = pass_ground_mm()
    x0, x1 = PASS_X_MM
    line = np.stack([np.linspace(x0, x1, 2000), np.full(2000, PASS_LINE_Y_MM)], axis=1)
    drive = _drive(line, fps, hold_frames=8)
    a = CLIMB_CONTACT_MM
    rear = np.interp(drive[:, 0] - a, xs, ground)
    front = np.interp(drive[:, 0] + a, xs, ground)
    rows = [(x0, PASS_LINE_Y_MM, 0.0, "floor", 0.0, 0.0)] * CLIMB_HOLD_FRAMES
    for (x, y, hd), r_, f_ in zip(drive, rear, front, strict=True):
        pitch = math.degrees(math.atan2(f_ - r_, 2 * a))
        rows.append((float(x), float(y), float(hd), "", float(0.5 * (r_ + f_)), pitch))
    return rows


def _both_visible(scene: TrackingScene, x: float, y: float, heading: float) -> bool:
    st = make_state(scene, 0, x, y, heading)
    return st.large_visible and st.small_visible


def _moves(scene: TrackingScene, hold: int, n_random: int) -> list[tuple[float, float, float, str]]:
    """Still poses for displacement tests: Table A.3 pairs in view, then random pairs."""
    rng = np.random.default_rng([scene.seed, 0xA3])

    def heading_for(x, y):
        for _ in range(200):
            hd = float(rng.uniform(-180.0, 180.0))
            if _both_visible(scene, x, y, hd):
                return hd
        return None

    poses = []
    pairs = [((float(a[0]), -float(a[1])), (float(b[0]), -float(b[1]))) for a, b in TABLE_A3_MM]
    k = 0
    while len(pairs) < len(TABLE_A3_MM) + n_random and k < 1000:
        k += 1
        p0 = (rng.uniform(0, 1200), rng.uniform(-500, 0))
        p1 = (rng.uniform(0, 1200), rng.uniform(-500, 0))
        if 400.0 <= math.dist(p0, p1) <= 1400.0:
            pairs.append((p0, p1))
    for i, (p0, p1) in enumerate(pairs):
        tag = f"A3-{i + 1:02d}" if i < len(TABLE_A3_MM) else f"R-{i - len(TABLE_A3_MM) + 1:02d}"
        h0, h1 = heading_for(*p0), heading_for(*p1)
        if h0 is None or h1 is None:
            continue  # a position out of view
        for (x, y), hd, end in ((p0, h0, "a"), (p1, h1, "b")):
            poses += [(x, y, hd, f"{tag}{end}")] * hold
    return poses


def _occlusion_schedule(scene: TrackingScene, states: list[RobotState], start: int) -> None:
    """Put a board at 600 mm over the robot: 2 partial, 8 full, 2 partial frames from ``start``.

    The board's shadow on the target plane is a rectangle whose near edge lies across the
    heading at ``e`` mm ahead of the robot centre: e = 177 hides the far half of the small
    target, e = 0 the small one wholly and half of the large one, e <= -55 both wholly.
    """
    cam = scene.camera
    c = cam.centre_world_mm
    z = 600.0
    k = (c[2] - z) / (c[2] - scene.target_height_mm)
    d = scene.centre_to_blade_mm
    edges = [d, 0.0] + list(np.linspace(-55.0, -75.0, 8)) + [0.0, d]
    for i, e in enumerate(edges):
        j = start + i
        if j >= len(states):
            break
        st = states[j]
        th = math.radians(st.heading_deg)
        hx, hy = math.cos(th), math.sin(th)
        length, half_w = 400.0, 150.0
        mid = e + length / 2
        sx, sy = st.x_c_mm + mid * hx, st.y_c_mm + mid * hy  # shadow centre, target plane
        occ = Occluder(
            float(c[0] + (sx - c[0]) * k), float(c[1] + (sy - c[1]) * k), z,
            length / 2 * k, half_w * k, float(st.heading_deg),
        )
        states[j] = make_state(scene, st.frame, st.x_c_mm, st.y_c_mm, st.heading_deg,
                               t_s=st.t_s, occluder=occ, label=st.label)


def scenario(
    name: str, *, seed: int = 0, n_frames: int | None = None, fps: float = 16.0
) -> tuple[TrackingScene, list[RobotState]]:
    """A named tracking sequence: its scene and the ground truth of every frame.

    Frame counts are at 16 fps:

    * ``path`` (566 frames): clean floor; a figure of eight over X 170-1030, Y -90..-410 mm,
      from rest to rest (8 still frames at the end), up to 92 mm/s, heading through every
      direction; both targets always wholly in view.
    * ``distractors`` (566): the same path with every distractor on the floor, and a board at
      600 mm over the robot in frames 200-211: 200, 201 partial (half the small target; then
      all of it and half the large one), 202-209 full, 210, 211 partial (the reverse).
    * ``leave`` (425): out across the image's left edge, a U-turn outside, back in.
    * ``moves`` (192): still at pairs of positions 0.4-1.4 m apart, 6 frames each; Table A.3's
      ten pairs (Y negated) first, then 6 seeded random pairs in the task space; ``label``
      names the pose ("A3-01a", "A3-01b", ..., "R-06b"). The robot jumps between poses.
    * ``still`` (256): one pose, (430, -190) mm, heading 35 deg, for noise statistics.
    * ``climb`` (~250): the robot on the bare floor (still, :data:`CLIMB_HOLD_FRAMES` frames),
      then up onto a 30 mm pile, over it and down (:func:`climb_rows`): the targets rise
      0-~33 mm, the pitch reaches about +-5 deg, both known per frame.
    * ``pass`` (~210): as ``climb``, but along Y = -250 mm over X 100-1000 mm across the scan
      rig's stone pile (:func:`pass_rows`): the targets rise with that pile's own heights.

    ``n_frames`` truncates the sequence or repeats it cyclically (frames keep counting).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown tracking scenario {name!r}; known: {', '.join(SCENARIOS)}")
    route = _figure_eight() if name in ("path", "distractors") else None
    scene = make_scene(name, seed=seed, fps=fps, distractors=name == "distractors",
                       path_xy_mm=route)
    if name in ("path", "distractors"):
        rows = [(x, y, h, "") for x, y, h in _drive(route, fps, hold_frames=8)]
    elif name == "leave":
        rows = [(x, y, h, "") for x, y, h in _drive(_leave_route(), fps, lateral_accel=40.0,
                                                    hold_frames=8)]
    elif name == "moves":
        rows = _moves(scene, hold=6, n_random=6)
    elif name == "climb":
        rows = climb_rows(fps)
    elif name == "pass":
        rows = pass_rows(fps)
    else:
        rows = [(430.0, -190.0, 35.0, "")] * 256
    n = len(rows) if n_frames is None else int(n_frames)
    states = [
        make_state(scene, k, *rows[k % len(rows)][:3], t_s=k / fps, label=rows[k % len(rows)][3],
                   rise_c_mm=_row_extra(rows[k % len(rows)], 4),
                   pitch_deg=_row_extra(rows[k % len(rows)], 5))
        for k in range(n)
    ]
    if name == "distractors":
        _occlusion_schedule(scene, states, start=200)
    return scene, states


def _row_extra(row: tuple, i: int) -> float:
    """A trajectory row's rise (i = 4) or pitch (i = 5); 0 on the flat scenes' 4-tuples."""
    return float(row[i]) if len(row) > i else 0.0


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


class _Geometry:
    """Per-camera ray geometry of every sample: where it meets the plane Z = h, and its footprint.

    A sample's ray meets Z = h at ``C_xy + (h - C_z) * q``; ``q`` = ray (dX, dY) / dZ. The
    footprint of a sample on that plane is spanned by ``(h - C_z) * dq/du`` and ``dq/dv``
    (per sample step).
    """

    def __init__(self, camera: CameraModel, s: int):
        xy = sample_rays(camera, s)
        d = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=-1) @ camera.rotation
        self.c = np.asarray(camera.centre_world_mm, dtype=np.float64)
        self.qx = np.ascontiguousarray(d[..., 0] / d[..., 2])
        self.qy = np.ascontiguousarray(d[..., 1] / d[..., 2])
        self.qx32 = self.qx.astype(np.float32)
        self.qy32 = self.qy.astype(np.float32)
        self.dqx_u = np.gradient(self.qx, axis=1).astype(np.float32)
        self.dqy_u = np.gradient(self.qy, axis=1).astype(np.float32)
        self.dqx_v = np.gradient(self.qx, axis=0).astype(np.float32)
        self.dqy_v = np.gradient(self.qy, axis=0).astype(np.float32)

    def plane(self, sl, h: float) -> tuple[np.ndarray, np.ndarray]:
        """World (X, Y) mm where the samples ``sl`` meet the plane Z = h."""
        f = h - self.c[2]
        return self.c[0] + f * self.qx[sl], self.c[1] + f * self.qy[sl]

    def footprint(self, sl, h: float, nx: np.ndarray, ny: np.ndarray) -> np.ndarray:
        """Width (mm) of the samples' footprints on Z = h across the unit direction (nx, ny)."""
        f = abs(self.c[2] - h)
        w = np.abs(nx * self.dqx_u[sl] + ny * self.dqy_u[sl])
        w += np.abs(nx * self.dqx_v[sl] + ny * self.dqy_v[sl])
        return np.maximum(f * w, 1e-6)

    def iso_footprint(self, sl, h: float) -> np.ndarray:
        """A direction-free footprint width (mm), for edges where exactness does not matter."""
        f = abs(self.c[2] - h)
        return f * 0.5 * (np.hypot(self.dqx_u[sl], self.dqy_u[sl])
                          + np.hypot(self.dqx_v[sl], self.dqy_v[sl])) * 1.41 + 1e-6


def _coverage(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Box-filtered inside-ness of a sample at signed distance d (mm, < 0 inside), width w."""
    return np.clip(0.5 - d / w, 0.0, 1.0)


_GEOMETRY_CACHE: dict[str, _Geometry] = {}
_BACKGROUND_CACHE: dict[str, tuple[np.ndarray, np.ndarray]] = {}


def _camera_key(camera: CameraModel, s: int) -> str:
    return json.dumps([camera_to_json(camera), s])


def _geometry(camera: CameraModel, s: int) -> _Geometry:
    key = _camera_key(camera, s)
    if key not in _GEOMETRY_CACHE:
        if len(_GEOMETRY_CACHE) >= 2:
            _GEOMETRY_CACHE.pop(next(iter(_GEOMETRY_CACHE)))
        _GEOMETRY_CACHE[key] = _Geometry(camera, s)
    return _GEOMETRY_CACHE[key]


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int, salt: int) -> np.ndarray:
    """A reproducible pseudo-random number in [0, 1) per integer cell (ix, iy)."""
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
         ^ iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
         ^ np.uint64((seed * 0x165667B1 + salt * 0x27D4EB2F) & 0xFFFFFFFFFFFFFFFF))
    h ^= h >> np.uint64(31)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(29)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(32)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _stones(x: np.ndarray, y: np.ndarray, look: FloorLook, seed: int) -> np.ndarray:
    """Albedo of a floor of loose stones at world (X, Y) mm: a jittered power-Voronoi mosaic.

    Each grid cell holds one stone (jittered centre, random weight so sizes vary ~4-10 mm,
    random grey, slightly darker towards its rim); narrow dark cracks separate stones.
    """
    g = look.cell_mm
    fx, fy = x / g, y / g
    ix0, iy0 = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    best = np.full(x.shape, np.inf, dtype=np.float32)
    second = np.full(x.shape, np.inf, dtype=np.float32)
    best_ix = np.zeros(x.shape, dtype=np.int64)
    best_iy = np.zeros(x.shape, dtype=np.int64)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            cx, cy = ix0 + dx, iy0 + dy
            sx = cx + 0.1 + 0.8 * _hash01(cx, cy, seed, 1)
            sy = cy + 0.1 + 0.8 * _hash01(cx, cy, seed, 2)
            wgt = 0.25 * (_hash01(cx, cy, seed, 3) - 0.5)
            dist = ((fx - sx) ** 2 + (fy - sy) ** 2 - wgt).astype(np.float32)
            closer = dist < best
            second = np.where(closer, best, np.minimum(second, dist))
            best = np.where(closer, dist, best)
            best_ix = np.where(closer, cx, best_ix)
            best_iy = np.where(closer, cy, best_iy)
    lo, hi = look.grey_range
    grey = lo + (hi - lo) * _hash01(best_ix, best_iy, seed, 4)
    # gap between the nearest two stones, approximately in mm
    r1 = np.sqrt(np.maximum(best, 0.0))
    r2 = np.sqrt(np.maximum(second, 0.0))
    gap = (r2 - r1) * g
    crack = np.clip(gap / look.crack_mm, 0.0, 1.0)
    crack = look.crack_grey_factor + (1 - look.crack_grey_factor) * crack * crack * (3 - 2 * crack)
    rim = 1.0 - look.rim_darkening * np.clip(r1 / 0.75, 0.0, 1.0) ** 2
    return (grey * crack * rim).astype(np.float32)


def _pixel_box(camera: CameraModel, pts_world: np.ndarray, pad: int = 2) -> tuple[int, ...] | None:
    """Pixel box (v0, v1, u0, u1), end-exclusive, covering the image of ``pts_world``."""
    w, h = camera.image_size
    px = camera.world_to_pixel(pts_world)
    px = px[np.all(np.isfinite(px), axis=1)]
    if len(px) == 0:
        return None
    u0 = max(int(np.floor(px[:, 0].min())) - pad, 0)
    u1 = min(int(np.ceil(px[:, 0].max())) + pad + 1, w)
    v0 = max(int(np.floor(px[:, 1].min())) - pad, 0)
    v1 = min(int(np.ceil(px[:, 1].max())) + pad + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _circle_pts(x: float, y: float, r: float, z: float, n: int = 32) -> np.ndarray:
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([x + r * np.cos(phi), y + r * np.sin(phi), np.full(n, z)], axis=-1)


def _outline(occ: Occluder, n: int = 9) -> np.ndarray:
    """Points (4n, 3) along the edges of the occluder's rectangle, world mm."""
    ca, sa = math.cos(math.radians(occ.angle_deg)), math.sin(math.radians(occ.angle_deg))
    t = np.linspace(-1, 1, n)
    one = np.ones_like(t)
    edge = []
    for ea, eb in ((t, one), (t, -one), (one, t), (-one, t)):
        a, b = ea * occ.half_length_mm, eb * occ.half_width_mm
        edge.append(np.stack([occ.x_mm + a * ca - b * sa, occ.y_mm + a * sa + b * ca,
                              np.full_like(t, occ.z_mm)], axis=-1))
    return np.concatenate(edge)


def _union(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


def _intersect(a, b):
    if a is None or b is None:
        return None
    r = max(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), min(a[3], b[3])
    return r if r[0] < r[1] and r[2] < r[3] else None


def _background(scene: TrackingScene, geom: _Geometry) -> tuple[np.ndarray, np.ndarray]:
    """The static scene: supersampled radiance (float32) and its pixel image (float64)."""
    key = json.dumps([scene.to_json()[k] for k in
                      ("camera", "seed", "lighting", "floor", "pebbles", "cables", "rings",
                       "discs", "supersample")])
    if key in _BACKGROUND_CACHE:
        return _BACKGROUND_CACHE[key]
    s = scene.supersample
    everything = (slice(None), slice(None))
    x, y = geom.plane(everything, 0.0)
    albedo = _stones(x, y, scene.floor, scene.seed)
    cam = scene.camera

    def paint(box, fn):
        """Composite fn(sl, X, Y) -> (coverage, grey) over the samples of pixel box ``box``."""
        if box is None:
            return
        sl = (slice(box[0] * s, box[1] * s), slice(box[2] * s, box[3] * s))
        cov, grey = fn(sl, x[sl], y[sl])
        albedo[sl] = albedo[sl] * (1 - cov) + cov * grey

    for p in scene.pebbles:
        def pebble(sl, px, py, p=p):
            c, sn = math.cos(math.radians(p.angle_deg)), math.sin(math.radians(p.angle_deg))
            a = (px - p.x_mm) * c + (py - p.y_mm) * sn
            b = -(px - p.x_mm) * sn + (py - p.y_mm) * c
            k = np.sqrt((a / p.a_mm) ** 2 + (b / p.b_mm) ** 2)
            k = k * (1.0 + p.lump * np.cos(3 * np.arctan2(b, a) + p.lump_phase))
            d = (k - 1.0) * min(p.a_mm, p.b_mm)
            shade = 0.92 + 0.08 * np.clip(1 - k * k, 0, 1)
            return _coverage(d, geom.iso_footprint(sl, 0.0)), p.grey * shade
        paint(_pixel_box(cam, _circle_pts(p.x_mm, p.y_mm, p.a_mm * 1.2, 0.0)), pebble)
    for cb in scene.cables:
        def cable(sl, px, py, cb=cb):
            dx, dy = cb.x1_mm - cb.x0_mm, cb.y1_mm - cb.y0_mm
            length = math.hypot(dx, dy)
            nx, ny = -dy / length, dx / length
            along = ((px - cb.x0_mm) * dx + (py - cb.y0_mm) * dy) / length
            d = np.abs((px - cb.x0_mm) * nx + (py - cb.y0_mm) * ny) - cb.width_mm / 2
            d = np.where((along < 0) | (along > length), np.inf, d)
            return _coverage(d, geom.footprint(sl, 0.0, nx, ny)), cb.grey
        paint((0, cam.image_size[1], 0, cam.image_size[0]), cable)
    for rg in scene.rings:
        def ring(sl, px, py, rg=rg):
            dx, dy = px - rg.x_mm, py - rg.y_mm
            rho = np.maximum(np.hypot(dx, dy), 1e-9)
            mid, half = (rg.outer_mm + rg.inner_mm) / 2, (rg.outer_mm - rg.inner_mm) / 2
            d = np.abs(rho - mid) - half
            return _coverage(d, geom.footprint(sl, 0.0, dx / rho, dy / rho)), rg.grey
        paint(_pixel_box(cam, _circle_pts(rg.x_mm, rg.y_mm, rg.outer_mm, 0.0)), ring)
    for dk in scene.discs:
        def disc(sl, px, py, dk=dk):
            dx, dy = px - dk.x_mm, py - dk.y_mm
            rho = np.maximum(np.hypot(dx, dy), 1e-9)
            d = rho - dk.radius_mm
            return _coverage(d, geom.footprint(sl, 0.0, dx / rho, dy / rho)), dk.grey
        paint(_pixel_box(cam, _circle_pts(dk.x_mm, dk.y_mm, dk.radius_mm, 0.0)), disc)

    radiance = (albedo * scene.lighting.factor(x, y)).astype(np.float32)
    result = (radiance, downsample(radiance, s).astype(np.float64))
    if len(_BACKGROUND_CACHE) >= 3:
        _BACKGROUND_CACHE.pop(next(iter(_BACKGROUND_CACHE)))
    _BACKGROUND_CACHE[key] = result
    return result


class _FastSensor:
    """:func:`.render.sensor` with its vignetting map computed once (same model, same output)."""

    def __init__(self, model: SensorModel, size: tuple[int, int]):
        self.model = model
        self.vignette = (model.gain * (1.0 - model.vignetting * radial_r2(size))).astype(
            np.float32)

    def __call__(self, ideal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        img = ideal.astype(np.float32)
        if self.model.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.model.blur_sigma_px,
                                   borderType=cv2.BORDER_REFLECT)
        img *= self.vignette
        if self.model.noise_sd > 0:
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(
                self.model.noise_sd)
        np.rint(img, out=img)
        np.clip(img, 0, 255, out=img)
        return img.astype(np.uint8)


class TrackingRenderer:
    """Renders frames of a :class:`TrackingScene`; the static background is built once.

    Building the background (floor stones and distractors at 3x3 samples per pixel) takes a
    few seconds the first time per scene in a process; it is kept for later renderers.
    """

    def __init__(self, scene: TrackingScene):
        self.scene = scene
        self.geom = _geometry(scene.camera, scene.supersample)
        self.background_ss, self.background = _background(scene, self.geom)
        self._sensor = _FastSensor(scene.sensor, scene.camera.image_size)

    def robot_box(self, state: RobotState) -> tuple[int, int, int, int] | None:
        """The pixel box (v0, v1, u0, u1) re-rendered for ``state`` (robot and occluder)."""
        sc, look = self.scene, self.scene.robot
        th = math.radians(state.heading_deg)
        c, s = math.cos(th), math.sin(th)
        pts = []
        for bx, by, top in ((look.body_x_mm, look.body_y_mm, look.body_top_mm),
                            (look.blade_x_mm, look.blade_y_mm, look.blade_top_mm)):
            for a in bx:
                for b in by:
                    for z in (0.0, top):
                        pts.append([state.x_c_mm + a * c - b * s, state.y_c_mm + a * s + b * c, z])
        pts = np.array(pts)
        m = look.plate_margin_mm
        phi = np.linspace(0, 2 * np.pi, 32, endpoint=False)
        plates = np.concatenate([
            _disc_points(x, y, z, r + m, state.heading_deg, state.pitch_deg, phi)
            for x, y, z, r in self._targets(state)])
        box = _pixel_box(sc.camera, np.concatenate([pts, plates]))
        if state.occluder is not None:
            box = _union(box, _pixel_box(sc.camera, _outline(state.occluder), pad=3))
        w, hgt = sc.camera.image_size
        return _intersect(box, (0, hgt, 0, w))

    def ideal(self, state: RobotState) -> np.ndarray:
        """The ideal radiance (H, W) float grey levels of ``state``, before the sensor."""
        img = self.background.copy()
        box = self.robot_box(state)
        if box is not None:
            v0, v1, u0, u1 = box
            img[v0:v1, u0:u1] = downsample(self._render_box(state, box), self.scene.supersample)
        return img

    def render(self, state: RobotState) -> np.ndarray:
        """The 8-bit grey camera image (H, W) of ``state``; reproducible per (seed, frame)."""
        rng = np.random.default_rng([self.scene.seed, int(state.frame), 0x7AC4])
        return self._sensor(self.ideal(state), rng)

    def _render_box(self, state: RobotState, box: tuple[int, int, int, int]) -> np.ndarray:
        """Supersampled radiance of pixel box ``box``: robot, targets, occluder over the floor.

        Each part is computed only over the samples of its own image box. The robot's boxes
        and the occluder are lit by the light at their centre (the light varies by < 1 % over
        them); the target plates sample the light at every sample.
        """
        s = self.scene.supersample
        val = self.background_ss[box[0] * s:box[1] * s, box[2] * s:box[3] * s].copy()
        self._paint_robot(val, box, state)
        self._paint_targets(val, box, state)
        if state.occluder is not None:
            self._paint_occluder(val, box, state.occluder)
        return val

    def _part(self, box: tuple[int, int, int, int], pts: np.ndarray, pad: int = 2):
        """(slice into the samples of ``box``, slice into the full sample grid) of the image
        of world points ``pts`` (mm), or None when it misses the box."""
        s = self.scene.supersample
        sub = _intersect(_pixel_box(self.scene.camera, pts, pad), box)
        if sub is None:
            return None
        rel = (slice((sub[0] - box[0]) * s, (sub[1] - box[0]) * s),
               slice((sub[2] - box[2]) * s, (sub[3] - box[2]) * s))
        return rel, (slice(sub[0] * s, sub[1] * s), slice(sub[2] * s, sub[3] * s))

    def _paint_robot(self, val: np.ndarray, box: tuple[int, int, int, int],
                     state: RobotState) -> None:
        """Paint the robot's body and blade boxes (lids and walls) into ``val`` in place.

        A ray is inside a box between the heights where it crosses the box's slabs along the
        robot's x and y axes; where it enters through the lid it sees the lid.
        """
        look, geom, light = self.scene.robot, self.geom, self.scene.lighting
        th = math.radians(state.heading_deg)
        ch, sh = math.cos(th), math.sin(th)
        cz = geom.c[2]
        # robot-frame position (a, b) of a ray at height Z: a0 + (Z - cz) * qa, likewise b
        ox, oy = geom.c[0] - state.x_c_mm, geom.c[1] - state.y_c_mm
        a0, b0 = ox * ch + oy * sh, -ox * sh + oy * ch
        for bx, by, top, lid_grey in ((look.body_x_mm, look.body_y_mm, look.body_top_mm,
                                       look.body_grey),
                                      (look.blade_x_mm, look.blade_y_mm, look.blade_top_mm,
                                       look.blade_grey)):
            corners = np.array([[state.x_c_mm + a * ch - b * sh, state.y_c_mm + a * sh + b * ch, z]
                                for a in bx for b in by for z in (0.0, top)])
            p = self._part(box, corners)
            if p is None:
                continue
            rel, ab = p
            qx, qy = geom.qx32[ab], geom.qy32[ab]
            c32, s32 = np.float32(ch), np.float32(sh)
            qa, qb = qx * c32 + qy * s32, qy * c32 - qx * s32
            # Z interval [lo, hi] in which the ray is inside the box; hi is where it enters
            lo = np.zeros(qa.shape, np.float32)
            hi = np.full(qa.shape, top, np.float32)
            with np.errstate(divide="ignore", invalid="ignore"):
                for p0, q, (e0, e1) in ((a0, qa, bx), (b0, qb, by)):
                    inv = np.float32(1.0) / q
                    z0 = (e0 - p0) * inv
                    z1 = (e1 - p0) * inv
                    np.maximum(lo, np.minimum(z0, z1) + np.float32(cz), out=lo)
                    np.minimum(hi, np.maximum(z0, z1) + np.float32(cz), out=hi)
            inside = lo <= hi
            lid = hi >= np.float32(top - 1e-3)
            lit = float(light.factor(corners[:, 0].mean(), corners[:, 1].mean()))
            grey = np.where(lid, np.float32(lid_grey * lit), np.float32(look.wall_grey * lit))
            v = val[rel]
            v[inside] = grey[inside]

    def _targets(self, state: RobotState) -> list[tuple[float, float, float, float]]:
        """(x, y, z, radius) mm of the large and the small target of ``state``."""
        sc = self.scene
        zc = sc.target_height_mm if math.isnan(state.z_c_mm) else state.z_c_mm
        zb = sc.target_height_mm if math.isnan(state.z_b_mm) else state.z_b_mm
        return [(state.x_c_mm, state.y_c_mm, zc, sc.large_radius_mm),
                (state.x_b_mm, state.y_b_mm, zb, sc.small_radius_mm)]

    def _paint_targets(self, val: np.ndarray, box: tuple[int, int, int, int],
                       state: RobotState) -> None:
        """Composite the two targets on their plates into ``val``.

        A plate is the plane through its target's centre with :func:`plate_normal`; each
        sample ray C + t (qx, qy, 1) meets it at t = n.(P - C) / n.(qx, qy, 1) (horizontal
        plates: t = z - C_z, the flat scenes' drawing exactly). The footprint across the
        edge is taken on the horizontal plane at the target's height (a tilt of a few degrees
        changes it by < 0.5 %).
        """
        sc, look, geom = self.scene, self.scene.robot, self.geom
        n = plate_normal(state.heading_deg, state.pitch_deg)
        for cx, cy, h, r in self._targets(state):
            rp = r + look.plate_margin_mm
            phi = np.linspace(0, 2 * np.pi, 32, endpoint=False)
            p = self._part(box, _disc_points(cx, cy, h, rp, state.heading_deg, state.pitch_deg,
                                             phi))
            if p is None:
                continue
            rel, ab = p
            if state.pitch_deg == 0.0:
                px, py = geom.plane(ab, h)
                dx, dy = px - cx, py - cy
                rho = np.maximum(np.hypot(dx, dy), 1e-12)
            else:
                c = geom.c
                t = (n[0] * (cx - c[0]) + n[1] * (cy - c[1]) + n[2] * (h - c[2])) / (
                    n[0] * geom.qx[ab] + n[1] * geom.qy[ab] + n[2])
                px, py = c[0] + t * geom.qx[ab], c[1] + t * geom.qy[ab]
                dx, dy, dz = px - cx, py - cy, c[2] + t - h
                rho = np.maximum(np.sqrt(dx * dx + dy * dy + dz * dz), 1e-12)
            nx, ny = dx / rho, dy / rho
            w = geom.footprint(ab, h, nx, ny)
            c_plate = _coverage(rho - rp, w)
            c_target = _coverage(rho - r, w)
            surface = (look.plate_grey + (look.target_grey - look.plate_grey) * c_target)
            surface *= sc.lighting.factor(px, py)
            v = val[rel]
            v += (c_plate * (surface - v)).astype(np.float32)

    def _paint_occluder(self, val: np.ndarray, box: tuple[int, int, int, int],
                        occ: Occluder) -> None:
        """Composite the occluding board into ``val``.

        Board-frame coordinates: a along its length, b across; the coverage of the rectangle
        is the product of the box-filtered coverages of its two slabs.
        """
        geom = self.geom
        p = self._part(box, _outline(occ), pad=3)
        if p is None:
            return
        rel, ab = p
        ca, sa = math.cos(math.radians(occ.angle_deg)), math.sin(math.radians(occ.angle_deg))
        f = occ.z_mm - geom.c[2]
        cov = None
        for ea, eb, half in ((ca, sa, occ.half_length_mm), (-sa, ca, occ.half_width_mm)):
            off = (geom.c[0] - occ.x_mm) * ea + (geom.c[1] - occ.y_mm) * eb
            e32, f32 = np.float32(ea), np.float32(eb)
            t = geom.qx32[ab] * np.float32(f * ea)
            t += geom.qy32[ab] * np.float32(f * eb)
            t += np.float32(off)
            w = np.abs(geom.dqx_u[ab] * e32 + geom.dqy_u[ab] * f32)
            w += np.abs(geom.dqx_v[ab] * e32 + geom.dqy_v[ab] * f32)
            w *= np.float32(abs(f))
            np.abs(t, out=t)
            t -= np.float32(half)
            t /= w
            np.subtract(np.float32(0.5), t, out=t)
            np.clip(t, 0.0, 1.0, out=t)
            cov = t if cov is None else cov * t
        lit = float(self.scene.lighting.factor(np.array(occ.x_mm), np.array(occ.y_mm)))
        v = val[rel]
        v += (cov * (occ.grey * lit - v)).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Data sets and live frames
# ---------------------------------------------------------------------------------------------

_OCC_FIELDS = ("x_mm", "y_mm", "z_mm", "half_length_mm", "half_width_mm", "angle_deg", "grey")
CSV_COLUMNS = (
    "frame", "t_s", "x_c_mm", "y_c_mm", "heading_deg", "x_b_mm", "y_b_mm",
    "large_visible", "small_visible", "large_u_px", "large_v_px", "small_u_px", "small_v_px",
    "occluded", "large_occluded", "small_occluded", "centre_to_blade_mm", "label",
) + tuple(f"occluder_{f}" for f in _OCC_FIELDS) + ("z_c_mm", "z_b_mm", "pitch_deg")


def _state_row(st: RobotState) -> list:
    row = [st.frame, repr(st.t_s), repr(st.x_c_mm), repr(st.y_c_mm), repr(st.heading_deg),
           repr(st.x_b_mm), repr(st.y_b_mm), int(st.large_visible), int(st.small_visible),
           repr(st.large_px[0]), repr(st.large_px[1]), repr(st.small_px[0]),
           repr(st.small_px[1]), st.occluded, repr(st.large_occluded),
           repr(st.small_occluded), repr(st.centre_to_blade_mm), st.label]
    occ = st.occluder
    row += [repr(float(getattr(occ, f))) if occ else "" for f in _OCC_FIELDS]
    return row + [repr(st.z_c_mm), repr(st.z_b_mm), repr(st.pitch_deg)]


def read_truth(directory: Path | str) -> list[RobotState]:
    """The per-frame ground truth of a :func:`tracking_set` directory (its ``truth.csv``); a
    set written before the heights were recorded reads with NaN heights and pitch 0."""
    out = []
    with open(Path(directory) / "truth.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            occ = None
            if r["occluder_x_mm"]:
                occ = Occluder(**{f: float(r[f"occluder_{f}"]) for f in _OCC_FIELDS})
            out.append(RobotState(
                frame=int(r["frame"]), t_s=float(r["t_s"]), x_c_mm=float(r["x_c_mm"]),
                y_c_mm=float(r["y_c_mm"]), heading_deg=float(r["heading_deg"]),
                large_visible=r["large_visible"] == "1", small_visible=r["small_visible"] == "1",
                large_px=(float(r["large_u_px"]), float(r["large_v_px"])),
                small_px=(float(r["small_u_px"]), float(r["small_v_px"])),
                occluded=r["occluded"], large_occluded=float(r["large_occluded"]),
                small_occluded=float(r["small_occluded"]),
                centre_to_blade_mm=float(r["centre_to_blade_mm"]), label=r["label"],
                occluder=occ, z_c_mm=float(r.get("z_c_mm") or "nan"),
                z_b_mm=float(r.get("z_b_mm") or "nan"), pitch_deg=float(r.get("pitch_deg") or 0),
            ))
    return out


def tracking_set(
    name: str, *, seed: int = 0, n_frames: int | None = None, fps: float = 16.0
) -> Path:
    """A rendered :func:`scenario` on disk (cached under ``$DOZERVISION_CACHE``). Returns the dir.

    Files: ``frame_00000.png`` ... (8-bit grey), ``truth.csv`` (one row per frame: every
    :class:`RobotState` field, ``large_px`` as ``large_u_px, large_v_px`` etc., the derived
    ``x_b_mm, y_b_mm``, booleans as 0/1, the occluder's fields or empty, then the targets'
    heights ``z_c_mm, z_b_mm`` and ``pitch_deg``; read it back with
    :func:`read_truth`) and ``truth.json`` (``camera`` with its floor pose, ``scene`` = every
    scene parameter, ``fps``, ``n_frames``, ``files``).
    """
    params = {"name": name, "seed": seed, "n_frames": n_frames, "fps": fps}

    def build(out: Path) -> None:
        scene, states = scenario(name, seed=seed, n_frames=n_frames, fps=fps)
        renderer = TrackingRenderer(scene)
        files = []
        for st in states:
            fname = f"frame_{st.frame:05d}.png"
            write_png(out / fname, renderer.render(st), compression=1)
            files.append(fname)
        with open(out / "truth.csv", "w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(CSV_COLUMNS)
            for st in states:
                wr.writerow(_state_row(st))
        truth = {"scenario": name, "camera": camera_to_json(scene.camera),
                 "scene": scene.to_json(), "fps": fps, "n_frames": len(states), "files": files}
        (out / "truth.json").write_text(json.dumps(truth, indent=1))

    return cached(f"track-{name}", params, build, producer=__name__)


def live_frames(
    name: str = "path", *, seed: int = 0, fps: float = 16.0, loop: bool = True
) -> Iterator[tuple[RobotState, np.ndarray]]:
    """Frames of a scenario rendered on the fly, (truth, 8-bit image), as fast as asked for.

    The caller paces them (one every 1/fps s for a live source). With ``loop`` the scenario
    repeats for ever; frame numbers and times keep counting, so every frame's noise differs.
    """
    scene, states = scenario(name, seed=seed, fps=fps)
    renderer = TrackingRenderer(scene)
    k = 0
    while True:
        for st in states:
            st = replace(st, frame=k, t_s=k / fps)
            yield st, renderer.render(st)
            k += 1
        if not loop:
            return
