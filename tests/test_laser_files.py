"""Laser calibration files: one reader for the three kinds, one writer, no scipy to read."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dozervision.errors import UserError
from dozervision.laser.laser_files import (
    EXACT_FORMAT,
    EXACT_VERSION,
    ReferenceLaser,
    load_laser,
    load_laser_geometry,
    write_laser_file,
)
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.reference_model import Poly1D, ReferenceModel, save_reference_model

GEOMETRY = LaserGeometry((-1133.0, -250.0, 1080.0), (0.0, 1.0, 0.0), 46.37)


def _reference_model() -> ReferenceModel:
    return ReferenceModel(h_l_mm=1080.0, m_mm_per_px=1.29, d_bref=Poly1D((-120.0, 1500.0)),
                          f=Poly1D((0.01, 0.02)), c_sign=-1, orientation="rows")


def test_every_kind_of_laser_file_is_read(tmp_path: Path) -> None:
    bare = write_laser_file(GEOMETRY.to_json(), tmp_path / "laser.json")
    wrapped = write_laser_file({"format": EXACT_FORMAT, "version": EXACT_VERSION,
                                "model": "exact", "geometry": GEOMETRY.to_json()},
                               tmp_path / "laser.yaml")
    for p in (bare, wrapped):
        assert load_laser(p) == GEOMETRY == load_laser_geometry(p)
    ref = save_reference_model(_reference_model(), tmp_path / "reference.json")
    laser = load_laser(ref)
    assert isinstance(laser, ReferenceLaser) and laser.model == _reference_model()
    assert laser.nominal == LaserGeometry.from_rig()
    with pytest.raises(UserError, match="not an exact-model laser calibration"):
        load_laser_geometry(ref)
    assert ref.read_text().endswith("}\n") and json.loads(ref.read_text())["c_sign"] == -1


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{", "bad JSON"),
        ('{"format": "other"}', "not an exact-model laser calibration (format 'other')"),
        ('{"format": "dozervision-laser-exact", "version": 2}', "version 2 not supported"),
        ('{"format": "dozervision-laser-exact", "version": 1}', "must be a JSON object"),
        ('{"axis_dir": [0, 1, 0]}', "lacks axis_point_mm"),
        ('{"format": "dozervision-reference-model", "version": 1}', "missing key 'h_l_mm'"),
    ],
)
def test_a_bad_laser_file_is_one_line_naming_it(tmp_path: Path, text: str, needle: str) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(UserError) as exc:
        load_laser(bad)
    msg = str(exc.value)
    assert str(bad) in msg and needle in msg and "\n" not in msg, msg
    with pytest.raises(UserError, match="not found"):
        load_laser(tmp_path / "none.yaml")


def test_an_unwritable_laser_file_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("a file")
    with pytest.raises(UserError) as exc:
        write_laser_file({}, tmp_path / "f" / "laser.yaml")
    assert str(tmp_path / "f" / "laser.yaml") in str(exc.value) and "cannot write" in str(
        exc.value)


def test_reading_and_the_laser_commands_load_neither_scipy_nor_opencv(tmp_path: Path) -> None:
    ref = save_reference_model(_reference_model(), tmp_path / "reference.json")
    bare = write_laser_file(GEOMETRY.to_json(), tmp_path / "laser.json")
    code = ("import sys\n"
            "import dozervision.commands.reprocess, dozervision.commands.calibrate_laser\n"
            "import dozervision.laser.calibration_run\n"
            "from dozervision.laser.laser_files import load_laser\n"
            f"load_laser({str(ref)!r}), load_laser({str(bare)!r})\n"
            "print(sorted(m for m in ('scipy', 'cv2', 'tqdm') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
