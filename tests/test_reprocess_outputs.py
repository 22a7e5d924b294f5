"""``dozervision reprocess``'s outputs on real file systems, with real subprocesses.

A full disk (a small tmpfs), a read-only mount, an interruption (SIGINT, as Ctrl-C sends it), a
second run of the same scan (a real second process), the leftovers of an interrupted run, and
the up-to-date check keyed on the frame set. The scans are 10 and 40 frames of the synthetic
four-beam scene (images symlinked from the cache); a coarse grid keeps the files small enough
for a 256 KiB file system.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import assert_one_line_error, fill_fs, run_cli
from test_reprocess_cli import BEAM_FRAMES, link_scan, truth_args

from dozervision.config import DEFAULT_RIG_PATH
from dozervision.laser.scan_pipeline import LOCK_NAME
from dozervision.synth.scan import scan_set

OUTPUTS = ("heightmap.npz", "heightmap.png", "mean_height.png", "reprocess.json")


@pytest.fixture(scope="module")
def beams() -> Path:
    return scan_set("beams", frames=BEAM_FRAMES)


@pytest.fixture(scope="module")
def coarse_rig(tmp_path_factory) -> Path:
    """The packaged rig with 10 mm cells: 120 x 50 cells, files of a few tens of kB."""
    path = tmp_path_factory.mktemp("rig") / "coarse.toml"
    path.write_text(DEFAULT_RIG_PATH.read_text().replace('cell_size = "2 mm"',
                                                         'cell_size = "10 mm"'))
    return path


def files_of(d: Path) -> dict[str, bytes]:
    """Every file of ``d`` but the lock and a filler, by name: contents."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())
            if p.is_file() and p.name not in (LOCK_NAME, ".filler")}


def reprocess(scan: Path, beams: Path, *extra: str, cwd: Path | None = None):
    return run_cli("reprocess", str(scan), *truth_args(beams), "--no-ply", "--jobs", "1",
                   *extra, cwd=cwd)


def test_a_full_disk_is_one_line_and_keeps_the_old_set(beams, coarse_rig, small_fs, tmp_path):
    scan = link_scan(beams, tmp_path / "scan")
    proc = reprocess(scan, beams, "-o", str(small_fs), "--rig", str(coarse_rig))
    assert proc.returncode == 0, proc.stderr
    out = small_fs / "scan"
    old = files_of(out)
    assert set(old) == set(OUTPUTS)
    fill_fs(small_fs, leave_bytes=4096)
    proc = reprocess(scan, beams, "-o", str(small_fs), "--rig", str(coarse_rig), "--force",
                     "--estimator", "steger")
    assert_one_line_error(proc, str(out), "no space left on the device")
    assert files_of(out) == old  # the old set, whole; no temporary left


def test_a_full_disk_while_writing_the_cloud_keeps_the_old_set(beams, coarse_rig, small_fs,
                                                               tmp_path):
    """The cloud (the biggest file) does not fit: nothing of the new set is put in place."""
    scan = link_scan(beams, tmp_path / "scan")
    base = ["reprocess", str(scan), *truth_args(beams), "-o", str(small_fs), "--rig",
            str(coarse_rig), "--jobs", "1"]
    assert run_cli(*base, "--no-ply").returncode == 0
    old = files_of(small_fs / "scan")
    proc = run_cli(*base, "--force")  # 10 frames: ~7700 points, a 200 kB cloud
    assert_one_line_error(proc, "cloud.ply", "no space left on the device")
    assert files_of(small_fs / "scan") == old


def test_a_read_only_output_is_refused_before_the_work(beams, coarse_rig, readonly_dir,
                                                       tmp_path):
    mnt, make_readonly = readonly_dir
    scan = link_scan(beams, tmp_path / "scan")
    assert reprocess(scan, beams, "-o", str(mnt), "--rig", str(coarse_rig)).returncode == 0
    old = files_of(mnt / "scan")
    make_readonly()
    proc = reprocess(scan, beams, "-o", str(mnt), "--rig", str(coarse_rig))
    assert proc.returncode == 0 and "up to date" in proc.stdout  # nothing to write: fine
    proc = reprocess(scan, beams, "-o", str(mnt), "--rig", str(coarse_rig), "--force")
    assert_one_line_error(proc, str(mnt / "scan"), "not writable")
    assert files_of(mnt / "scan") == old
    other = link_scan(beams, tmp_path / "other")
    proc = reprocess(other, beams, "-o", str(mnt), "--rig", str(coarse_rig))
    assert_one_line_error(proc, str(mnt / "other"), "cannot create the output directory",
                          "read-only file system")


def test_leftovers_of_an_interrupted_run_are_removed(beams, coarse_rig, tmp_path):
    scan = link_scan(beams, tmp_path / "scan")
    assert reprocess(scan, beams, "--rig", str(coarse_rig)).returncode == 0
    stale = [scan / ".heightmap.0123abcd.tmp.npz", scan / ".mean_height.89abcdef.tmp.png",
             scan / ".heightmap.npz.part"]
    for p in stale:
        p.write_bytes(b"half a file")
    proc = reprocess(scan, beams, "--rig", str(coarse_rig))
    assert proc.returncode == 0 and "up to date" in proc.stdout
    assert not any(p.exists() for p in stale)
    assert (scan / "laser_off.png").is_symlink()  # the scan's own files are left alone


def _popen(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "dozervision", *args], env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_ctrl_c_leaves_every_scan_whole(beams, coarse_rig, tmp_path):
    """Interrupted after the first scan: that one is new and whole, the second keeps its old
    files, nothing half-written anywhere; exit 130."""
    a = link_scan(beams, tmp_path / "a")
    b = link_scan(beams, tmp_path / "b", n_frames=BEAM_FRAMES)
    out = tmp_path / "out"
    base = ["reprocess", str(a), str(b), *truth_args(beams), "-o", str(out), "--rig",
            str(coarse_rig), "--jobs", "1", "--no-ply"]
    assert run_cli(*base, "--estimator", "steger").returncode == 0
    old_a, old_b = files_of(out / "a"), files_of(out / "b")
    proc = _popen(*base)
    first = proc.stdout.readline()
    assert first.startswith(f"{a}: 10 frames"), (first, proc.stderr.read())
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, (proc.returncode, stdout, stderr)
    assert "Traceback" not in stderr and len(stderr.strip().splitlines()) <= 1, stderr
    new_a = files_of(out / "a")
    assert set(new_a) == set(OUTPUTS) and new_a != old_a
    assert json.loads(new_a["reprocess.json"])["inputs"]["estimator"] == "centroid"
    assert files_of(out / "b") == old_b


def test_a_second_run_of_the_same_scan_is_refused(beams, coarse_rig, tmp_path):
    """A real second process, while the first holds the scan; and a lock held here."""
    scan = link_scan(beams, tmp_path / "scan", n_frames=BEAM_FRAMES)
    first = _popen("reprocess", str(scan), *truth_args(beams), "--jobs", "1", "--no-ply",
                   "--rig", str(coarse_rig))
    lock = scan / LOCK_NAME
    deadline = time.monotonic() + 30
    while not (lock.exists() and lock.read_text().strip() == str(first.pid)):
        assert time.monotonic() < deadline and first.poll() is None, first.stderr.read()
        time.sleep(0.02)
    second = reprocess(scan, beams, "--rig", str(coarse_rig), "--force")
    assert first.wait(timeout=60) == 0, first.stderr.read()
    assert_one_line_error(second, str(scan), "the scan is being processed by another",
                          f"(process {first.pid})")
    assert json.loads((scan / "reprocess.json").read_text())["frames_processed"] == BEAM_FRAMES

    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_one_line_error(reprocess(scan, beams, "--rig", str(coarse_rig), "--force"),
                              "being processed")
    finally:
        os.close(fd)
    assert reprocess(scan, beams, "--rig", str(coarse_rig), "--force").returncode == 0


def test_the_up_to_date_check_keys_on_the_frame_set(beams, coarse_rig, tmp_path):
    """A frame deleted, then restored, then re-captured (a new modification time), and another
    laser file: each is reprocessed; the same inputs again are skipped."""
    scan = link_scan(beams, tmp_path / "scan")

    def run(*extra: str) -> str:
        proc = reprocess(scan, beams, "--rig", str(coarse_rig), *extra)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout

    assert "10 frames" in run()
    assert "up to date" in run()
    target = os.readlink(scan / "frame_0004.png")
    (scan / "frame_0004.png").unlink()
    assert "9 frames" in run() and "1 missing" in run("--force")
    (scan / "frame_0004.png").symlink_to(target)
    assert "10 frames" in run()
    assert "up to date" in run()
    frame = scan / "frame_0006.png"
    frame.unlink()
    frame.write_bytes(Path(target).read_bytes())  # the same picture, taken again
    assert "10 frames" in run()
    assert "up to date" in run()
    laser = tmp_path / "laser.json"
    doc = json.loads((beams / "truth" / "laser.json").read_text())
    doc["angle0_deg"] += 0.01
    laser.write_text(json.dumps(doc))
    assert "10 frames" in run("--laser", str(laser))
    assert "up to date" in run("--laser", str(laser))


def test_a_cloud_of_an_older_run_goes_with_it(beams, coarse_rig, tmp_path):
    """The set is what this run wrote: without --no-ply a cloud, then --no-ply removes it."""
    scan = link_scan(beams, tmp_path / "scan")
    base = ["reprocess", str(scan), *truth_args(beams), "--rig", str(coarse_rig), "--jobs", "1"]
    assert run_cli(*base).returncode == 0
    assert json.loads((scan / "reprocess.json").read_text())["outputs"][-1] == "cloud.ply"
    assert (scan / "cloud.ply").stat().st_size > 27 * 7000
    assert run_cli(*base, "--no-ply").returncode == 0
    assert not (scan / "cloud.ply").exists()


def test_an_output_that_is_an_input_is_refused(beams, tmp_path):
    """A rig file kept in the output directory under an output's name."""
    scan = link_scan(beams, tmp_path / "scan")
    rig = scan / "reprocess.json"
    rig.write_text(DEFAULT_RIG_PATH.read_text())
    proc = reprocess(scan, beams, "--rig", str(rig))
    assert_one_line_error(proc, str(rig), "is also an input")
    assert rig.read_text() == DEFAULT_RIG_PATH.read_text()
