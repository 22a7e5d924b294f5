"""Tests of dozervision.config: the rig file, its unit conversion and its error messages."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from pathlib import Path

import pytest

from dozervision import config
from dozervision.config import (
    DEFAULT_RIG_PATH,
    SCHEMA,
    RigConfig,
    default_rig,
    describe_schema,
    load_rig,
    parse_rig,
)
from dozervision.errors import UserError

REPO = Path(__file__).resolve().parent.parent
REPO_RIG = REPO / "calib" / "rig.toml"
DEFAULT_TEXT = DEFAULT_RIG_PATH.read_text(encoding="utf-8")


# ---------------------------------------------------------------------------- helpers


def edited(section: str, key: str, value: str | None) -> str:
    """The default file with ``[section] key`` set to the TOML text ``value`` (None: removed)."""
    out: list[str] = []
    current = None
    found = False
    for line in DEFAULT_TEXT.splitlines():
        header = re.match(r"^\[(\w+)\]", line)
        if header:
            current = header.group(1)
        if current == section and re.match(rf"^{key}\s*=", line):
            found = True
            if value is not None:
                out.append(f"{key} = {value}")
            continue
        out.append(line)
    assert found, f"[{section}] {key} not in the default file"
    return "\n".join(out) + "\n"


def added(section: str, line: str) -> str:
    """The default file with ``line`` added at the top of ``[section]``."""
    return DEFAULT_TEXT.replace(f"[{section}]\n", f"[{section}]\n{line}\n", 1)


def write(tmp_path: Path, text: str, name: str = "myrig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def load_text(tmp_path: Path, text: str) -> RigConfig:
    return load_rig(write(tmp_path, text))


def error_of(tmp_path: Path, text: str) -> str:
    """Load ``text`` from a file named myrig.toml; return the UserError message (one line)."""
    with pytest.raises(UserError) as info:
        load_text(tmp_path, text)
    message = str(info.value)
    assert "\n" not in message
    assert "myrig.toml" in message
    return message


# ---------------------------------------------------------------------------- the default


def test_default_values_are_the_reference_rig() -> None:
    rig = default_rig()
    assert rig.task_space.width_mm == 500.0
    assert rig.task_space.scanned_length_mm == 1200.0
    assert (rig.task_space.stone_size_min_mm, rig.task_space.stone_size_max_mm) == (4.0, 10.0)
    assert rig.task_space.pile_height_mm == 20.0

    cam = rig.tracking_camera
    assert (cam.image_width_px, cam.image_height_px) == (640, 480)
    assert isinstance(cam.image_width_px, int)
    assert cam.height_above_floor_mm == 2370.0
    assert cam.focal_length_px == 817.0
    assert cam.frame_rate_hz == 16.0
    assert cam.frame_period_s == pytest.approx(0.0625)
    assert cam.floor_resolution_mm_per_px == pytest.approx(2.90, abs=0.01)  # "about 3 mm/px"
    assert cam.threshold == "auto"
    assert cam.calibration_path == "calib/tracking_camera.yaml"

    tg = rig.targets
    assert (tg.height_mm, tg.height_variation_mm) == (190.0, 30.0)
    assert (tg.large_diameter_mm, tg.small_diameter_mm) == (80.0, 50.0)
    assert tg.centre_to_blade_mm == 177.0
    assert tg.centre_to_blade_tolerance_mm == 15.0

    rb = rig.robot
    assert (rb.blade_width_mm, rb.ridge_width_mm, rb.delta_a_mm) == (200.0, 50.0, 150.0)
    assert (rb.robot_width_mm, rb.epsilon_mm) == (200.0, 5.0)
    assert rb.max_speed_mm_per_s == 92.0
    assert rb.max_accumulation_mm == 55.0

    sc = rig.scan_camera
    assert (sc.image_width_px, sc.image_height_px) == (1024, 768)
    assert sc.calibration_path == "calib/scan_camera.yaml"

    ls = rig.laser
    assert ls.height_above_floor_mm == 1080.0
    assert ls.microsteps_per_rev == 6400
    assert ls.microstep_deg == pytest.approx(0.05625)
    assert (ls.frames, ls.coarse_frames) == (275, 60)
    assert (ls.coarse_step_microsteps, ls.fine_step_microsteps) == (2, 1)
    assert ls.threshold_fraction == pytest.approx(0.15)
    assert ls.max_beam_width_px == 5.0
    assert ls.stripe_orientation == "auto"
    assert ls.wavelength_mm == pytest.approx(635e-6)
    assert ls.wavelength_nm == pytest.approx(635.0)
    assert ls.triangulation == "ray_plane"
    assert (ls.axis_x_mm, ls.start_angle_deg, ls.start_stripe_x_mm) == (None, None, 0.0)

    hm = rig.heightmap
    assert hm.cell_size_mm == 2.0
    assert (hm.x_min_mm, hm.x_max_mm, hm.y_min_mm, hm.y_max_mm) == (0.0, 1200.0, -500.0, 0.0)
    assert hm.grid_cells == (600, 250)
    assert (rig.serial.port, rig.serial.baud) == ("/dev/ttyUSB0", 115200)
    assert rig.serial.ack_timeout_s == 1.0
    assert rig.serial.pc1_lost_s == 0.6
    assert Path(rig.source) == DEFAULT_RIG_PATH


def test_default_laser_geometry_sweeps_the_scanned_length() -> None:
    """The reference rig's file gives microstep 0's stripe at X = 0 and nothing else: the angle
    is the one whose 334-microstep sweep covers scanned_length (1200 mm) of floor."""
    from dozervision.laser.plane import LaserGeometry

    rig = default_rig()
    ls = rig.laser
    geom = LaserGeometry.from_rig(rig)
    start = math.radians(geom.angle0_deg)
    end = math.radians(geom.angle0_deg + ls.frame_microsteps()[-1] * ls.microstep_deg)
    covered = ls.height_above_floor_mm * (math.tan(end) - math.tan(start))
    assert covered == pytest.approx(rig.task_space.scanned_length_mm, abs=1e-6)
    assert float(geom.floor_x(0.0, -250.0)) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    ("keys", "needle"),
    [
        ({"axis_x": '"-1100 mm"', "start_angle": '"46 deg"'}, "all three given"),
        ({"start_stripe_x": '"auto"'}, "both 'auto'"),
        ({"start_stripe_x": '"auto"', "start_angle": '"46 deg"'}, "both 'auto'"),
        ({"axis_x": '"far"'}, "expected 'auto' or a length"),
        ({"start_angle": '"46 mm"'}, "expected 'auto' or an angle"),
    ],
)
def test_laser_position_rules(tmp_path: Path, keys: dict, needle: str) -> None:
    text = DEFAULT_TEXT
    for key, value in keys.items():
        text = re.sub(rf'(?m)^{key} = "[^"]*"', f"{key} = {value}", text)
    message = error_of(tmp_path, text)
    assert "[laser]" in message and needle in message, message


def test_auto_and_a_length_are_accepted_for_the_laser_position(tmp_path: Path) -> None:
    text = re.sub(r'(?m)^axis_x = "auto"', 'axis_x = "-1.1 m"', DEFAULT_TEXT)
    text = re.sub(r'(?m)^start_stripe_x = "0 mm"', 'start_stripe_x = "auto"', text)
    ls = load_text(tmp_path, text).laser
    assert (ls.axis_x_mm, ls.start_angle_deg, ls.start_stripe_x_mm) == (-1100.0, None, None)


@pytest.mark.parametrize("cell", ['"0.001 mm"', '"50 um"', '"1 nm"'])
def test_a_grid_too_big_for_memory_is_one_line(tmp_path: Path, cell: str) -> None:
    message = error_of(tmp_path, edited("heightmap", "cell_size", cell))
    assert "[heightmap] cell_size:" in message and "of memory; at most 2 GiB" in message
    assert "a cell of at least 0.21 mm here" in message, message


def test_the_grid_bound_scales_with_the_extent(tmp_path: Path) -> None:
    """0.25 mm cells fit over the reference task space; over four times the area they do not."""
    rig = load_text(tmp_path, edited("heightmap", "cell_size", '"0.25 mm"'))
    nx, ny = rig.heightmap.grid_cells
    assert (nx, ny) == (4800, 2000)
    assert nx * ny * config.GRID_BYTES_PER_CELL <= config.GRID_MAX_BYTES
    text = edited("heightmap", "cell_size", '"0.25 mm"').replace('x_max = "1200 mm"',
                                                                 'x_max = "4800 mm"')
    assert "19200 x 2000 cells" in error_of(tmp_path, text)


def test_the_grid_origin_and_extent_are_read(tmp_path: Path) -> None:
    text = DEFAULT_TEXT.replace('x_min = "0 mm"', 'x_min = "-100 mm"').replace(
        'y_max = "0 mm"', 'y_max = "5 cm"')
    hm = load_text(tmp_path, text).heightmap
    assert (hm.x_min_mm, hm.y_max_mm, hm.grid_cells) == (-100.0, 50.0, (650, 275))


def test_frame_schedule() -> None:
    ls = default_rig().laser
    positions = ls.frame_microsteps()
    assert len(positions) == 275
    assert positions[:3] == (0, 2, 4)
    assert positions[60] == 120  # 60 coarse steps of 2
    assert positions[-1] == 120 + 214
    assert ls.step_after_frame(59) == 2
    assert ls.step_after_frame(60) == 1
    with pytest.raises(IndexError):
        ls.step_after_frame(275)


def test_default_rig_is_cached_and_frozen() -> None:
    assert default_rig() is default_rig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        default_rig().targets.height_mm = 1.0  # type: ignore[misc]


def test_load_none_and_repo_file_give_the_default() -> None:
    from_repo = load_rig(REPO_RIG)
    assert dataclasses.replace(from_repo, source="x") == dataclasses.replace(
        load_rig(None), source="x"
    )
    assert from_repo.source == str(REPO_RIG)


def test_the_two_rig_files_are_byte_identical() -> None:
    assert REPO_RIG.read_bytes() == DEFAULT_RIG_PATH.read_bytes()


# ---------------------------------------------------------------------------- conversion


@pytest.mark.parametrize(
    ("section", "key", "value", "field", "expected"),
    [
        ("targets", "height", '"0.19 m"', "height_mm", 190.0),
        ("targets", "height", '"19 cm"', "height_mm", 190.0),
        ("targets", "height", '"190mm"', "height_mm", 190.0),
        ("targets", "height", '"1.9e2 mm"', "height_mm", 190.0),
        ("laser", "wavelength", '"0.635 um"', "wavelength_mm", 635e-6),
        ("laser", "start_angle", '"1 rad"', "start_angle_deg", 180.0 / math.pi),
        ("tracking_camera", "frame_rate", '"0.016 kHz"', "frame_rate_hz", 16.0),
        ("serial", "ack_timeout", '"250 ms"', "ack_timeout_s", 0.25),
        ("serial", "ack_timeout", '"1500 us"', "ack_timeout_s", 0.0015),
        ("serial", "pc1_lost_after", '"450 ms"', "pc1_lost_s", 0.45),
        ("heightmap", "y_min", '"-0.6 m"', "y_min_mm", -600.0),
        ("robot", "max_speed", '"0.092 m/s"', "max_speed_mm_per_s", 92.0),
        ("robot", "max_speed", '"9.2 cm/s"', "max_speed_mm_per_s", 92.0),
        ("laser", "max_beam_width", '"4.5 px"', "max_beam_width_px", 4.5),
        ("tracking_camera", "threshold", "128", "threshold", 128),
        ("laser", "threshold_fraction", "0.25", "threshold_fraction", 0.25),
    ],
)
def test_units_are_converted(
    tmp_path: Path, section: str, key: str, value: str, field: str, expected: float
) -> None:
    rig = load_text(tmp_path, edited(section, key, value))
    assert getattr(getattr(rig, section), field) == pytest.approx(expected)


def test_one_radian_in_degrees(tmp_path: Path) -> None:
    rig = load_text(tmp_path, edited("laser", "start_angle", '"1 rad"'))
    assert rig.laser.start_angle_deg == pytest.approx(57.2958, abs=1e-4)


def test_integer_fraction_and_fixed_threshold(tmp_path: Path) -> None:
    text = edited("laser", "threshold_fraction", "0.5")
    text = text.replace('threshold = "auto"', "threshold = 0")
    rig = load_text(tmp_path, text)
    assert rig.laser.threshold_fraction == 0.5
    assert rig.tracking_camera.threshold == 0
    assert isinstance(rig.tracking_camera.threshold, int)


def test_parse_rig_names_its_source() -> None:
    rig = parse_rig(DEFAULT_TEXT, "inline.toml")
    assert rig.source == "inline.toml"
    assert rig.targets.height_mm == 190.0


# ---------------------------------------------------------------------------- errors


def test_wrong_dimension(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("targets", "height", '"190 deg"'))
    assert "[targets] height" in message
    assert "expected a length" in message and "mm, cm, m" in message
    assert "'190 deg'" in message


def test_number_without_unit(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("targets", "height", "190"))
    assert "[targets] height" in message
    assert "needs a unit, e.g. '190 mm'" in message


def test_string_without_unit(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("tracking_camera", "frame_rate", '"16"'))
    assert "[tracking_camera] frame_rate" in message
    assert "needs a unit, e.g. '16 Hz'" in message


def test_unknown_unit(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("targets", "height", '"190 mmm"'))
    assert "[targets] height" in message
    assert "unknown unit 'mmm'" in message


def test_unparsable_quantity(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("heightmap", "cell_size", '"two mm"'))
    assert "[heightmap] cell_size" in message
    assert "'two mm'" in message


def test_unknown_section_suggests(tmp_path: Path) -> None:
    message = error_of(tmp_path, DEFAULT_TEXT.replace("[targets]", "[target]"))
    assert "[target]" in message
    assert "unknown section" in message
    assert "did you mean 'targets'" in message


def test_unknown_key_suggests(tmp_path: Path) -> None:
    message = error_of(tmp_path, added("targets", 'hieght = "190 mm"'))
    assert "[targets] hieght: unknown key" in message
    assert "did you mean 'height'" in message


def test_unknown_key_far_from_any_lists_known_keys(tmp_path: Path) -> None:
    message = error_of(tmp_path, added("heightmap", "colour = 3"))
    assert "[heightmap] colour: unknown key" in message
    assert "cell_size" in message


def test_a_rig_file_from_before_the_target_polarity_keys_still_loads(tmp_path: Path) -> None:
    """Keys added later ([targets] polarity, level_contrast, level_relative) have defaults: a
    rig file written before them loads with those, and a wrong value is still an error."""
    text = DEFAULT_TEXT
    for key in ("polarity", "level_contrast", "level_relative"):
        assert re.search(rf"(?m)^{key}\s*=", text), key
        text = _without(text, key)
    rig = load_text(tmp_path, text)
    assert (rig.targets.polarity, rig.targets.level_contrast, rig.targets.level_relative) == (
        "bright", 40.0, 0.4)
    assert "[targets] polarity" in error_of(tmp_path, edited("targets", "polarity", '"grey"'))


def test_a_rig_file_from_before_the_live_scan_keys_still_loads(tmp_path: Path) -> None:
    """[laser] approach_microsteps and [serial] step_retries came with the live scan: a rig
    file without them loads with the defaults the scan had as options; bounds still hold."""
    text = DEFAULT_TEXT
    for key in ("approach_microsteps", "step_retries"):
        assert re.search(rf"(?m)^{key}\s*=", text), key
        text = _without(text, key)
    rig = load_text(tmp_path, text)
    assert (rig.laser.approach_microsteps, rig.serial.step_retries) == (4, 5)
    assert "[serial] step_retries" in error_of(tmp_path, edited("serial", "step_retries", "-1"))
    assert "[laser] approach_microsteps" in error_of(
        tmp_path, edited("laser", "approach_microsteps", "2.5"))


def _without(text: str, key: str) -> str:
    return "\n".join(line for line in text.splitlines()
                     if not re.match(rf"^{key}\s*=", line)) + "\n"


def test_missing_key_names_it_and_what_it_needs(tmp_path: Path) -> None:
    message = error_of(tmp_path, edited("laser", "frames", None))
    assert "[laser] frames: missing" in message
    assert "integer" in message


def test_missing_section(tmp_path: Path) -> None:
    text = DEFAULT_TEXT.split("[serial]")[0]
    message = error_of(tmp_path, text)
    assert "[serial]: missing section" in message


def test_top_level_key(tmp_path: Path) -> None:
    message = error_of(tmp_path, "version = 1\n" + DEFAULT_TEXT)
    assert "version" in message and "[section]" in message


@pytest.mark.parametrize(
    ("section", "key", "value", "needle"),
    [
        ("laser", "microsteps_per_rev", "6400.5", "expected an integer, got 6400.5"),
        ("laser", "frames", "true", "expected an integer, got true"),
        ("laser", "frames", '"275"', "expected an integer, got '275'"),
        ("serial", "baud", "115200.0", "expected an integer"),
        ("serial", "port", "0", "expected a string, got 0"),
        ("laser", "threshold_fraction", '"15 %"', "expected a number, got '15 %'"),
        ("laser", "threshold_fraction", "nan", "finite"),
        ("targets", "height", "true", "expected a length"),
        ("tracking_camera", "threshold", '"fixed"', "expected 'auto' or an integer 0..255"),
        ("laser", "stripe_orientation", '"column"', "did you mean 'columns'"),
        ("laser", "triangulation", '"exact"', "'ray_plane', 'reference'"),
        ("targets", "height", '["190 mm"]', "got an array"),
    ],
)
def test_wrong_type(
    tmp_path: Path, section: str, key: str, value: str, needle: str
) -> None:
    message = error_of(tmp_path, edited(section, key, value))
    assert f"[{section}] {key}:" in message
    assert needle in message


@pytest.mark.parametrize(
    ("section", "key", "value", "needle"),
    [
        ("robot", "blade_width", '"-200 mm"', "must be > 0 mm, got '-200 mm'"),
        ("heightmap", "cell_size", '"0 m"', "must be > 0 mm"),
        ("laser", "threshold_fraction", "1.5", "must be > 0 and < 1, got 1.5"),
        ("laser", "threshold_fraction", "-0.1", "must be > 0 and < 1"),
        ("tracking_camera", "threshold", "256", "must be >= 0 and <= 255, got 256"),
        ("tracking_camera", "image_width", "0", "must be >= 1"),
        ("laser", "start_angle", '"2 rad"', "must be > -90 deg and < 90 deg"),
        ("targets", "height_variation", '"-1 mm"', "must be >= 0 mm"),
        ("laser", "frames", "-3", "must be >= 1"),
    ],
)
def test_out_of_range(tmp_path: Path, section: str, key: str, value: str, needle: str) -> None:
    message = error_of(tmp_path, edited(section, key, value))
    assert f"[{section}] {key}:" in message
    assert needle in message


@pytest.mark.parametrize(
    ("section", "key", "value", "needle"),
    [
        ("laser", "coarse_frames", "300", "must be <= [laser] frames (275), got 300"),
        ("targets", "small_diameter", '"90 mm"', "must be < [targets] large_diameter (80 mm)"),
        ("targets", "small_diameter", '"8 cm"', "got 80 mm"),
        ("task_space", "stone_size_min", '"12 mm"', "<= [task_space] stone_size_max (10 mm)"),
        ("targets", "centre_to_blade_tolerance", '"200 mm"', "< [targets] centre_to_blade"),
        ("targets", "height", '"3 m"', "< [tracking_camera] height_above_floor (2370 mm)"),
        ("heightmap", "x_min", '"1.3 m"', "must be < [heightmap] x_max (1200 mm), got 1300 mm"),
        ("heightmap", "y_min", '"0 mm"', "must be < [heightmap] y_max (0 mm)"),
    ],
)
def test_cross_field_checks(
    tmp_path: Path, section: str, key: str, value: str, needle: str
) -> None:
    message = error_of(tmp_path, edited(section, key, value))
    assert f"[{section}] {key}:" in message
    assert needle in message


def test_toml_syntax_error_gives_the_line(tmp_path: Path) -> None:
    text = edited("targets", "large_diameter", '"80 mm')  # unterminated string
    line = text.splitlines().index('large_diameter = "80 mm') + 1
    message = error_of(tmp_path, text)
    assert f"line {line}:" in message
    assert "TOML syntax error" in message


def test_toml_syntax_error_at_end_of_file(tmp_path: Path) -> None:
    text = DEFAULT_TEXT + "extra ="
    message = error_of(tmp_path, text)
    assert f"line {len(text.splitlines())}:" in message


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(UserError) as info:
        load_rig(path)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message and "no such" in message


def test_directory_and_non_utf8(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="is a directory"):
        load_rig(tmp_path)
    bad = tmp_path / "latin.toml"
    bad.write_bytes(b"[task_space]\nwidth = \"500 \xb5m\"\n")
    with pytest.raises(UserError, match=r"latin\.toml: not UTF-8"):
        load_rig(bad)


def test_relative_path_is_named_as_given(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "calib").mkdir()
    write(tmp_path / "calib", edited("targets", "height", '"190 deg"'), "rig.toml")
    with pytest.raises(UserError) as info:
        load_rig("calib/rig.toml")
    assert str(info.value).startswith("calib/rig.toml: [targets] height: expected a length")


# ---------------------------------------------------------------------------- schema


def test_describe_schema_covers_every_key_of_the_default_file() -> None:
    rows = describe_schema()
    default = tomllib.loads(DEFAULT_TEXT)
    in_file = {(section, key) for section, table in default.items() for key in table}
    described = {(row.section, row.key) for row in rows}
    assert described == in_file
    assert len(rows) == len(described)  # no duplicates
    by_key = {(row.section, row.key): row for row in rows}
    assert by_key["targets", "height"][2:4] == ("mm", "190 mm")
    assert by_key["laser", "start_angle"].unit == "deg"
    assert by_key["serial", "baud"].default == "115200"
    assert by_key["robot", "max_speed"].unit == "mm/s"
    assert all(row.meaning for row in rows)


def test_schema_matches_the_dataclasses() -> None:
    assert [f.name for f in dataclasses.fields(RigConfig)] == [*SCHEMA, "source"]
    for section in SCHEMA.values():
        fields = [f.name for f in dataclasses.fields(section.cls)]
        assert fields == [key.field for key in section.keys.values()]
        for key in section.keys.values():
            if key.kind in config.DIMENSIONS:
                # a dimensional field carries its canonical unit in its name
                unit = config.DIMENSIONS[key.kind].canonical
                suffix = {"mm/s": "_mm_per_s", "mm/px": "_mm_per_px"}.get(unit, "_" + unit)
                assert key.field.endswith(suffix.lower()), key.field


# ---------------------------------------------------------------------------- documentation


def _rig_key_rows() -> dict[tuple[str, str], list[str]]:
    lines = config.rig_keys_markdown().splitlines()
    assert lines[0] == "| section | key | type (unit) | accepted | default | meaning |"
    assert lines[1] == "|---|---|---|---|---|---|"
    rows = [[cell.strip() for cell in line.strip().strip("|").split(" | ")] for line in lines[2:]]
    assert all(len(row) == 6 for row in rows)
    return {(row[0].strip("[]"), row[1].strip("`")): row for row in rows}


def test_rig_keys_markdown_has_every_key_with_type_bounds_and_default() -> None:
    rows = _rig_key_rows()
    assert list(rows) == [(row.section, row.key) for row in describe_schema()]
    assert rows["targets", "height"][2:5] == ["length (mm)", "> 0 mm", "`190 mm`"]
    assert rows["tracking_camera", "threshold"][2:5] == [
        "int", ">= 0 and <= 255, or `auto`", "`auto`"]
    assert rows["laser", "start_angle"][2:4] == ["angle (deg)",
                                                 "> -90 deg and < 90 deg, or `auto`"]
    assert rows["laser", "axis_x"][2:5] == ["length (mm)", "any length, or `auto`", "`auto`"]
    assert rows["laser", "wavelength"][4] == "`635 nm`"
    assert rows["laser", "stripe_orientation"][3] == "`columns`, `rows`, `auto`"
    assert rows["serial", "baud"][2:5] == ["int (bit/s)", ">= 1", "`115200`"]
    assert rows["serial", "port"][3] == "non-empty"
    assert rows["robot", "max_speed"][5] == "Largest robot speed."


def _outside(op: str, bound: float, kind: str) -> str:
    """TOML text of a value just outside the rule ``op bound`` for a key of ``kind``."""
    step = 1.0 if kind == "int" else 0.5
    value = {">=": bound - step, "<=": bound + step}.get(op, bound)  # '>' and '<': the bound
    if kind in config.DIMENSIONS:
        return f'"{value:g} {config.DIMENSIONS[kind].canonical}"'
    return str(int(value)) if kind == "int" else repr(float(value))


def test_rig_keys_markdown_bounds_are_the_ones_loading_enforces() -> None:
    checked = 0
    for (section, key_name), row in _rig_key_rows().items():
        key = SCHEMA[section].keys[key_name]
        for op, number in re.findall(r"(>=|<=|>|<) (-?\d+(?:\.\d+)?)", row[3]):
            text = edited(section, key_name, _outside(op, float(number), key.kind))
            with pytest.raises(UserError, match=re.escape(f"[{section}] {key_name}: must be")):
                parse_rig(text, "rig.toml")
            checked += 1
    assert checked >= 40
