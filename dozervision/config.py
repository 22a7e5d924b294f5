"""The rig configuration: one TOML file with every number of the rig, checked and converted.

The file (``calib/rig.toml`` for the reference rig; a copy ships as the package data file
``dozervision/data/rig.toml``) has one ``[section]`` per part of the rig. Every dimensional value
is a string with its unit (``height = "190 mm"``, ``frame_rate = "16 Hz"``); it is converted to
the canonical unit of its dimension:

===========  ===================  =========
dimension    accepted units       canonical
===========  ===================  =========
length       nm, um, mm, cm, m    mm
angle        deg, rad             deg
time         us, ms, s            s
frequency    Hz, kHz              Hz
velocity     mm/s, cm/s, m/s      mm/s
pixels       px                   px
resolution   mm/px                mm/px
===========  ===================  =========

Dimensionless values (counts, fractions, baud rate, port names, booleans, method names) are plain
TOML values of the right type. The loaded configuration is a :class:`RigConfig` of small frozen
dataclasses, one per section, whose field names carry the canonical unit (``height_mm``,
``frame_rate_hz``).

Every problem with the file raises :class:`~dozervision.errors.UserError` with a one-line message
that names the file and the key, e.g.
``calib/rig.toml: [targets] height: expected a length (nm, um, mm, cm, m), got '190 deg'``.

A few dimensional keys also accept ``"auto"`` (``[laser] axis_x``, ``start_angle``,
``start_stripe_x``: derived from the others, :data:`LASER_START_RULES`), loaded as None. The
height-map grid (``[heightmap]`` cell size and extent) must fit in :data:`GRID_MAX_BYTES` of
memory.

The schema is the single declarative table :data:`SCHEMA` (section -> key -> :class:`Key`) plus
the cross-field rules :data:`CROSS_CHECKS`; a new key is one row there plus one field in its
section's dataclass (checked at import). :func:`describe_schema` lists the rows, and
:func:`rig_keys_markdown` renders them as the table of ``docs/rig-config.md``.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from dozervision.errors import UserError
from dozervision.laser import ESTIMATOR_NAMES

__all__ = [
    "CROSS_CHECKS",
    "CrossCheck",
    "Dimension",
    "PLAIN_KINDS",
    "DEFAULT_RIG_PATH",
    "DIMENSIONS",
    "GRID_BYTES_PER_CELL",
    "GRID_MAX_BYTES",
    "LASER_START_RULES",
    "SCHEMA",
    "HeightmapConfig",
    "Key",
    "LaserConfig",
    "RigConfig",
    "RobotConfig",
    "ScanCameraConfig",
    "SchemaRow",
    "Section",
    "SerialConfig",
    "TargetsConfig",
    "TaskSpaceConfig",
    "TrackingCameraConfig",
    "default_rig",
    "describe_schema",
    "load_rig",
    "parse_rig",
    "rig_keys_markdown",
]

#: The packaged default configuration (identical to the repository's ``calib/rig.toml``).
DEFAULT_RIG_PATH: Path = Path(__file__).resolve().parent / "data" / "rig.toml"


# --------------------------------------------------------------------------------------------
# Section dataclasses (canonical units in the field names)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TaskSpaceConfig:
    """The elevated floor the robot works on. Lengths in mm."""

    width_mm: float
    scanned_length_mm: float
    stone_size_min_mm: float
    stone_size_max_mm: float
    pile_height_mm: float


@dataclass(frozen=True)
class TrackingCameraConfig:
    """The overhead camera that tracks the robot's targets.

    Image size in px, height in mm, focal length in px, frame rate in Hz. ``threshold`` is
    ``"auto"`` or a fixed grey level 0..255. ``calibration_path`` is the camera's calibration file
    (relative paths are relative to the working directory).
    """

    image_width_px: int
    image_height_px: int
    height_above_floor_mm: float
    focal_length_px: float
    frame_rate_hz: float
    threshold: int | str
    calibration_path: str

    @property
    def frame_period_s(self) -> float:
        """Time between two tracker frames, in s."""
        return 1.0 / self.frame_rate_hz

    @property
    def floor_resolution_mm_per_px(self) -> float:
        """Nominal size of one pixel on the floor, in mm/px (height / focal length)."""
        return self.height_above_floor_mm / self.focal_length_px


@dataclass(frozen=True)
class TargetsConfig:
    """The two bright circular targets on the robot. Lengths in mm."""

    height_mm: float
    height_variation_mm: float
    large_diameter_mm: float
    small_diameter_mm: float
    centre_to_blade_mm: float
    centre_to_blade_tolerance_mm: float
    polarity: str = "bright"  # "bright" targets on a darker plate, or "dark" on a lighter one
    level_contrast: float = 40.0  # grey levels a target must stand out by (automatic levels)
    level_relative: float = 0.4  # of the strongest target-sized contrast in the frame


@dataclass(frozen=True)
class RobotConfig:
    """Robot geometry and limits used by the auxiliary variables. Lengths in mm, speed in mm/s;
    ``min_known_share``: the smallest fraction of a variable's area that must have a height."""

    blade_width_mm: float
    ridge_width_mm: float
    delta_a_mm: float
    robot_width_mm: float
    epsilon_mm: float
    max_speed_mm_per_s: float
    max_accumulation_mm: float
    min_known_share: float


@dataclass(frozen=True)
class ScanCameraConfig:
    """The overhead camera that sees the laser stripe. Image size in px."""

    image_width_px: int
    image_height_px: int
    calibration_path: str


@dataclass(frozen=True)
class LaserConfig:
    """The line laser on its stepper motor and the stripe extraction.

    Height in mm, wavelength in mm (see :attr:`wavelength_nm`), start angle in deg, beam width in
    px; step counts in microsteps; ``threshold_fraction`` is a fraction of the beam's peak.

    Where the scanner is (world frame, what a tape measures): the stepper axis at height
    ``height_above_floor_mm`` and world X ``axis_x_mm``; the plane's angle from vertical at
    microstep 0 ``start_angle_deg``; where microstep 0's stripe meets the floor,
    ``start_stripe_x_mm`` (world X). ``None`` is ``"auto"`` in the file: derived from the
    others (:func:`dozervision.laser.plane.LaserGeometry.from_rig`; :data:`LASER_START_RULES`).
    """

    height_above_floor_mm: float
    axis_x_mm: float | None
    start_angle_deg: float | None
    start_stripe_x_mm: float | None
    microsteps_per_rev: int
    frames: int
    coarse_frames: int
    coarse_step_microsteps: int
    fine_step_microsteps: int
    threshold_fraction: float
    max_beam_width_px: float
    stripe_orientation: str
    stripe_estimator: str
    wavelength_mm: float
    triangulation: str
    approach_microsteps: int = 4

    @property
    def microstep_deg(self) -> float:
        """Angle of one stepper microstep, in deg (0.05625 deg at 6400 microsteps/rev)."""
        return 360.0 / self.microsteps_per_rev

    @property
    def wavelength_nm(self) -> float:
        """Laser wavelength, in nm."""
        return self.wavelength_mm * 1e6

    def step_after_frame(self, index: int) -> int:
        """Microsteps to advance after laser-on frame ``index`` (0-based) has been saved."""
        if not 0 <= index < self.frames:
            raise IndexError(f"frame index {index} outside 0..{self.frames - 1}")
        if index < self.coarse_frames:
            return self.coarse_step_microsteps
        return self.fine_step_microsteps

    def frame_microsteps(self) -> tuple[int, ...]:
        """Stepper position of every laser-on frame, in microsteps from the first frame."""
        positions = [0]
        for index in range(self.frames - 1):
            positions.append(positions[-1] + self.step_after_frame(index))
        return tuple(positions)


@dataclass(frozen=True)
class HeightmapConfig:
    """The height-map grid. Cell size in mm; ``bridge_gaps``: how many local stripe spacings
    (plus a cell) a gap along the sweep may span to be interpolated and flagged filled (0: off;
    :func:`dozervision.laser.heightmap.bridge_sweep_gaps`). The grid covers world X
    ``x_min_mm``..``x_max_mm`` and Y ``y_min_mm``..``y_max_mm`` (outer cell edges, mm; the
    last cell reaches past the upper end when the extent is not a whole number of cells)."""

    cell_size_mm: float
    bridge_gaps: float
    x_min_mm: float
    x_max_mm: float
    y_min_mm: float
    y_max_mm: float

    @property
    def grid_cells(self) -> tuple[int, int]:
        """(nx, ny): the grid's cells along X and Y."""
        return (_cells(self.x_max_mm - self.x_min_mm, self.cell_size_mm),
                _cells(self.y_max_mm - self.y_min_mm, self.cell_size_mm))


def _cells(length_mm: float, cell_mm: float) -> int:
    """Cells of ``cell_mm`` covering ``length_mm`` (a whole number within 1e-6 of a cell is
    that number; else rounded up), at least 1. The rule of
    :meth:`dozervision.laser.heightmap.GridSpec.from_ranges`."""
    n = length_mm / cell_mm
    return max(1, round(n) if abs(n - round(n)) < 1e-6 else math.ceil(n))


@dataclass(frozen=True)
class SerialConfig:
    """The serial line to PC1. Baud rate in bit/s, acknowledgement timeout in s;
    ``pc1_lost_s``: PC2 declares PC1 lost after this long without a frame from it, s (PC1 must
    send heartbeats at least every third of it)."""

    port: str
    baud: int
    ack_timeout_s: float
    pc1_lost_s: float
    step_retries: int = 5


@dataclass(frozen=True)
class RigConfig:
    """The whole rig configuration, in canonical units; ``source`` is the file it came from."""

    task_space: TaskSpaceConfig
    tracking_camera: TrackingCameraConfig
    targets: TargetsConfig
    robot: RobotConfig
    scan_camera: ScanCameraConfig
    laser: LaserConfig
    heightmap: HeightmapConfig
    serial: SerialConfig
    source: str


# --------------------------------------------------------------------------------------------
# Units
# --------------------------------------------------------------------------------------------


class Dimension(NamedTuple):
    """A physical dimension: its name for messages, canonical unit and accepted units.

    ``units`` maps a unit to ``(multiplier, divisor)``: canonical = value * multiplier / divisor
    (two numbers so that sub-units such as nm convert without rounding noise).
    """

    noun: str
    canonical: str
    units: dict[str, tuple[float, float]]


DIMENSIONS: dict[str, Dimension] = {
    "length": Dimension(
        "a length", "mm",
        {"nm": (1, 1e6), "um": (1, 1e3), "mm": (1, 1), "cm": (10, 1), "m": (1000, 1)},
    ),
    "angle": Dimension("an angle", "deg", {"deg": (1, 1), "rad": (180, math.pi)}),
    "time": Dimension("a time", "s", {"us": (1, 1e6), "ms": (1, 1e3), "s": (1, 1)}),
    "frequency": Dimension("a frequency", "Hz", {"Hz": (1, 1), "kHz": (1000, 1)}),
    "velocity": Dimension(
        "a velocity", "mm/s", {"mm/s": (1, 1), "cm/s": (10, 1), "m/s": (1000, 1)}
    ),
    "pixels": Dimension("a pixel quantity", "px", {"px": (1, 1)}),
    "resolution": Dimension("a resolution", "mm/px", {"mm/px": (1, 1)}),
}

#: Kinds of dimensionless values (plain TOML values).
PLAIN_KINDS: tuple[str, ...] = ("int", "float", "bool", "str")

_QUANTITY = re.compile(
    r"^\s*(?P<num>[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?)\s*(?P<unit>\S.*?)?\s*$"
)


# --------------------------------------------------------------------------------------------
# The schema
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Key:
    """One key of the rig file.

    ``field`` is the dataclass field; ``kind`` is a dimension of :data:`DIMENSIONS` (the value is
    a quantity string) or one of :data:`PLAIN_KINDS`. Bounds (``gt``, ``ge``, ``lt``, ``le``) are
    in the canonical unit. ``choices`` are the accepted strings: for kind ``"str"`` the only
    values; for kind ``"int"`` accepted in place of a number (``threshold = "auto"``). ``unit``
    labels a plain value in :func:`describe_schema` (``"px"``, ``"microsteps"``).
    """

    field: str
    kind: str
    doc: str
    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    choices: tuple[str, ...] = ()
    unit: str = ""


@dataclass(frozen=True)
class Section:
    """One ``[section]`` of the rig file: its dataclass, its meaning and its keys."""

    cls: type
    doc: str
    keys: dict[str, Key]


_POS = {"gt": 0.0}

SCHEMA: dict[str, Section] = {
    "task_space": Section(TaskSpaceConfig, "The elevated floor the robot works on.", {
        "width": Key("width_mm", "length", "Task-space width, along world Y.", **_POS),
        "scanned_length": Key(
            "scanned_length_mm", "length", "Length covered by a laser scan, along world X.", **_POS
        ),
        "stone_size_min": Key(
            "stone_size_min_mm", "length", "Smallest loose stone of the material.", **_POS
        ),
        "stone_size_max": Key(
            "stone_size_max_mm", "length", "Largest loose stone of the material.", **_POS
        ),
        "pile_height": Key("pile_height_mm", "length", "Nominal height of a pile.", **_POS),
    }),
    "tracking_camera": Section(TrackingCameraConfig, "Overhead camera tracking the targets.", {
        "image_width": Key("image_width_px", "int", "Image width.", ge=1, unit="px"),
        "image_height": Key("image_height_px", "int", "Image height.", ge=1, unit="px"),
        "height_above_floor": Key(
            "height_above_floor_mm", "length",
            "Nominal camera height above the floor (the calibration gives the real pose).", **_POS
        ),
        "focal_length": Key(
            "focal_length_px", "pixels",
            "Nominal focal length (the calibration gives the real one).", **_POS
        ),
        "frame_rate": Key("frame_rate_hz", "frequency", "Tracker frame rate.", **_POS),
        "threshold": Key(
            "threshold", "int",
            "Grey level separating the targets from the background: 'auto' or a fixed 0..255.",
            ge=0, le=255, choices=("auto",),
        ),
        "calibration": Key(
            "calibration_path", "str", "Calibration file (intrinsics, distortion, floor pose)."
        ),
    }),
    "targets": Section(TargetsConfig, "The two bright circular targets on the robot.", {
        "height": Key("height_mm", "length", "Target height above the floor.", **_POS),
        "height_variation": Key(
            "height_variation_mm", "length",
            "Largest change of the target height during a pass.", ge=0.0
        ),
        "large_diameter": Key(
            "large_diameter_mm", "length", "Diameter of the large target over the robot centre.",
            **_POS
        ),
        "small_diameter": Key(
            "small_diameter_mm", "length", "Diameter of the small target over the blade edge.",
            **_POS
        ),
        "centre_to_blade": Key(
            "centre_to_blade_mm", "length", "Distance between the two target centres.", **_POS
        ),
        "centre_to_blade_tolerance": Key(
            "centre_to_blade_tolerance_mm", "length",
            "Accepted deviation of the measured target distance from centre_to_blade.", ge=0.0
        ),
        "polarity": Key(
            "polarity", "str",
            "'bright' targets on a darker background, or 'dark' ones on a lighter one "
            "(optional: 'bright').",
            choices=("bright", "dark"),
        ),
        "level_contrast": Key(
            "level_contrast", "float",
            "Automatic levels: grey levels a target must stand out from its surroundings by "
            "(optional: 40).",
            ge=0.0, le=255.0,
        ),
        "level_relative": Key(
            "level_relative", "float",
            "Automatic levels: fraction of the strongest target-sized contrast in the frame a "
            "target must have (lamps, holes and pillars set none) (optional: 0.4).",
            ge=0.0, le=1.0,
        ),
    }),
    "robot": Section(RobotConfig, "Robot geometry and limits.", {
        "blade_width": Key("blade_width_mm", "length", "Blade width w_b.", **_POS),
        "ridge_width": Key(
            "ridge_width_mm", "length", "Width w_r of each ridge strip beside the blade.", **_POS
        ),
        "delta_a": Key(
            "delta_a_mm", "length", "Distance ahead of the blade where h_a is taken.", **_POS
        ),
        "robot_width": Key(
            "robot_width_mm", "length", "Robot width over which h_c is averaged.", **_POS
        ),
        "epsilon": Key(
            "epsilon_mm", "length", "Half-length along X of the height averaging strips.", **_POS
        ),
        "max_speed": Key("max_speed_mm_per_s", "velocity", "Largest robot speed.", **_POS),
        "max_accumulation": Key(
            "max_accumulation_mm", "length", "Largest material accumulation d_a,max.", **_POS
        ),
        "min_known_share": Key(
            "min_known_share", "float",
            "Smallest share (0..1] of a profile variable's area that must have a height.",
            gt=0.0, le=1.0,
        ),
    }),
    "scan_camera": Section(ScanCameraConfig, "Overhead camera seeing the laser stripe.", {
        "image_width": Key("image_width_px", "int", "Image width.", ge=1, unit="px"),
        "image_height": Key("image_height_px", "int", "Image height.", ge=1, unit="px"),
        "calibration": Key(
            "calibration_path", "str", "Calibration file (intrinsics, distortion, floor pose)."
        ),
    }),
    "laser": Section(LaserConfig, "Line laser on a stepper motor; stripe extraction.", {
        "height_above_floor": Key(
            "height_above_floor_mm", "length",
            "Height h_L of the stepper axis (the laser's emitting point) above the floor.", **_POS
        ),
        "axis_x": Key(
            "axis_x_mm", "length",
            "World X of the stepper axis (along the floor board's first row from its first "
            "inner corner), or 'auto': derived (see the rules below).", choices=("auto",),
        ),
        "start_angle": Key(
            "start_angle_deg", "angle",
            "Laser-plane angle from vertical at microstep 0 (positive: the stripe towards +X), "
            "or 'auto': derived.", gt=-90.0, lt=90.0, choices=("auto",),
        ),
        "start_stripe_x": Key(
            "start_stripe_x_mm", "length",
            "World X where microstep 0's stripe meets the floor, or 'auto': derived.",
            choices=("auto",),
        ),
        "microsteps_per_rev": Key(
            "microsteps_per_rev", "int", "Stepper microsteps per revolution.", ge=1,
            unit="microsteps",
        ),
        "frames": Key("frames", "int", "Laser-on images per scan.", ge=1, unit="frames"),
        "coarse_frames": Key(
            "coarse_frames", "int", "First frames taken with the coarse step.", ge=0,
            unit="frames",
        ),
        "coarse_step_microsteps": Key(
            "coarse_step_microsteps", "int", "Microsteps between coarse frames.", ge=1,
            unit="microsteps",
        ),
        "fine_step_microsteps": Key(
            "fine_step_microsteps", "int", "Microsteps between the remaining frames.", ge=1,
            unit="microsteps",
        ),
        "threshold_fraction": Key(
            "threshold_fraction", "float", "Beam threshold as a fraction of its peak.",
            gt=0.0, lt=1.0,
        ),
        "max_beam_width": Key(
            "max_beam_width_px", "pixels",
            "Largest beam width: stripe pieces further apart in one line are distinct.", **_POS
        ),
        "stripe_orientation": Key(
            "stripe_orientation", "str",
            "One stripe position per image column ('columns') or row ('rows'), or 'auto'.",
            choices=("columns", "rows", "auto"),
        ),
        "stripe_estimator": Key(
            "stripe_estimator", "str",
            "Sub-pixel stripe centre: 'centroid' (windowed, the default by measurement), "
            "'steger', 'gauss3' or 'mean' (the reference rig's).",
            choices=ESTIMATOR_NAMES,
        ),
        "wavelength": Key("wavelength_mm", "length", "Laser wavelength.", **_POS),
        "triangulation": Key(
            "triangulation", "str",
            "Height model: 'ray_plane' (exact) or 'reference' (A.24-A.30).",
            choices=("ray_plane", "reference"),
        ),
        "approach_microsteps": Key(
            "approach_microsteps", "int",
            "Backlash: a live scan approaches its first frame (and a resumed one) from this "
            "many microsteps below, in the scan's direction (optional: 4).",
            ge=0, le=6400, unit="microsteps",
        ),
    }),
    "heightmap": Section(HeightmapConfig, "The height-map grid.", {
        "cell_size": Key("cell_size_mm", "length", "Side of one grid cell.", **_POS),
        "bridge_gaps": Key(
            "bridge_gaps", "float",
            "Interpolate (flagged filled) across gaps along the sweep of up to this many local "
            "stripe spacings plus a cell; 0 keeps only measured cells.", ge=0.0, le=10.0,
        ),
        "x_min": Key("x_min_mm", "length", "Lower edge of the grid along world X."),
        "x_max": Key("x_max_mm", "length", "Upper edge of the grid along world X."),
        "y_min": Key("y_min_mm", "length", "Lower edge of the grid along world Y."),
        "y_max": Key("y_max_mm", "length", "Upper edge of the grid along world Y."),
    }),
    "serial": Section(SerialConfig, "Serial line to PC1.", {
        "port": Key("port", "str", "Serial device."),
        "baud": Key("baud", "int", "Baud rate.", ge=1, unit="bit/s"),
        "ack_timeout": Key(
            "ack_timeout_s", "time", "Longest wait for PC1's acknowledgement.", **_POS
        ),
        "pc1_lost_after": Key(
            "pc1_lost_s", "time",
            "PC2 declares PC1 lost after this long without a frame from it; PC1 must send "
            "heartbeats at least every third of it.", **_POS
        ),
        "step_retries": Key(
            "step_retries", "int",
            "Resends of an unanswered STEP_REQ (same frame and target) before a live scan "
            "stops (optional: 5).", ge=0, le=1000,
        ),
    }),
}


class CrossCheck(NamedTuple):
    """Rule ``[section] key  op  [other_section] other_key`` (op is '<' or '<=')."""

    section: str
    key: str
    op: str
    other_section: str
    other_key: str


CROSS_CHECKS: tuple[CrossCheck, ...] = (
    CrossCheck("task_space", "stone_size_min", "<=", "task_space", "stone_size_max"),
    CrossCheck("targets", "small_diameter", "<", "targets", "large_diameter"),
    CrossCheck("targets", "height_variation", "<", "targets", "height"),
    CrossCheck("targets", "centre_to_blade_tolerance", "<", "targets", "centre_to_blade"),
    CrossCheck("targets", "height", "<", "tracking_camera", "height_above_floor"),
    CrossCheck("laser", "coarse_frames", "<=", "laser", "frames"),
    CrossCheck("heightmap", "x_min", "<", "heightmap", "x_max"),
    CrossCheck("heightmap", "y_min", "<", "heightmap", "y_max"),
)

#: The rules of ``[laser] axis_x``, ``start_angle`` and ``start_stripe_x`` (h_L is
#: ``height_above_floor``; stripe X = axis X + h_L tan(angle)): (which are given, not 'auto';
#: what follows). :func:`dozervision.laser.plane.LaserGeometry.from_rig` applies them.
LASER_START_RULES: tuple[tuple[str, str], ...] = (
    ("axis_x, start_angle", "start_stripe_x = axis_x + h_L tan(start_angle)"),
    ("axis_x, start_stripe_x", "start_angle = atan((start_stripe_x - axis_x) / h_L)"),
    ("start_angle, start_stripe_x", "axis_x = start_stripe_x - h_L tan(start_angle)"),
    ("start_stripe_x or axis_x alone",
     "start_angle such that the frame schedule's sweep covers [task_space] scanned_length on "
     "the floor (the reference rig's derivation: 46.37 deg); the other from it"),
    ("all three, or start_angle alone, or none", "an error: the geometry needs two of them, "
     "or axis_x or start_stripe_x"),
)

#: The most memory a height-map grid may cost, bytes (about :data:`GRID_BYTES_PER_CELL` per
#: cell while ``reprocess`` grids, bridges and draws it; measured: 125-135)
GRID_MAX_BYTES = 2 * 1024**3
#: Memory per grid cell while ``reprocess`` works on a map, bytes (per-cell sums, counts and
#: frame indices of the merged grid and of a chunk's, the map, the bridges' index arrays)
GRID_BYTES_PER_CELL = 150


def _check_schema() -> None:
    """Check the schema against the dataclasses (a programming error if it fails)."""
    rig_fields = [f.name for f in dataclasses.fields(RigConfig)]
    if rig_fields != [*SCHEMA, "source"]:
        raise RuntimeError(f"RigConfig fields {rig_fields} do not match SCHEMA sections")
    for name, section in SCHEMA.items():
        fields = [f.name for f in dataclasses.fields(section.cls)]
        wanted = [key.field for key in section.keys.values()]
        if fields != wanted:
            raise RuntimeError(f"[{name}]: dataclass fields {fields} != schema fields {wanted}")
        for key_name, key in section.keys.items():
            if key.kind not in DIMENSIONS and key.kind not in PLAIN_KINDS:
                raise RuntimeError(f"[{name}] {key_name}: unknown kind {key.kind!r}")
    for check in CROSS_CHECKS:
        for sec, key in ((check.section, check.key), (check.other_section, check.other_key)):
            if key not in SCHEMA[sec].keys:
                raise RuntimeError(f"cross check names unknown key [{sec}] {key}")


_check_schema()


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def load_rig(path: str | os.PathLike[str] | None = None) -> RigConfig:
    """Load and check a rig file; ``None`` loads the packaged default (:data:`DEFAULT_RIG_PATH`).

    All values are converted to canonical units (mm, deg, s, Hz, mm/s, px). Raises
    :class:`UserError` (one line naming the file and the key) for any problem.
    """
    file = DEFAULT_RIG_PATH if path is None else Path(path)
    source = os.fspath(file)
    try:
        data = file.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{source}: no such rig configuration file") from None
    except IsADirectoryError:
        raise UserError(f"{source}: is a directory, not a rig configuration file") from None
    except OSError as exc:
        raise UserError(f"{source}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    return parse_rig(text, source)


@functools.cache
def default_rig() -> RigConfig:
    """The packaged default configuration (loaded once, then cached)."""
    return load_rig(None)


def parse_rig(text: str, source: str = "<string>") -> RigConfig:
    """Check and convert rig-file ``text``; ``source`` names it in messages and in the result."""
    raw = _parse_toml(text, source)
    for name, value in raw.items():
        if not isinstance(value, dict):
            raise UserError(
                f"{source}: {name}: a top-level key; every key belongs in a [section] "
                f"(known sections: {', '.join(SCHEMA)})"
            )
        if name not in SCHEMA:
            raise UserError(f"{source}: [{name}]: unknown section{_suggest(name, SCHEMA)}")
    values: dict[str, dict[str, Any]] = {}
    sections: dict[str, Any] = {}
    for name, section in SCHEMA.items():
        if name not in raw:
            raise UserError(f"{source}: [{name}]: missing section")
        table = raw[name]
        for key_name in table:
            if key_name not in section.keys:
                raise UserError(
                    f"{source}: [{name}] {key_name}: unknown key"
                    f"{_suggest(key_name, section.keys)}"
                )
        converted: dict[str, Any] = {}
        defaults = _field_defaults(section.cls)
        for key_name, key in section.keys.items():
            where = f"{source}: [{name}] {key_name}"
            if key_name not in table:
                if key.field in defaults:  # a key added later: older rig files leave it out
                    converted[key_name] = defaults[key.field]
                    continue
                raise UserError(f"{where}: missing; expected {_expected(key)}")
            converted[key_name] = _convert(table[key_name], key, where)
        values[name] = converted
        sections[name] = section.cls(
            **{key.field: converted[k] for k, key in section.keys.items()}
        )
    for check in CROSS_CHECKS:
        _cross_check(check, values, source)
    _check_laser_start(sections["laser"], source)
    _check_grid_memory(sections["heightmap"], source)
    return RigConfig(**sections, source=source)


def _field_defaults(cls: type) -> dict[str, Any]:
    """The defaults of ``cls``'s dataclass fields that have one: the keys a rig file may leave
    out (keys added after rig files were written; every other key is required)."""
    return {f.name: f.default for f in dataclasses.fields(cls)
            if f.default is not dataclasses.MISSING}


def _check_laser_start(laser: LaserConfig, source: str) -> None:
    """The rules of :data:`LASER_START_RULES`: two of axis_x, start_angle, start_stripe_x, or
    axis_x or start_stripe_x alone."""
    given = [name for name, v in (("axis_x", laser.axis_x_mm),
                                  ("start_angle", laser.start_angle_deg),
                                  ("start_stripe_x", laser.start_stripe_x_mm)) if v is not None]
    if len(given) == 3:
        raise UserError(f"{source}: [laser] axis_x, start_angle, start_stripe_x: all three "
                        "given, which over-determines the laser (stripe X = axis X + h_L "
                        "tan(angle)); set one of them to 'auto'")
    if given in ([], ["start_angle"]):
        raise UserError(f"{source}: [laser] axis_x, start_stripe_x: both 'auto'; give the "
                        "axis's X or where microstep 0's stripe meets the floor (a tape "
                        "measure's X from the floor board's first inner corner)")


def _check_grid_memory(hm: HeightmapConfig, source: str) -> None:
    """A grid must fit in :data:`GRID_MAX_BYTES` at :data:`GRID_BYTES_PER_CELL`."""
    nx, ny = hm.grid_cells
    need = nx * ny * GRID_BYTES_PER_CELL
    if need <= GRID_MAX_BYTES:
        return
    area = (hm.x_max_mm - hm.x_min_mm) * (hm.y_max_mm - hm.y_min_mm)
    smallest = math.sqrt(area * GRID_BYTES_PER_CELL / GRID_MAX_BYTES)
    raise UserError(
        f"{source}: [heightmap] cell_size: {hm.cell_size_mm:g} mm makes a grid of {nx} x "
        f"{ny} cells over X {hm.x_min_mm:g}..{hm.x_max_mm:g}, Y {hm.y_min_mm:g}..{hm.y_max_mm:g}"
        f" mm, about {_bytes(need)} of memory; at most {_bytes(GRID_MAX_BYTES)} (a cell of at "
        f"least {math.ceil(smallest * 100) / 100:g} mm here)")


def _bytes(n: float) -> str:
    """``n`` bytes in words: '2 GiB', '56 TiB'."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML; a syntax error becomes one line with the file and the line number."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message = str(exc)
        match = re.search(r"\s*\(at line (\d+), column (\d+)\)\s*$", message)
        if match:
            line, detail = match.group(1), f"{message[: match.start()]} (column {match.group(2)})"
        else:
            detail = re.sub(r"\s*\(at end of document\)\s*$", "", message)
            line = str(max(1, text.count("\n") + (0 if text.endswith("\n") else 1)))
            detail += " (at end of file)"
        detail = " ".join(detail.split())
        raise UserError(f"{source}: line {line}: TOML syntax error: {detail}") from None


def _suggest(name: str, known: Any) -> str:
    """' (did you mean 'x'?)' for a close known name, else the list of known names."""
    names = list(known)
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    if close:
        return f" (did you mean '{close[0]}'?)"
    return f" (known: {', '.join(names)})"


def _show(value: Any) -> str:
    """A TOML value as the user wrote it, for messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value) if "'" in value else f"'{value}'"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return str(value)


def _units_of(dim: Dimension) -> str:
    return ", ".join(dim.units)


def _expected(key: Key) -> str:
    """What a key needs, in words: 'a length (nm, um, mm, cm, m)', 'an integer', ..."""
    if key.kind in DIMENSIONS:
        dim = DIMENSIONS[key.kind]
        words = "".join(f"'{c}' or " for c in key.choices)
        return f"{words}{dim.noun} ({_units_of(dim)}), e.g. '1 {dim.canonical}'"
    if key.kind == "int":
        base = "an integer"
        if key.ge is not None and key.le is not None:
            base += f" {key.ge:g}..{key.le:g}"
        if key.choices:
            return " or ".join([*(f"'{c}'" for c in key.choices), base])
        return base
    if key.kind == "float":
        return "a number"
    if key.kind == "bool":
        return "true or false"
    if key.choices:
        return "one of " + ", ".join(f"'{c}'" for c in key.choices)
    return "a string"


def _dimension_of_unit(unit: str) -> Dimension | None:
    for dim in DIMENSIONS.values():
        if unit in dim.units:
            return dim
    return None


def _convert(value: Any, key: Key, where: str) -> Any:
    """Check one raw TOML value against its key; return it in canonical units."""
    if key.kind in DIMENSIONS:
        if isinstance(value, str) and value in key.choices:
            return None  # 'auto': derived from other keys
        result: Any = _convert_quantity(value, DIMENSIONS[key.kind], where,
                                        " or ".join(f"'{c}'" for c in key.choices))
        _check_range(result, key, where, value)
        return result
    if key.kind == "int":
        if isinstance(value, str) and value in key.choices:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise UserError(f"{where}: expected {_expected(key)}, got {_show(value)}")
        _check_range(value, key, where, value)
        return value
    if key.kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise UserError(f"{where}: expected a number, got {_show(value)}")
        if not math.isfinite(value):
            raise UserError(f"{where}: expected a finite number, got {_show(value)}")
        _check_range(float(value), key, where, value)
        return float(value)
    if key.kind == "bool":
        if not isinstance(value, bool):
            raise UserError(f"{where}: expected true or false, got {_show(value)}")
        return value
    # kind "str"
    if not isinstance(value, str):
        raise UserError(f"{where}: expected {_expected(key)}, got {_show(value)}")
    if key.choices and value not in key.choices:
        raise UserError(
            f"{where}: expected {_expected(key)}, got {_show(value)}"
            + (f" (did you mean '{c[0]}'?)"
               if (c := difflib.get_close_matches(value, key.choices, n=1)) else "")
        )
    if not value.strip():
        raise UserError(f"{where}: expected a non-empty string")
    return value


def _convert_quantity(value: Any, dim: Dimension, where: str, alternatives: str = "") -> float:
    """Parse a quantity string of dimension ``dim``; return it in the canonical unit.
    ``alternatives``: the words also accepted (``'auto'``), for the messages."""
    expected = f"expected {dim.noun} ({_units_of(dim)})"
    if alternatives:
        expected = f"expected {alternatives} or {dim.noun} ({_units_of(dim)})"
    what = f"units of {dim.noun}: {_units_of(dim)}"
    if isinstance(value, int | float) and not isinstance(value, bool):
        raise UserError(f"{where}: needs a unit, e.g. '{value} {dim.canonical}' ({what})")
    if not isinstance(value, str):
        raise UserError(f"{where}: {expected}, got {_show(value)}")
    match = _QUANTITY.match(value)
    if match is None:
        raise UserError(f"{where}: {expected} such as '1 {dim.canonical}', got {_show(value)}")
    number, unit = float(match.group("num")), match.group("unit")
    if unit is None:
        raise UserError(
            f"{where}: needs a unit, e.g. '{match.group('num')} {dim.canonical}' ({what})"
        )
    if unit not in dim.units:
        other = _dimension_of_unit(unit)
        if other is not None:
            hint = f" ({other.noun})"
        else:
            close = difflib.get_close_matches(unit, list(dim.units), n=1)
            hint = f" (unknown unit '{unit}'" + (f"; did you mean '{close[0]}'?)" if close
                                                  else ")")
        raise UserError(f"{where}: {expected}, got {_show(value)}{hint}")
    multiplier, divisor = dim.units[unit]
    result = number * multiplier / divisor
    if not math.isfinite(result):
        raise UserError(f"{where}: {expected}, got {_show(value)} (not finite)")
    return result


def _check_range(number: float, key: Key, where: str, raw: Any) -> None:
    """Raise if ``number`` (canonical units) breaks one of the key's bounds."""
    unit = DIMENSIONS[key.kind].canonical if key.kind in DIMENSIONS else ""
    bounds = (("gt", ">", key.gt), ("ge", ">=", key.ge), ("lt", "<", key.lt), ("le", "<=", key.le))
    ok = {
        "gt": lambda b: number > b,
        "ge": lambda b: number >= b,
        "lt": lambda b: number < b,
        "le": lambda b: number <= b,
    }
    if any(b is not None and not ok[name](b) for name, _, b in bounds):
        rule = " and ".join(f"{sym} {_fmt(b, unit)}" for _, sym, b in bounds if b is not None)
        raise UserError(f"{where}: must be {rule}, got {_show(raw)}")


def _fmt(number: float, unit: str) -> str:
    text = f"{number:g}"
    return f"{text} {unit}" if unit else text


def _cross_check(check: CrossCheck, values: dict[str, dict[str, Any]], source: str) -> None:
    a = values[check.section][check.key]
    b = values[check.other_section][check.other_key]
    ok = a < b if check.op == "<" else a <= b
    if not ok:
        key = SCHEMA[check.section].keys[check.key]
        unit = DIMENSIONS[key.kind].canonical if key.kind in DIMENSIONS else ""
        other = f"[{check.other_section}] {check.other_key}"
        raise UserError(
            f"{source}: [{check.section}] {check.key}: must be {check.op} {other} "
            f"({_fmt(b, unit)}), got {_fmt(a, unit)}"
        )


# --------------------------------------------------------------------------------------------
# Documentation
# --------------------------------------------------------------------------------------------


class SchemaRow(NamedTuple):
    """One row of the configuration table: the default is the default file's value as written."""

    section: str
    key: str
    unit: str
    default: str
    meaning: str


def describe_schema() -> list[SchemaRow]:
    """Every key of :data:`SCHEMA` in order, with its canonical unit and the default file's value.

    Meant for the manual's rig-key table, docs/rig-config.md (and for a test that it is up to date).
    """
    defaults = tomllib.loads(DEFAULT_RIG_PATH.read_text(encoding="utf-8"))
    rows: list[SchemaRow] = []
    for name, section in SCHEMA.items():
        for key_name, key in section.keys.items():
            unit = DIMENSIONS[key.kind].canonical if key.kind in DIMENSIONS else key.unit
            raw = defaults.get(name, {}).get(key_name)
            shown = "" if raw is None else (raw if isinstance(raw, str) else _show(raw))
            rows.append(SchemaRow(name, key_name, unit, shown, key.doc))
    return rows


def _type_text(key: Key) -> str:
    """A key's type for the documentation: 'length (mm)', 'int (px)', 'str', ..."""
    if key.kind in DIMENSIONS:
        return f"{key.kind} ({DIMENSIONS[key.kind].canonical})"
    return f"{key.kind} ({key.unit})" if key.unit else key.kind


def _allowed_text(key: Key) -> str:
    """A key's accepted values for the documentation: '> 0 mm', '`rows`, `columns`', ...

    The rules are those :func:`_convert` applies (bounds in the canonical unit, the accepted
    strings, a free string must not be blank).
    """
    unit = DIMENSIONS[key.kind].canonical if key.kind in DIMENSIONS else ""
    bounds = ((">", key.gt), (">=", key.ge), ("<", key.lt), ("<=", key.le))
    rule = " and ".join(f"{sym} {_fmt(b, unit)}" for sym, b in bounds if b is not None)
    choices = ", ".join(f"`{c}`" for c in key.choices)
    if rule and choices:
        return f"{rule}, or {choices}"
    if key.kind in DIMENSIONS and choices:
        return f"any {key.kind}, or {choices}"
    if key.kind == "str" and not choices:
        return "non-empty"
    return rule or choices


def rig_keys_markdown() -> str:
    """The table of every rig key as Markdown, in :data:`SCHEMA` order.

    Columns: section, key, type with its canonical unit, the accepted values (bounds in the
    canonical unit, or the accepted strings), the packaged default as written in the file, and
    the meaning. ``docs/rig-config.md`` carries this table (a test keeps the copy identical).
    """
    keys = [key for section in SCHEMA.values() for key in section.keys.values()]
    lines = [
        "| section | key | type (unit) | accepted | default | meaning |",
        "|---|---|---|---|---|---|",
    ]
    for row, key in zip(describe_schema(), keys, strict=True):
        default = f"`{row.default}`" if row.default else ""
        cells = (f"[{row.section}]", f"`{row.key}`", _type_text(key), _allowed_text(key),
                 default, row.meaning)
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"
