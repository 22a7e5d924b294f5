"""Scan directories: manifest writing and reading, and every kind of bad input."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dozervision.config import default_rig
from dozervision.errors import UserError
from dozervision.laser.scandir import (
    Scan,
    ScanFrame,
    frame_name,
    load_grey,
    new_scan_id,
    read_scan,
    rig_metadata,
    scan_id_from_text,
    write_manifest,
)

SIZE = (32, 24)


def _img(value: int = 10) -> np.ndarray:
    return np.full((SIZE[1], SIZE[0]), value, np.uint8)


def make_scan(d: Path, n: int = 4, *, start: int = 100, laser_off: bool = True) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    if laser_off:
        cv2.imwrite(str(d / "laser_off.png"), _img(5))
    rows = []
    for i in range(n):
        cv2.imwrite(str(d / frame_name(i)), _img(20 + i))
        rows.append({"file": frame_name(i), "microstep": start + 2 * i, "t_s": 0.2 + 0.1 * i})
    write_manifest(d, rows, scan_id=7, start_time="2024-05-01T10:00:00+00:00",
                   camera="../calib/scan_camera.yaml", rig=rig_metadata(default_rig()),
                   image_size=SIZE, laser_off="laser_off.png" if laser_off else None)
    return d


def _edit(d: Path, fn) -> None:
    doc = json.loads((d / "manifest.json").read_text())
    fn(doc)
    (d / "manifest.json").write_text(json.dumps(doc))


def test_round_trip(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    scan = read_scan(d)
    assert isinstance(scan, Scan)
    assert scan.scan_id == 7 and scan.version == 2 and scan.complete
    assert scan.start_time == "2024-05-01T10:00:00+00:00"
    assert [f.file for f in scan.frames] == [frame_name(i) for i in range(4)]
    np.testing.assert_array_equal(scan.microsteps, [100, 102, 104, 106])
    np.testing.assert_allclose(scan.times_s, [0.2, 0.3, 0.4, 0.5])
    assert scan.laser_off == d / "laser_off.png" and scan.laser_off_t_s == 0.0
    assert scan.camera_file == "../calib/scan_camera.yaml"
    assert scan.camera_path == d / "../calib/scan_camera.yaml"
    assert scan.rig["laser"]["height_above_floor_mm"] == 1080.0
    assert scan.image_size == SIZE
    assert scan.missing == () and scan.extra == () and scan.problems() == ""
    assert scan.load_frame(2)[0, 0] == 22
    assert scan.load_frame(scan.frames[3])[0, 0] == 23
    assert scan.load_laser_off()[0, 0] == 5
    assert (d / "manifest.json").stat().st_mode & 0o044  # readable by others


def test_write_manifest_from_frames_and_defaults(tmp_path: Path) -> None:
    tmp_path.mkdir(exist_ok=True)
    frames = [ScanFrame(0, "frame_0000.png", tmp_path / "frame_0000.png", 7, 0.5)]
    start = dt.datetime(2024, 5, 1, 10, 0, tzinfo=dt.UTC)
    path = write_manifest(tmp_path, frames, start_time=start, complete=False, laser_off=None,
                          extra={"source": "test"})
    doc = json.loads(path.read_text())
    assert doc["format"] == "dozervision-scan" and doc["version"] == 2
    assert doc["complete"] is False and doc["laser_off"] is None and doc["camera"] is None
    assert doc["start_time"].startswith("2024-05-01T10:00:00")
    assert doc["frames"] == [{"file": "frame_0000.png", "microstep": 7, "t_s": 0.5}]
    assert doc["source"] == "test" and doc["scan_id"] == new_scan_id(start)
    with pytest.raises(ValueError, match="clash"):
        write_manifest(tmp_path, frames, extra={"frames": []})
    with pytest.raises(ValueError, match="aware"):
        write_manifest(tmp_path, frames, start_time=dt.datetime(2024, 5, 1))
    for bad in (70000, -1, "s1", True, 2.0):
        with pytest.raises(ValueError, match="scan_id must be an integer in 0..65535"):
            write_manifest(tmp_path, frames, scan_id=bad)
    assert not list(tmp_path.glob(".manifest-*"))  # no temporary files left behind


def test_new_scan_id_is_the_start_second_modulo_65536() -> None:
    start = dt.datetime(2024, 5, 1, 10, 0, tzinfo=dt.UTC)
    assert new_scan_id(start) == int(start.timestamp()) % 65536 == 4768
    assert new_scan_id(start + dt.timedelta(seconds=1.7)) == 4769
    assert new_scan_id(start + dt.timedelta(seconds=65536)) == 4768  # wraps after 18.2 h
    assert new_scan_id(start.astimezone(dt.timezone(dt.timedelta(hours=2)))) == 4768
    assert 0 <= new_scan_id() <= 65535
    with pytest.raises(ValueError, match="aware"):
        new_scan_id(dt.datetime(2024, 5, 1))


def test_version_1_manifests_with_a_string_id_are_read(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    _edit(d, lambda m: m.update(version=1, scan_id="20240501T101500Z-3f2a"))
    scan = read_scan(d)
    assert scan.version == 1 and scan.scan_id == scan_id_from_text("20240501T101500Z-3f2a")
    assert scan.manifest["scan_id"] == "20240501T101500Z-3f2a" and len(scan.frames) == 4
    assert 0 <= scan.scan_id <= 65535 and scan.scan_id != scan_id_from_text("synth-pile")
    _edit(d, lambda m: m.update(scan_id="1234"))
    assert read_scan(d).scan_id == 1234 == scan_id_from_text("1234")
    assert scan_id_from_text("70000") == scan_id_from_text("70000") != 70000
    _edit(d, lambda m: m.update(scan_id=7))
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, "manifest.json", "'scan_id' must be a non-empty string (format version 1)")


def test_missing_and_extra_frames_are_listed_not_fatal(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan", n=5)
    (d / frame_name(1)).unlink()
    (d / frame_name(3)).unlink()
    cv2.imwrite(str(d / "frame_0099.png"), _img())
    cv2.imwrite(str(d / "preview.png"), _img())  # not a frame name: not reported
    scan = read_scan(d)
    assert [f.file for f in scan.frames] == [frame_name(i) for i in (0, 2, 4)]
    assert [f.file for f in scan.missing] == [frame_name(1), frame_name(3)]
    assert [f.microstep for f in scan.missing] == [102, 106]
    assert scan.extra == (d / "frame_0099.png",)
    line = scan.problems()
    assert "\n" not in line and str(d) in line
    assert "2 listed frame(s) missing: frame_0001.png, frame_0003.png" in line
    assert "1 frame file(s) not in the manifest (ignored): frame_0099.png" in line


def _one_line(exc: pytest.ExceptionInfo, *needles: str) -> None:
    msg = str(exc.value)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, (n, msg)


def test_no_manifest(tmp_path: Path) -> None:
    with pytest.raises(UserError) as exc:
        read_scan(tmp_path)
    _one_line(exc, str(tmp_path / "manifest.json"), "no manifest")
    with pytest.raises(UserError) as exc:
        read_scan(tmp_path / "nope")
    _one_line(exc, "nope", "no such scan directory")


def test_malformed_json(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    (d / "manifest.json").write_text('{"version": 1, "frames": [')
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, "manifest.json", "malformed JSON", "line 1")
    (d / "manifest.json").write_text("[1, 2]")
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, "manifest.json", "JSON object")


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        (lambda m: m.pop("frames"), ("missing key(s): frames",)),
        (lambda m: (m.pop("scan_id"), m.pop("complete")), ("missing key(s): scan_id, complete",)),
        (lambda m: m["frames"][1].pop("microstep"), ("frames[1]", "missing key(s): microstep")),
        (lambda m: m["frames"][2].update(microstep="104"), ("frames[2]", "integer")),
        (lambda m: m["frames"][0].update(t_s="later"), ("frames[0]", "t_s", "finite number")),
        (lambda m: m["frames"][0].update(file="../x.png"), ("frames[0]", "plain file name")),
        (lambda m: m["frames"][1].update(file="frame_0000.png"), ("listed twice",)),
        (lambda m: m.update(version=3), ("version 3 is newer",)),
        (lambda m: m.update(scan_id="s1"), ("'scan_id' must be an integer in 0..65535",)),
        (lambda m: m.update(scan_id=65536), ("scan_id", "65536", "the id PC1 sees")),
        (lambda m: m.update(scan_id=True), ("'scan_id' must be an integer", "got True")),
        (lambda m: m.update(version="1"), ("'version' must be a positive integer",)),
        (lambda m: m.update(complete="yes"), ("'complete' must be true or false",)),
        (lambda m: m.update(start_time="yesterday"), ("ISO 8601",)),
        (lambda m: m.update(format="other"), ("format 'other'",)),
        (lambda m: m.update(image_size=[32]), ("image_size",)),
        (lambda m: m.update(frames={}), ("'frames' must be a list",)),
    ],
)
def test_bad_manifest_keys(tmp_path: Path, edit, needles) -> None:
    d = make_scan(tmp_path / "scan")
    _edit(d, edit)
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, "manifest.json", *needles)


def test_a_manifest_without_capture_times_is_read(tmp_path: Path) -> None:
    """A recording without times: no ``t_s`` anywhere (or null) is accepted; times are NaN."""
    d = make_scan(tmp_path / "scan")

    def drop_times(m: dict) -> None:
        for row in m["frames"]:
            row.pop("t_s")
        m["frames"][1]["t_s"] = None
        m["laser_off"].pop("t_s")

    _edit(d, drop_times)
    scan = read_scan(d)
    assert len(scan.frames) == 4 and np.all(np.isnan(scan.times_s))
    assert scan.laser_off_t_s is None
    write_manifest(tmp_path / "scan", scan.frames, scan_id=1, start_time=scan.start_time)
    doc = json.loads((d / "manifest.json").read_text())
    assert all("t_s" not in row for row in doc["frames"])
    assert np.all(np.isnan(read_scan(d).times_s))


def test_non_increasing_microsteps(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    _edit(d, lambda m: m["frames"][2].update(microstep=102))
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, "manifest.json", "frames[2]", "microstep 102 does not increase",
              "previous frame at 102")
    _edit(d, lambda m: m["frames"][2].update(microstep=50))
    with pytest.raises(UserError, match="does not increase"):
        read_scan(d)


def test_missing_laser_off(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    (d / "laser_off.png").unlink()
    with pytest.raises(UserError) as exc:
        read_scan(d)
    _one_line(exc, str(d / "laser_off.png"), "laser-off image not found", "--no-laser-off")
    scan = read_scan(d, allow_no_laser_off=True)
    assert scan.laser_off is None and scan.load_laser_off() is None
    assert len(scan.frames) == 4
    d2 = make_scan(tmp_path / "scan2", laser_off=False)
    with pytest.raises(UserError) as exc:
        read_scan(d2)
    _one_line(exc, "manifest.json", "no laser-off image")
    assert read_scan(d2, allow_no_laser_off=True).laser_off is None


def test_load_grey_errors(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    scan = read_scan(d)
    # corrupt: a truncated PNG
    data = (d / frame_name(1)).read_bytes()
    (d / frame_name(1)).write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError) as exc:
        scan.load_frame(1)
    _one_line(exc, frame_name(1), "corrupt")
    (d / frame_name(2)).write_text("not a png")
    with pytest.raises(UserError) as exc:
        scan.load_frame(2)
    _one_line(exc, frame_name(2), "cannot read image")
    # wrong size
    cv2.imwrite(str(d / frame_name(3)), np.zeros((10, 12), np.uint8))
    with pytest.raises(UserError) as exc:
        scan.load_frame(3)
    _one_line(exc, frame_name(3), "12x10 px, expected 32x24 px")
    with pytest.raises(UserError) as exc:
        load_grey(d / "absent.png", SIZE)
    _one_line(exc, "absent.png", "not found")
    # 16-bit
    cv2.imwrite(str(d / "deep.png"), np.zeros((4, 4), np.uint16))
    with pytest.raises(UserError, match="uint16 image"):
        load_grey(d / "deep.png")
    # colour becomes grey; no size check without an expected size
    cv2.imwrite(str(d / "colour.png"), np.full((5, 6, 3), 100, np.uint8))
    img = load_grey(d / "colour.png")
    assert img.shape == (5, 6) and img.dtype == np.uint8 and img[0, 0] == 100


def test_laser_off_listed_as_a_frame_is_an_error(tmp_path: Path) -> None:
    d = make_scan(tmp_path / "scan")
    _edit(d, lambda m: m["frames"][0].update(file="laser_off.png"))
    with pytest.raises(UserError, match="also listed as a frame"):
        read_scan(d)
