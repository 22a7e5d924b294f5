"""Pass directories as a unit: ``reprocess``, ``diff`` and ``aux`` on PASS_DIR, as a user runs
them (real subprocesses, real files).

A small campaign is built from two cached synthetic scans (images symlinked, nothing rendered):
pass1 scans the four-beam scene before (40 frames) and the bare floor after (60 frames), so the
pass removed the beams; pass2 is the reverse. Each has a pose log of a blade strip driven along
Y = -250 mm across two beams, and a pass.json written by :func:`dozervision.passes.pass_manifest`
(the demo's writer). The volumes and the variables are checked against the scene's true heights.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_cli, wait_until

from dozervision import passes
from dozervision.config import default_rig
from dozervision.laser.heightmap_files import load_npz
from dozervision.laser.scandir import read_scan, write_manifest
from dozervision.synth.evaluate import true_cell_means
from dozervision.synth.rig_run import aux_truth
from dozervision.synth.scan import read_scan_truth, scan_set
from dozervision.tracking.poselog import PoseLogWriter
from dozervision.tracking.tracker import FrameResult, Pose

Y_B = -250.0


def link_scan(src: Path, dst: Path) -> Path:
    """A scan directory of every frame of ``src``, images symlinked, camera the true one."""
    scan = read_scan(src)
    dst.mkdir(parents=True)
    for name in ["laser_off.png"] + [f.file for f in scan.frames]:
        (dst / name).symlink_to(src / name)
    (dst / "truth").symlink_to(src / "truth")
    write_manifest(dst, scan.frames, scan_id=len(scan.frames), start_time=scan.start_time,
                   camera="truth/scan_camera.yaml", rig=scan.rig, image_size=scan.image_size)
    return dst


def write_poses(path: Path) -> Path:
    """Heading +X along Y = Y_B, the blade from X = 300 to 900 mm, 16 Hz."""
    with PoseLogWriter(path) as w:
        for k, x_b in enumerate(np.arange(300.0, 901.0, 20.0)):
            p = Pose(k / 16, k, x_b - 177.0, Y_B, x_b, Y_B, 0.0, 10.0, x_b + 150.0)
            w.write(FrameResult(k / 16, k, "tracked", p))
    return path


def make_pass(d: Path, pre: Path, post: Path, laser: Path) -> Path:
    link_scan(pre, d / "pre")
    link_scan(post, d / "post")
    write_poses(d / "poses.csv")
    passes.write_manifest(d, passes.pass_manifest(
        d, produced_by={"pre": "scan_set", "post": "scan_set"}, inputs={"laser": laser}))
    return d


@pytest.fixture(scope="module")
def scenes() -> dict[str, Path]:
    return {"beams": scan_set("beams", frames=40), "floor": scan_set("floor", frames=60)}


@pytest.fixture(scope="module")
def campaign(scenes, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """Two passes reprocessed in one command (the campaign the other tests copy)."""
    root = tmp_path_factory.mktemp("campaign")
    laser = root / "laser.json"
    shutil.copy(scenes["beams"] / "truth" / "laser.json", laser)
    make_pass(root / "pass1", scenes["beams"], scenes["floor"], laser)
    make_pass(root / "pass2", scenes["floor"], scenes["beams"], laser)
    proc = run_cli("reprocess", str(root / "pass1"), str(root / "pass2"), "--no-ply",
                   "--jobs", "2", "--quiet")
    assert proc.returncode == 0, proc.stderr
    return root, proc


def copy_campaign(root: Path, dst: Path) -> Path:
    shutil.copytree(root, dst, symlinks=True)
    return dst


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:  # the pose log's leading "# ..." lines are not rows
        return list(csv.DictReader(line for line in fh if not line.startswith("#")))


def test_a_campaign_is_redone_in_one_command(campaign, scenes):
    root, proc = campaign
    out = proc.stdout
    for name in ("pass1", "pass2"):
        pas = root / name
        for scan, frames in (("pre", 40 if name == "pass1" else 60),
                             ("post", 60 if name == "pass1" else 40)):
            assert f"{pas / scan}: {frames} frames" in out
            assert (pas / scan / "heightmap.npz").is_file()
        assert f"{pas}: diff removed" in out
        for f in ("diff/diff.png", "diff/diff_mean_height.png", "aux.csv", "aux.png"):
            assert (pas / f).stat().st_size > 0, f
        p = passes.read_pass(pas)
        assert not p.stale("diff") and not p.stale("aux")
        rec = p.manifest["derived"]["diff"]
        assert rec["pre"] == passes.file_digest(pas / "pre" / "heightmap.npz")
        assert rec["post"] == passes.file_digest(pas / "post" / "heightmap.npz")


def test_the_passes_volumes_against_the_true_beams(campaign, scenes):
    """pass1 removed the beams, pass2 put them back: each volume within 8 % of the beams' true
    volume over the cells compared (a 40-frame scan: its stripes are up to 30 mm apart and the
    gaps between them bridged, which overshoots at the beams' ends; measured +5.4 %); the other
    direction under 2 % of it. pass2 is pass1 mirrored: the same two maps."""
    root, _ = campaign
    truth = read_scan_truth(scenes["beams"])
    got = {}
    for name in ("pass1", "pass2"):
        proc = run_cli("diff", str(root / name), "--json")
        assert proc.returncode == 0, proc.stderr
        got[name] = json.loads(proc.stdout)
    pre, post = (load_npz(root / "pass1" / s / "heightmap.npz") for s in ("pre", "post"))
    cells = pre.known & post.known
    true = float(np.nansum(true_cell_means(truth, pre)[cells]) * pre.cell_mm ** 2 / 1000.0)
    assert true > 1000.0
    assert abs(got["pass1"]["removed_cm3"] - true) < 0.08 * true, (got["pass1"], true)
    assert got["pass1"]["added_cm3"] < 0.02 * true
    assert got["pass2"]["added_cm3"] == got["pass1"]["removed_cm3"]
    assert got["pass2"]["removed_cm3"] == got["pass1"]["added_cm3"]
    # the pass form is the explicit form on the pass's maps
    explicit = run_cli("diff", str(root / "pass1" / "pre" / "heightmap.npz"),
                       str(root / "pass1" / "post" / "heightmap.npz"), "--no-picture", "--json")
    assert json.loads(explicit.stdout)["removed_cm3"] == got["pass1"]["removed_cm3"]


def test_the_variables_against_the_true_strip_means(campaign, scenes):
    """pass1's h_b (the beams' map) within 0.5 mm of the true strip mean; z_b (the floor) within
    0.1 mm of 0."""
    root, _ = campaign
    rig = default_rig()
    data = rows(root / "pass1" / "aux.csv")
    assert len(data) == 31
    xb = np.array([float(r["x_b_mm"]) for r in data])
    true = aux_truth(read_scan_truth(scenes["beams"]), xb, np.full(xb.shape, Y_B),
                     rig.robot.blade_width_mm, rig.robot.epsilon_mm)
    h_b = np.array([float(r["h_b_mm"]) if r["h_b_mm"] else math.nan for r in data])
    z_b = np.array([float(r["z_b_mm"]) if r["z_b_mm"] else math.nan for r in data])
    known = np.isfinite(h_b)
    assert known.sum() >= 25 and true.min() > 2.0
    assert np.max(np.abs(h_b[known] - true[known])) < 0.5
    assert np.nanmax(np.abs(z_b)) < 0.1


def test_a_second_run_skips_what_is_up_to_date(campaign, tmp_path):
    root = campaign[0]
    csv_before = (root / "pass1" / "aux.csv").stat().st_mtime_ns
    proc = run_cli("reprocess", str(root / "pass1"), "--no-ply", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("up to date") == 3, proc.stdout
    assert f"{root / 'pass1'}: diff and aux up to date, skipped" in proc.stdout
    assert (root / "pass1" / "aux.csv").stat().st_mtime_ns == csv_before
    root = copy_campaign(root, tmp_path / "c")
    csv_before = (root / "pass1" / "aux.csv").stat().st_mtime_ns
    forced = run_cli("reprocess", str(root / "pass1"), "--no-ply", "--quiet", "--force")
    assert forced.returncode == 0, forced.stderr
    assert "up to date" not in forced.stdout and "diff removed" in forced.stdout
    assert (root / "pass1" / "aux.csv").stat().st_mtime_ns > csv_before


def test_a_half_new_pair_is_stale_until_redone(campaign, tmp_path):
    """A redo with other options (--measured-only) interrupted after the pre-pass map: the
    pass's diff is recorded as of the old pair (stale), and the next redo computes it from the
    new pair."""
    root = copy_campaign(campaign[0], tmp_path / "c")
    pas = root / "pass1"
    old = json.loads((pas / "pass.json").read_text())["derived"]["diff"]
    report = pas / "pre" / "reprocess.json"
    before = report.stat().st_mtime_ns
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "reprocess", str(pas), "--no-ply", "--quiet",
         "--measured-only", "--jobs", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    assert wait_until(lambda: report.exists() and report.stat().st_mtime_ns != before, 60)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    p = passes.read_pass(pas)
    if proc.returncode == 0:  # the whole redo won the race: everything is of the new pair
        assert not p.stale("diff")
        pytest.skip("the redo ended before the interrupt")
    assert proc.returncode == 130, err
    assert p.manifest["derived"]["diff"] == old  # the record is still the old pair's
    assert p.stale("diff") and p.stale("aux")
    again = run_cli("reprocess", str(pas), "--no-ply", "--quiet", "--measured-only")
    assert again.returncode == 0, again.stderr
    assert f"{pas / 'pre'}: up to date" in again.stdout and "diff removed" in again.stdout
    p = passes.read_pass(pas)
    assert not p.stale("diff") and not p.stale("aux")
    pre = load_npz(pas / "pre" / "heightmap.npz")
    assert not pre.filled.any()  # the new map: measured cells only


def test_a_scan_redone_alone_makes_the_pass_stale(campaign, tmp_path):
    root = copy_campaign(campaign[0], tmp_path / "c")
    pas = root / "pass1"
    proc = run_cli("reprocess", str(pas / "post"), "--no-ply", "--quiet", "--measured-only",
                   "--laser", str(root / "laser.json"))
    assert proc.returncode == 0, proc.stderr
    assert passes.read_pass(pas).stale("diff")
    again = run_cli("reprocess", str(pas), "--no-ply", "--quiet", "--measured-only")
    assert again.returncode == 0, again.stderr
    assert f"{pas / 'post'}: up to date" in again.stdout and "diff removed" in again.stdout
    assert not passes.read_pass(pas).stale("diff")


def test_redo_into_another_directory(campaign, tmp_path):
    root = copy_campaign(campaign[0], tmp_path / "c")
    before = {f: (root / "pass1" / f).stat().st_mtime_ns for f in ("aux.csv", "pass.json")}
    out = tmp_path / "redo"
    proc = run_cli("reprocess", str(root / "pass1"), str(root / "pass2"), "-o", str(out),
                   "--no-ply", "--quiet", "--force")
    assert proc.returncode == 0, proc.stderr
    for name in ("pass1", "pass2"):
        copy = passes.read_pass(out / name)
        assert copy.entry("poses").resolve() == (root / name / "poses.csv").resolve()
        assert (out / name / "diff" / "diff.png").is_file() and not copy.stale("aux")
        assert not (out / name / "pre" / "manifest.json").exists()  # maps only
    assert rows(out / "pass1" / "aux.csv") == rows(root / "pass1" / "aux.csv")
    assert {f: (root / "pass1" / f).stat().st_mtime_ns for f in before} == before
    d = run_cli("diff", str(out / "pass1"))  # the copy is a pass directory for diff and aux
    assert d.returncode == 0, d.stderr


def test_diff_and_aux_take_pass_directories(campaign, tmp_path):
    root = copy_campaign(campaign[0], tmp_path / "c")
    for f in ("diff/diff.png", "aux.csv", "aux.png"):
        (root / "pass1" / f).unlink()
    d = run_cli("diff", str(root / "pass1"), str(root / "pass2"))
    assert d.returncode == 0, d.stderr
    assert d.stdout.count("removed ") == 2
    assert f"wrote {root / 'pass1' / 'diff' / 'diff.png'}" in d.stdout
    a = run_cli("aux", str(root / "pass1"), str(root / "pass2"), "--method", "exact")
    assert a.returncode == 0, a.stderr
    assert f"wrote {root / 'pass1' / 'aux.png'}" in a.stdout
    assert passes.read_pass(root / "pass1").options("aux")["method"] == "exact"
    exact = [r["h_b_mm"] for r in rows(root / "pass1" / "aux.csv")]
    fast = [r["h_b_mm"] for r in rows(campaign[0] / "pass1" / "aux.csv")]
    assert len(exact) == len(fast) == 31
    for a, b in zip(exact, fast, strict=True):
        assert (a == b == "") or abs(float(a) - float(b)) <= 0.0011, (a, b)


@pytest.fixture
def damaged(campaign, tmp_path) -> Path:
    return copy_campaign(campaign[0], tmp_path / "c")


def _edit_manifest(pas: Path, **changes) -> None:
    doc = json.loads((pas / "pass.json").read_text())
    doc.update(changes)
    (pas / "pass.json").write_text(json.dumps(doc))


def test_bad_pass_directories_are_one_line(damaged, tmp_path):
    pas = damaged / "pass1"
    (pas / "poses.csv").unlink()
    for cmd in ("reprocess", "aux"):
        assert_one_line_error(run_cli(cmd, str(pas)), str(pas / "poses.csv"), "missing")
    assert run_cli("diff", str(pas)).returncode == 0  # diff needs the maps only
    (pas / "post" / "heightmap.npz").unlink()
    assert_one_line_error(run_cli("diff", str(pas)), str(pas / "post" / "heightmap.npz"),
                          "missing")
    one = damaged / "pass2"
    doc = json.loads((one / "pass.json").read_text())
    del doc["entries"]["post"]
    (one / "pass.json").write_text(json.dumps(doc))
    for cmd in ("reprocess", "diff", "aux"):
        assert_one_line_error(run_cli(cmd, str(one)), "pass.json", "no post-pass scan")
    afile = tmp_path / "notes.txt"
    afile.write_text("x")
    assert_one_line_error(run_cli("reprocess", str(afile)), str(afile), "a file, not")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(run_cli("reprocess", str(empty)), str(empty), "neither a scan")
    assert_one_line_error(run_cli("aux", str(empty)), str(empty), "neither a scan")


def test_bad_manifests_mixing_and_conflicting_options(campaign, tmp_path):
    root = copy_campaign(campaign[0], tmp_path / "c")
    pas = root / "pass1"
    assert_one_line_error(run_cli("reprocess", str(pas), str(root / "pass2" / "pre")),
                          "pass directory", "scan directory", "not both")
    assert_one_line_error(run_cli("diff", str(pas), "-o", str(tmp_path / "x")), "-o")
    assert_one_line_error(run_cli("aux", str(pas), "--poses", str(pas / "poses.csv")),
                          "--poses", "PASS_DIR")
    assert_one_line_error(run_cli("aux", "--poses", str(pas / "poses.csv")), "--heightmap")
    _edit_manifest(root / "pass2", version=99)
    assert_one_line_error(run_cli("diff", str(root / "pass2")), "version 99")
    (root / "pass2" / "pass.json").write_text("{not json")
    assert_one_line_error(run_cli("reprocess", str(root / "pass2")), "not valid JSON")
    os.symlink(pas, root / "again")  # the same pass twice: one place
    assert_one_line_error(run_cli("reprocess", str(pas), str(root / "again")), "both")
    (root / "other").mkdir()
    shutil.copytree(pas, root / "other" / "pass1", symlinks=True)
    proc = run_cli("reprocess", str(pas), str(root / "other" / "pass1"), "-o",
                   str(tmp_path / "o"))
    assert_one_line_error(proc, "distinct names")
    proc = run_cli("reprocess", str(pas), "-o", str(root / "other"))  # onto a real pass
    assert_one_line_error(proc, str(root / "other" / "pass1"), "a pass directory of its own")


def test_the_laser_files_of_a_campaign_must_agree(campaign, tmp_path):
    root = copy_campaign(campaign[0], tmp_path / "c")
    shutil.copy(root / "laser.json", root / "laser2.json")
    _edit_manifest(root / "pass2", inputs={"laser": "../laser2.json"})
    start = time.monotonic()
    proc = run_cli("reprocess", str(root / "pass1"), str(root / "pass2"))
    assert_one_line_error(proc, "different laser files", "--laser")
    assert time.monotonic() - start < 60
    ok = run_cli("reprocess", str(root / "pass1"), str(root / "pass2"), "--laser",
                 str(root / "laser.json"), "--no-ply", "--quiet")
    assert ok.returncode == 0, ok.stderr


def test_the_demos_pass_json_makes_a_pass_directory(campaign, tmp_path):
    """rig_run.write_pass_json (what `make demo` writes last): every entry there, both records
    of the maps present now, the calibration files relative to the pass."""
    from dozervision.synth.rig_run import write_pass_json

    root = copy_campaign(campaign[0], tmp_path / "c")
    (root / "pass1" / "pass.json").unlink()
    write_pass_json(root, root / "pass1", 60.0, 0.005)
    p = passes.read_pass(root / "pass1", need_scans=True)
    assert not p.stale("diff") and not p.stale("aux")
    assert p.input_file("laser") == root / "pass1" / ".." / "laser.yaml"
    assert set(p.manifest["entries"]) == {"pre", "poses", "post", "diff", "aux", "aux_plot"}
    assert "--fps 60" in p.manifest["produced_by"]["pre"]


def test_the_pass_json_table_of_the_docs_is_the_code_s():
    from conftest import REPO

    assert passes.manifest_table() in (REPO / "docs" / "passes.md").read_text()


def test_a_pass_laid_out_by_hand_is_a_pass_without_pass_json(campaign, tmp_path):
    """A rig's own pass leaves pre/, poses.csv and post/ (scan --out, track --log): the
    commands take that directory as a pass and write its pass.json when they record a
    difference or the variables."""
    pas = copy_campaign(campaign[0], tmp_path / "c") / "pass1"
    for name in ("pass.json", "aux.csv", "aux.png"):
        (pas / name).unlink()
    shutil.rmtree(pas / "diff")
    assert passes.laid_out(pas) and passes.input_kind(pas) == "pass"
    proc = run_cli("diff", str(pas))
    assert proc.returncode == 0, proc.stderr
    assert (pas / "diff" / "diff.png").stat().st_size > 0
    p = passes.read_pass(pas)  # now from the pass.json diff wrote
    assert (pas / "pass.json").is_file() and not p.stale("diff") and p.stale("aux")
    proc = run_cli("reprocess", str(pas), "--laser", str(pas.parent / "laser.json"), "--no-ply",
                   "--quiet")  # the laser is not recorded for a pass laid out by hand
    assert proc.returncode == 0, proc.stderr
    assert len(rows(pas / "aux.csv")) == len(rows(pas / "poses.csv"))
    assert not passes.read_pass(pas).stale("aux")
    lone = tmp_path / "lone"  # pre/ alone is not a pass
    (lone / "pre").mkdir(parents=True)
    shutil.copy(pas / "pre" / "manifest.json", lone / "pre" / "manifest.json")
    proc = run_cli("reprocess", str(lone))
    assert_one_line_error(proc, str(lone), "no pre/ and post/ scan directories")
