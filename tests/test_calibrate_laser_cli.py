"""``dozervision calibrate-laser`` as a user runs it: real subprocesses on reduced synthetic scans.

The exact model from a bare-floor scan must recover the true laser planes; the reference model
from the four-beam scan must reach ~0.1 mm on the known heights; every failure is one line.
The engine (:mod:`dozervision.laser.calibration_run`) is also run in this process.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil

import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli

from dozervision.errors import UserError
from dozervision.laser.calibration import LevelStats
from dozervision.laser.calibration_run import (
    LaserCalibrationRequest,
    calibrate_from_scans,
    check_request,
    mae_problems,
)
from dozervision.laser.laser_files import load_laser_geometry
from dozervision.laser.plane import LaserGeometry
from dozervision.laser.reference_model import load_reference_model

BEAMS = ("6.35", "12.7", "19.05", "25.4")


def _heights(*hs: str) -> list[str]:
    return [a for h in hs for a in ("--known-height", h)]


@pytest.fixture(scope="module")
def floor_scan():
    from dozervision.synth.scan import scan_set

    return scan_set("floor", frames=60)


@pytest.fixture(scope="module")
def beams_scan():
    from dozervision.synth.scan import scan_set

    return scan_set("beams", frames=40)


def _plane_errors(fitted: LaserGeometry, truth: LaserGeometry, microsteps) -> tuple[float, float]:
    """Largest plane-normal angle (deg) and floor-line offset along X (mm) over the sweep."""
    ms = np.asarray(microsteps, dtype=np.float64)
    n1, _ = fitted.plane(ms)
    n0, _ = truth.plane(ms)
    ang = np.degrees(np.arccos(np.clip(np.sum(n1 * n0, axis=-1), -1.0, 1.0)))
    y = np.linspace(-500.0, 0.0, 11)
    dx = fitted.floor_x(ms[:, None], y[None, :]) - truth.floor_x(ms[:, None], y[None, :])
    return float(ang.max()), float(np.abs(dx).max())


def _truth(scan) -> LaserGeometry:
    return LaserGeometry.from_json(json.loads((scan / "truth" / "laser.json").read_text()))


def _microsteps(scan) -> list[int]:
    return [f["microstep"] for f in json.loads((scan / "manifest.json").read_text())["frames"]]


def test_exact_model_from_the_floor_recovers_the_true_planes(floor_scan, tmp_path):
    out = tmp_path / "calib" / "laser.yaml"
    out.parent.mkdir()
    proc = run_cli("calibrate-laser", str(floor_scan), "--camera",
                   str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "floor scan residuals" in proc.stdout and f"wrote {out}" in proc.stdout
    mae = float(re.search(r"floor scan residuals .* abs ([0-9.]+),", proc.stdout).group(1))
    assert mae < 0.1  # measured 0.057 mm
    doc = json.loads(out.read_text())
    assert doc["format"] == "dozervision-laser-exact" and doc["model"] == "exact"
    assert doc["fit"]["success"] and doc["fit"]["floor"]["n"] > 10000
    ang, dx = _plane_errors(load_laser_geometry(out), _truth(floor_scan), _microsteps(floor_scan))
    assert ang < 0.01 and dx < 0.05, (ang, dx)  # measured 0.0002 deg, 0.006 mm


def test_exact_model_from_known_heights_alone(beams_scan, tmp_path):
    out = tmp_path / "laser.yaml"
    proc = run_cli("calibrate-laser", str(beams_scan), *_heights(*BEAMS), "--camera",
                   str(beams_scan / "truth" / "scan_camera.yaml"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    for h in ("0.00", "6.35", "12.70", "19.05", "25.40"):
        assert re.search(rf"fitted +{h} mm: +\d+ points", proc.stdout), proc.stdout
    mae = float(re.search(r"known heights above the floor: \d+ points, mean abs ([0-9.]+)",
                          proc.stdout).group(1))
    assert mae < 0.1  # measured 0.056 mm
    ang, dx = _plane_errors(load_laser_geometry(out), _truth(beams_scan), _microsteps(beams_scan))
    assert ang < 0.01 and dx < 0.05, (ang, dx)


def test_reference_model_from_the_beams(beams_scan, tmp_path):
    out = tmp_path / "laser_reference.json"
    proc = run_cli("calibrate-laser", str(beams_scan), "--known-height", *BEAMS, "--model",
                   "reference", "--camera", str(beams_scan / "truth" / "scan_camera.yaml"),
                   "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    model = load_reference_model(out)
    assert model.c_sign == -1 and model.f.degree == 2
    assert sorted(model.fit["heights_mm"]) == [float(h) for h in BEAMS]
    mae = float(re.search(r"known heights: \d+ points, mean abs ([0-9.]+) mm",
                          proc.stdout).group(1))
    assert 0.03 < mae < 0.13, proc.stdout  # measured 0.078 mm
    assert proc.stdout.count("fitted ") == 4


def test_errors_are_one_line(floor_scan, beams_scan, tmp_path):
    cam = str(floor_scan / "truth" / "scan_camera.yaml")
    out = tmp_path / "laser.yaml"
    missing = tmp_path / "nope"
    assert_one_line_error(run_cli("calibrate-laser", str(missing), "--camera", cam,
                                  "-o", str(out)), str(missing), "no such scan directory")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(run_cli("calibrate-laser", str(empty), "--camera", cam,
                                  "-o", str(out)), str(empty / "manifest.json"), "no manifest")
    # no camera: neither --camera, nor one named by the manifest, nor the rig's default file
    assert_one_line_error(run_cli("calibrate-laser", str(floor_scan), "-o", str(out),
                                  cwd=tmp_path), "calib/scan_camera.yaml", "not found")
    assert_one_line_error(run_cli("calibrate-laser", str(floor_scan), "--camera",
                                  str(tmp_path / "cam.yaml"), "-o", str(out)),
                          str(tmp_path / "cam.yaml"), "not found")
    assert_one_line_error(run_cli("calibrate-laser", str(beams_scan), "--model", "reference",
                                  "--camera", cam, "-o", str(out)),
                          str(beams_scan), "--known-height")
    assert_one_line_error(run_cli("calibrate-laser", str(beams_scan), *_heights(*BEAMS),
                                  "--model", "reference", "--floor", str(floor_scan),
                                  "--camera", cam, "-o", str(out)),
                          str(floor_scan), "exact model only")
    assert_one_line_error(run_cli("calibrate-laser", str(beams_scan), *_heights(*BEAMS),
                                  "--no-fit-known", "--camera", cam, "-o", str(out)),
                          str(beams_scan), "--floor")
    assert not out.exists()


def test_a_camera_without_floor_pose_is_refused(floor_scan, tmp_path):
    from dozervision.camera.files import load_camera, save_camera

    cam = load_camera(floor_scan / "truth" / "scan_camera.yaml")
    bare = tmp_path / "intrinsics_only.yaml"
    save_camera(dataclasses.replace(cam, rotation=None, translation_mm=None), bare)
    assert_one_line_error(run_cli("calibrate-laser", str(floor_scan), "--camera", str(bare),
                                  "-o", str(tmp_path / "laser.yaml")), str(bare), "floor pose")


def test_a_fit_far_above_the_noise_fails_but_prints_the_residuals(beams_scan, tmp_path):
    cam = str(beams_scan / "truth" / "scan_camera.yaml")
    out = tmp_path / "laser.yaml"
    # the beams scan taken for a bare floor: the beams are 6-25 mm residuals
    proc = run_cli("calibrate-laser", str(beams_scan), "--camera", cam, "-o", str(out))
    assert_one_line_error(proc, str(out), "not written", "mean abs residual")
    assert "floor scan residuals" in proc.stdout
    # a known height that is not in the scene
    proc = run_cli("calibrate-laser", str(beams_scan), *_heights("6.35", "30"), "--camera", cam,
                   "-o", str(out))
    assert_one_line_error(proc, str(out), "no points found at 30 mm")
    assert "fitted    6.35 mm" in proc.stdout
    assert not out.exists()
    # --force writes it anyway, with a warning
    proc = run_cli("calibrate-laser", str(beams_scan), *_heights("6.35", "30"), "--camera", cam,
                   "-o", str(out), "--force")
    assert proc.returncode == 0 and "warning:" in proc.stdout and out.exists()


def test_camera_from_the_manifest(floor_scan, tmp_path):
    """A scan whose manifest names its camera file needs no --camera."""
    scan = tmp_path / "scan"
    shutil.copytree(floor_scan, scan)
    shutil.copy(floor_scan / "truth" / "scan_camera.yaml", scan / "scan_camera.yaml")
    m = json.loads((scan / "manifest.json").read_text())
    m["camera"] = "scan_camera.yaml"
    (scan / "manifest.json").write_text(json.dumps(m))
    out = tmp_path / "laser.yaml"
    proc = run_cli("calibrate-laser", str(scan), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert f"camera {scan / 'scan_camera.yaml'}" in proc.stdout and out.exists()


def test_floor_fit_checked_on_the_beams(floor_scan, beams_scan, tmp_path):
    """--floor fits, the known-height scan only validates (--no-fit-known); --start is used."""
    out = tmp_path / "laser.yaml"
    proc = run_cli("calibrate-laser", str(beams_scan), "--known-height", *BEAMS,
                   "--floor", str(floor_scan), "--no-fit-known",
                   "--start", str(floor_scan / "truth" / "laser.json"),
                   "--camera", str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "1 floor scan(s) and 1 known-height scan(s)" in proc.stdout
    assert re.search(r"check +25.40 mm: +\d+ points", proc.stdout), proc.stdout
    doc = json.loads(out.read_text())
    assert doc["fit"]["fit_known"] is False and len(doc["fit"]["known"]) == 5
    assert doc["fit"]["start"] == json.loads((floor_scan / "truth" / "laser.json").read_text())


def test_calibrate_from_scans_in_process(beams_scan, tmp_path):
    """The engine yields the report lines as they come, then writes; a failed check raises
    after the residual lines, and the file is not written."""
    cam = beams_scan / "truth" / "scan_camera.yaml"
    out = tmp_path / "sub" / "laser.yaml"
    out.parent.mkdir()
    req = LaserCalibrationRequest(scans=(beams_scan,), known_heights_mm=(6.35, 12.7, 19.05, 25.4),
                                  camera=cam, output=out)
    lines = list(calibrate_from_scans(req))
    assert lines[0] == f"camera {cam}" and lines[-1] == f"wrote {out}"
    assert lines[1].startswith("start (the rig ") and "axis X -1133.0 mm" in lines[1]
    assert lines[2].startswith("exact model from 0 floor scan(s) and 1 known-height scan(s)")
    assert sum(ln.startswith("fitted ") for ln in lines) == 5
    doc = json.loads(out.read_text())
    assert doc["format"] == "dozervision-laser-exact" and doc["fit"]["fit_known"] is True
    ang, dx = _plane_errors(load_laser_geometry(out), _truth(beams_scan), _microsteps(beams_scan))
    assert ang < 0.01 and dx < 0.05, (ang, dx)
    bad = dataclasses.replace(req, known_heights_mm=(6.35, 30.0), output=tmp_path / "bad.yaml")
    seen = []
    with pytest.raises(UserError, match="not written, the exact-model fit failed: no points "
                                        "found at 30 mm"):
        for line in calibrate_from_scans(bad):
            seen.append(line)
    assert any(ln.startswith("fitted    6.35 mm") for ln in seen)
    assert not (tmp_path / "bad.yaml").exists()


def test_request_checks_and_residual_checks(beams_scan):
    req = LaserCalibrationRequest(scans=(beams_scan,))
    check_request(req)
    for change, text in ((dict(model="reference"), "--known-height"),
                         (dict(floor_scans=(beams_scan,)), "without --known-height"),
                         (dict(fit_known=False), "--floor")):
        with pytest.raises(UserError, match=text):
            check_request(dataclasses.replace(req, **change))
    good = LevelStats.of(6.35, np.array([0.1, -0.1, 0.2]))
    assert mae_problems(good, "6.35 mm", 0.5) == []
    assert mae_problems(good, "6.35 mm", 0.1) == ["6.35 mm: mean abs residual 0.133 mm > 0.1 mm"]
    assert mae_problems(LevelStats.of(30.0, np.array([])), "30 mm", 0.5) == [
        "no points found at 30 mm"]


def _rig_file(tmp_path, **laser: str):
    """The packaged rig with some [laser] keys set (TOML strings), as a file."""
    from dozervision.config import DEFAULT_RIG_PATH

    head, rest = DEFAULT_RIG_PATH.read_text().split("[laser]\n")
    section, tail = rest.split("\n[heightmap]")
    for key, value in laser.items():
        section, n = re.subn(rf'(?m)^{key} = "[^"]*"', f'{key} = "{value}"', section)
        assert n == 1, key
    path = tmp_path / "other_rig.toml"
    path.write_text(f"{head}[laser]\n{section}\n[heightmap]{tail}")
    return path


def test_the_fit_starts_from_what_the_rig_file_says(floor_scan, tmp_path):
    """A rig measured with a tape (axis X and height, the angle at microstep 0): the fit
    starts there, says so, records it, and reaches the true planes."""
    from dozervision.config import load_rig

    rig = _rig_file(tmp_path, axis_x="-1147 mm", height_above_floor="1083.5 mm",
                    start_angle="46.7 deg", start_stripe_x="auto")
    out = tmp_path / "laser.yaml"
    proc = run_cli("calibrate-laser", str(floor_scan), "--rig", str(rig), "--camera",
                   str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert (f"start (the rig {rig}): axis X -1147.0 mm, 1083.5 mm above the floor; 46.700 deg"
            in proc.stdout), proc.stdout
    doc = json.loads(out.read_text())
    assert doc["fit"]["start"] == LaserGeometry.from_rig(load_rig(rig)).to_json()
    ang, dx = _plane_errors(load_laser_geometry(out), _truth(floor_scan), _microsteps(floor_scan))
    assert ang < 0.01 and dx < 0.05, (ang, dx)


def test_outputs_are_checked_before_any_scan_is_read(floor_scan, tmp_path, char_device):
    """A directory, a device, a missing directory, an input: refused in one line at once."""
    cam = str(floor_scan / "truth" / "scan_camera.yaml")
    cases = [(tmp_path, "is a directory"),
             (char_device, "not a regular file"),
             (tmp_path / "no" / "laser.yaml", "does not exist"),
             (floor_scan / "frame_0003.png", "is also an input")]
    for out, needle in cases:
        proc = run_cli("calibrate-laser", str(floor_scan), "--camera", cam, "-o", str(out))
        assert_one_line_error(proc, str(out), needle)
        assert proc.stdout == ""  # nothing read, nothing fitted
    assert char_device.is_char_device()


def test_a_read_only_directory_is_refused_before_the_fit(floor_scan, readonly_dir):
    mnt, make_readonly = readonly_dir
    (mnt / "laser.yaml").write_text("the old calibration\n")
    make_readonly()
    proc = run_cli("calibrate-laser", str(floor_scan), "--camera",
                   str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(mnt / "laser.yaml"))
    assert_one_line_error(proc, str(mnt / "laser.yaml"), "not writable")
    assert proc.stdout == "" and (mnt / "laser.yaml").read_text() == "the old calibration\n"


def test_a_full_disk_keeps_the_old_file(floor_scan, small_fs):
    from conftest import fill_fs

    out = small_fs / "laser.yaml"
    out.write_text("the old calibration\n")
    fill_fs(small_fs)
    proc = run_cli("calibrate-laser", str(floor_scan), "--camera",
                   str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(out))
    assert_one_line_error(proc, str(out), "no space left")
    assert "floor scan residuals" in proc.stdout  # the fit ran; only its file could not be kept
    assert out.read_text() == "the old calibration\n"
    assert sorted(p.name for p in small_fs.iterdir()) == [".filler", "laser.yaml"]


def test_scans_without_a_laser_off_image(floor_scan, tmp_path):
    """The message names the option that works, and calibrate-laser accepts it."""
    scan = tmp_path / "scan"
    scan.mkdir()
    for p in floor_scan.iterdir():
        if p.name != "laser_off.png":
            (scan / p.name).symlink_to(p)
    cam = str(floor_scan / "truth" / "scan_camera.yaml")
    out = tmp_path / "laser.yaml"
    proc = run_cli("calibrate-laser", str(scan), "--camera", cam, "-o", str(out))
    assert_one_line_error(proc, "laser_off.png", "--no-laser-off")
    proc = run_cli("calibrate-laser", str(scan), "--camera", cam, "-o", str(out),
                   "--no-laser-off")
    assert proc.returncode == 0, proc.stderr
    assert "background: estimated from each frame" in proc.stdout
    ang, dx = _plane_errors(load_laser_geometry(out), _truth(floor_scan), _microsteps(floor_scan))
    assert ang < 0.02 and dx < 0.1, (ang, dx)


def test_ctrl_c_exits_130_and_keeps_the_old_file(floor_scan, tmp_path):
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "laser.yaml"
    out.write_text("the old calibration\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "calibrate-laser", str(floor_scan), "--camera",
         str(floor_scan / "truth" / "scan_camera.yaml"), "-o", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.stdout.readline().startswith("camera ")  # the scans are read; the fit begins
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    assert out.read_text() == "the old calibration\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["laser.yaml"]
