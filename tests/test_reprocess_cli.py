"""``dozervision reprocess`` as a user runs it: real subprocesses on synthetic scans.

The four-beam scene at 40 stepper positions (true camera and laser geometry) is reprocessed and
its height map compared with the true height field; damaged copies of a 10-frame part of it
(symlinks to the cached images, with the damaged file replaced) exercise the bad-input rules.
The engine (:mod:`dozervision.laser.scan_pipeline`) is also run in this process.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli

from dozervision.errors import UserError
from dozervision.laser import scan_pipeline as sp
from dozervision.laser.heightmap_files import load_npz
from dozervision.laser.scandir import read_scan, write_manifest
from dozervision.synth.scan import read_scan_truth, scan_set

BEAM_FRAMES = 40


@pytest.fixture(scope="module")
def beams() -> Path:
    return scan_set("beams", frames=BEAM_FRAMES)


def truth_args(scan: Path) -> list[str]:
    return ["--camera", str(scan / "truth" / "scan_camera.yaml"),
            "--laser", str(scan / "truth" / "laser.json")]


@pytest.fixture(scope="module")
def done(beams, tmp_path_factory):
    out = tmp_path_factory.mktemp("reprocessed")
    proc = run_cli("reprocess", str(beams), "-o", str(out), *truth_args(beams), "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    return proc, out / beams.name


def link_scan(src: Path, dst: Path, n_frames: int = 10, camera: str | None = None) -> Path:
    """A scan directory of the first ``n_frames`` frames of ``src``, images symlinked."""
    scan = read_scan(src)
    dst.mkdir(parents=True)
    frames = scan.frames[:n_frames]
    for name in ["laser_off.png"] + [f.file for f in frames]:
        (dst / name).symlink_to(src / name)
    (dst / "truth").symlink_to(src / "truth")
    write_manifest(dst, frames, scan_id=n_frames, start_time=scan.start_time,
                   camera=camera, rig=scan.rig, image_size=scan.image_size)
    return dst


def replace_file(path: Path, data: bytes | np.ndarray) -> None:
    path.unlink()
    if isinstance(data, bytes):
        path.write_bytes(data)
    else:
        assert cv2.imwrite(str(path), data)


def test_outputs_written_and_readable(done, beams):
    proc, out = done
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"{BEAM_FRAMES} frames" in lines[0]
    assert "% of the scanned area known" in lines[0]
    rep = json.loads((out / "reprocess.json").read_text())
    assert rep["frames_processed"] == BEAM_FRAMES and rep["frames_listed"] == BEAM_FRAMES
    assert rep["frames_missing"] == [] and rep["frames_extra"] == []
    assert rep["frames_without_stripe"] == []
    assert sum(rep["points_per_frame"].values()) == rep["points"] > 0.9 * BEAM_FRAMES * 768
    hm = load_npz(out / "heightmap.npz")
    assert hm.shape == (250, 600) and hm.cell_mm == 2.0
    assert hm.n_points == rep["points_gridded"] and abs(hm.coverage - rep["coverage"]) < 1e-12
    for name in ("heightmap.png", "mean_height.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 500
    head = (out / "cloud.ply").read_bytes()[:400].decode("ascii", "replace")
    assert head.startswith("ply\n") and f"element vertex {rep['cloud_points']}\n" in head
    assert rep["cloud_points"] == rep["points"]


def test_height_map_against_truth(done, beams):
    """Beam tops and bare floor, cells well inside flat true surfaces: <= 0.1 mm mean abs."""
    hm = load_npz(done[1] / "heightmap.npz")
    truth = read_scan_truth(beams)
    xs, ys = hm.centres()
    h0 = truth.height_at(xs, ys)
    flat = np.isfinite(h0)
    for dx, dy in ((-2, -2), (-2, 2), (2, -2), (2, 2)):  # true height constant over the cell
        flat &= truth.height_at(xs + dx, ys + dy) == h0
    measured = hm.measured & flat
    err = hm.height_mm - h0
    tops = measured & (h0 > 5)
    floor = measured & (h0 == 0)
    assert tops.sum() > 1000 and floor.sum() > 3000
    assert np.mean(np.abs(err[tops])) < 0.1, np.mean(np.abs(err[tops]))
    assert np.mean(np.abs(err[floor])) < 0.1, np.mean(np.abs(err[floor]))
    for h in np.unique(h0[tops]):  # every beam is seen
        assert (tops & (h0 == h)).sum() > 200, h


def test_skip_if_done_and_force(beams, tmp_path):
    """Camera from the manifest, laser from calib/laser.yaml, outputs into the scan dir."""
    scan = link_scan(beams, tmp_path / "scan", camera="truth/scan_camera.yaml")
    (tmp_path / "calib").mkdir()
    shutil.copy(beams / "truth" / "laser.json", tmp_path / "calib" / "laser.yaml")
    npz = scan / "heightmap.npz"

    def run(*extra):
        proc = run_cli("reprocess", "scan", "--no-ply", *extra, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    assert "10 frames" in run()
    first = npz.stat().st_mtime_ns
    assert "up to date" in run() and npz.stat().st_mtime_ns == first
    assert "10 frames" in run("--force") and npz.stat().st_mtime_ns > first
    second = npz.stat().st_mtime_ns
    assert "10 frames" in run("--estimator", "steger")  # other inputs: not skipped
    rep = json.loads((scan / "reprocess.json").read_text())
    assert rep["inputs"]["estimator"] == "steger" and npz.stat().st_mtime_ns > second
    assert not (scan / "cloud.ply").exists()


def test_no_laser_off(beams, tmp_path):
    scan = link_scan(beams, tmp_path / "scan")
    (scan / "laser_off.png").unlink()
    base = ["reprocess", str(scan), "-o", str(tmp_path / "out"), *truth_args(beams), "--no-ply"]
    assert_one_line_error(run_cli(*base), "laser_off.png", "--no-laser-off")
    proc = run_cli(*base, "--no-laser-off")
    assert proc.returncode == 0, proc.stderr
    assert "background" in proc.stdout and "estimated" in proc.stdout
    rep = json.loads((tmp_path / "out" / "scan" / "reprocess.json").read_text())
    assert rep["background"].startswith("estimated") and rep["coverage"] > 0.01


def test_missing_extra_and_stripeless_frames_are_listed(beams, tmp_path):
    scan = link_scan(beams, tmp_path / "scan")
    (scan / "frame_0003.png").unlink()
    (scan / "frame_0099.png").symlink_to(beams / "frame_0020.png")
    replace_file(scan / "frame_0005.png", cv2.imread(str(beams / "laser_off.png"), 0))
    proc = run_cli("reprocess", str(scan), "-o", str(tmp_path / "out"), *truth_args(beams),
                   "--no-ply", "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    assert "frame_0003.png" in proc.stderr and "frame_0099.png" in proc.stderr
    assert "1 frame(s) without stripe" in proc.stdout and "9 frames" in proc.stdout
    rep = json.loads((tmp_path / "out" / "scan" / "reprocess.json").read_text())
    assert rep["frames_missing"] == ["frame_0003.png"]
    assert rep["frames_extra"] == ["frame_0099.png"]
    assert rep["frames_without_stripe"] == ["frame_0005.png"]
    assert rep["points_per_frame"]["frame_0005.png"] == 0 and rep["points"] > 7 * 700


@pytest.mark.parametrize("case", ["corrupt", "truncated", "size"])
def test_bad_image_is_one_line_naming_it(beams, tmp_path, case):
    """libpng's own line about a truncated file is captured: one line, ours, naming it."""
    scan = link_scan(beams, tmp_path / "scan")
    bad = scan / "frame_0004.png"
    data = {"corrupt": b"not a png at all",
            "truncated": (beams / "frame_0004.png").read_bytes()[:20000],
            "size": np.zeros((384, 512), np.uint8)}[case]
    replace_file(bad, data)
    proc = run_cli("reprocess", str(scan), "-o", str(tmp_path / "out"), *truth_args(beams),
                   "--no-ply", "--jobs", "2")
    assert_one_line_error(proc, str(bad))
    assert not (tmp_path / "out" / "scan" / "heightmap.npz").exists()


def test_camera_of_another_size(beams, tmp_path):
    from dozervision.camera.files import load_camera, save_camera

    cam = load_camera(beams / "truth" / "scan_camera.yaml")
    other = tmp_path / "small_camera.yaml"
    save_camera(dataclasses.replace(cam, image_size=(640, 480)), other)
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path / "out"), "--camera", str(other),
                   "--laser", str(beams / "truth" / "laser.json"))
    assert_one_line_error(proc, str(other), "640x480", "1024x768")


def test_missing_camera_and_laser(beams, tmp_path):
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path),
                   "--laser", str(beams / "truth" / "laser.json"), cwd=tmp_path)
    assert_one_line_error(proc, "manifest.json", "--camera")
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path),
                   "--camera", str(beams / "truth" / "scan_camera.yaml"), cwd=tmp_path)
    assert_one_line_error(proc, "--laser", os.path.join("calib", "laser.yaml"))


def test_several_scans_in_one_run(beams, tmp_path):
    a = link_scan(beams, tmp_path / "a" / "pre")
    b = link_scan(beams, tmp_path / "b" / "post", n_frames=12)
    out = tmp_path / "out"
    proc = run_cli("reprocess", str(a), str(b), "-o", str(out), *truth_args(beams), "--no-ply",
                   "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 2 and "10 frames" in lines[0] and "12 frames" in lines[1]
    for name in ("pre", "post"):
        assert load_npz(out / name / "heightmap.npz").n_points > 0
    same = link_scan(beams, tmp_path / "c" / "pre")
    assert_one_line_error(run_cli("reprocess", str(a), str(same), "-o", str(out),
                                  *truth_args(beams)), "distinct names")


def test_a_malformed_reference_model_file_is_one_line(beams, tmp_path):
    other = tmp_path / "reference.yaml"
    other.write_text(json.dumps({"format": "dozervision-reference-model", "version": 1}))
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path / "out"), "--camera",
                   str(beams / "truth" / "scan_camera.yaml"), "--laser", str(other))
    assert_one_line_error(proc, str(other), "missing key 'h_l_mm'")


@pytest.mark.slow
def test_reference_model_calibration_reprocesses_too(beams, tmp_path):
    """A reference-model file (calibrate-laser --model reference) as --laser: heights by
    A.26/A.30, world X, Y from the camera; beam tops within a few tenths of a mm."""
    cam = str(beams / "truth" / "scan_camera.yaml")
    ref = tmp_path / "laser_reference.json"
    proc = run_cli("calibrate-laser", str(beams), "--camera", cam, "--model", "reference",
                   "--known-height", "6.35", "12.7", "19.05", "25.4", "-o", str(ref))
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path), "--camera", cam,
                   "--laser", str(ref), "--jobs", "2")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / beams.name
    rep = json.loads((out / "reprocess.json").read_text())
    assert rep["inputs"]["model"] == "reference"
    hm = load_npz(out / "heightmap.npz")
    truth = read_scan_truth(beams)
    xs, ys = hm.centres()
    h0 = truth.height_at(xs, ys)
    flat = np.isfinite(h0)
    for dx, dy in ((-2, -2), (-2, 2), (2, -2), (2, 2)):
        flat &= truth.height_at(xs + dx, ys + dy) == h0
    tops = hm.measured & flat & (h0 > 5)
    assert tops.sum() > 1000
    err = np.abs(hm.height_mm - h0)[tops]
    assert np.mean(err) < 0.3, np.mean(err)


def test_gaps_between_stripes_are_bridged_unless_measured_only(done, beams, tmp_path):
    """40 of 275 frames: stripes ~30 mm apart, beyond the bridges' reach except where the
    limit allows; --measured-only leaves every unmeasured cell unknown."""
    hm = load_npz(done[1] / "heightmap.npz")
    rep = json.loads((done[1] / "reprocess.json").read_text())
    assert rep["cells_filled"] == int(hm.filled.sum())
    assert rep["known_fraction"] == pytest.approx(hm.known_fraction)
    assert not (hm.filled & hm.measured).any()
    proc = run_cli("reprocess", str(beams), "-o", str(tmp_path), *truth_args(beams),
                   "--measured-only")
    assert proc.returncode == 0, proc.stderr
    only = load_npz(tmp_path / beams.name / "heightmap.npz")
    assert not only.filled.any() and "% of the scanned area measured" in proc.stdout
    np.testing.assert_array_equal(only.count, hm.count)


def test_workers_start_after_opencv_ran_threads_in_this_process(beams, tmp_path):
    """`demo` runs reprocess in a process whose OpenCV thread pool is running: forked workers
    used to hang in their first OpenCV call."""
    import subprocess
    import sys

    part = link_scan(beams, tmp_path / "part", n_frames=10)
    code = (
        "import sys, cv2, numpy as np\n"
        "cv2.setNumThreads(2)\n"
        "cv2.GaussianBlur(np.random.rand(1500, 1500).astype(np.float32), (0, 0), 3)\n"
        "from dozervision.cli import main\n"
        f"sys.exit(main(['reprocess', {str(part)!r}, '-o', {str(tmp_path / 'out')!r}, "
        f"'--camera', {str(beams / 'truth' / 'scan_camera.yaml')!r}, '--laser', "
        f"{str(beams / 'truth' / 'laser.json')!r}, '--jobs', '2', '--quiet']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "part" / "heightmap.npz").is_file()


def _options(beams: Path, **kw) -> sp.ReprocessOptions:
    return sp.ReprocessOptions(camera=beams / "truth" / "scan_camera.yaml",
                               laser=beams / "truth" / "laser.json", **kw)


def test_reprocess_scans_in_process(beams, tmp_path):
    """The engine's events, report and files, run in this process (one job: no workers)."""
    scan = link_scan(beams, tmp_path / "scan", n_frames=10)
    (scan / "frame_0004.png").unlink()
    options = _options(beams, output=tmp_path / "out", ply=False)
    events = list(sp.reprocess_scans([scan], options))
    kinds = [type(e).__name__ for e in events]
    assert kinds[0] == "Notice" and events[0].warning and "frame_0004.png" in events[0].text
    assert kinds[1:] == ["FramesQueued", "FramesDone", "ScanExtracted", "ScanDone"]
    assert events[1].total == 9 and events[2].count == 9
    done = events[-1]
    out = tmp_path / "out" / "scan"
    assert done.out == out and done.line.startswith(f"{scan}: 9 frames, ")
    assert "[1 missing, left as unknown gaps: frame_0004.png]" in done.line
    assert f"-> {out}" in done.line
    rep = json.loads((out / sp.REPORT_NAME).read_text())
    assert rep == done.report and rep["scan_id"] == 10 and rep["frames_missing"] == [
        "frame_0004.png"]
    assert rep["points"] == sum(rep["points_per_frame"].values()) > 9 * 700
    assert rep["outputs"] == ["heightmap.npz", "heightmap.png", "mean_height.png"]
    assert rep["cloud_points"] is None and not (out / "cloud.ply").exists()
    assert sorted(p.name for p in out.iterdir()) == [
        ".reprocess.lock", "heightmap.npz", "heightmap.png", "mean_height.png", "reprocess.json"]
    assert load_npz(out / "heightmap.npz").n_points == rep["points_gridded"]
    assert sp.up_to_date(out, rep["inputs"])
    assert not sp.up_to_date(out, {**rep["inputs"], "estimator": "x"})
    again = list(sp.reprocess_scans([scan], options))
    assert len(again) == 1 and "up to date" in again[0].text and not again[0].warning
    forced = list(sp.reprocess_scans([scan], dataclasses.replace(options, force=True)))
    assert isinstance(forced[-1], sp.ScanDone)


def test_reprocess_scans_refuses_bad_inputs_before_any_work(beams, tmp_path):
    scan = link_scan(beams, tmp_path / "scan")
    events = sp.reprocess_scans([scan], sp.ReprocessOptions(laser=beams / "truth" / "laser.json"))
    with pytest.raises(UserError, match="the manifest names no camera file"):
        next(events)
    with pytest.raises(UserError, match="distinct names"):
        list(sp.reprocess_scans([scan, scan], _options(beams, output=tmp_path / "out")))
    assert not (tmp_path / "out").exists()


def test_split_frames_covers_every_frame_in_order():
    for n, jobs in ((1, 1), (7, 4), (10, 2), (40, 2), (275, 2), (275, 8), (1000, 3)):
        chunks = sp.split_frames(n, jobs)
        assert [i for c in chunks for i in c] == list(range(n))
        assert all(len(c) <= sp.CHUNK_FRAMES for c in chunks) or n // sp.MIN_CHUNK_FRAMES < 2
        assert len(chunks) == 1 or min(map(len, chunks)) >= sp.MIN_CHUNK_FRAMES
    assert len(sp.split_frames(275, 2)) == 8 and sp.split_frames(0, 4) == []
