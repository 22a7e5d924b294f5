"""Scans' point clouds through open3d: outlier removal, cloud.ply, floor alignment, view.

The figures (``python tests/test_cloud.py`` prints them) use the synthetic rig's full scans
(:func:`dozervision.synth.scan.scan_set`) reprocessed with the true camera and laser, and scans
taken with a bumped scan camera (:mod:`bumped_scan`: moved 3, -2, 2 mm and turned 0.3 and
0.2 deg, processed with the calibrated camera). Heights are scored as in
``tests/test_scan_heightmap.py`` (:func:`dozervision.synth.evaluate.heightmap_errors`),
volumes against :func:`dozervision.synth.evaluate.true_volume_cm3` of the compared cells.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from bumped_scan import bumped_scan_set
from conftest import assert_one_line_error, run_cli
from test_reprocess_cli import BEAM_FRAMES, link_scan, truth_args

from dozervision.laser.cloud import (
    align_on_floor,
    apply_alignment,
    floor_cells,
    inlier_mask,
    load_view_cloud,
)
from dozervision.laser.heightmap import GridSpec, HeightMap, volume_change
from dozervision.laser.heightmap_files import load_npz, save_npz
from dozervision.synth.evaluate import heightmap_errors, true_volume_cm3
from dozervision.synth.scan import read_scan_truth, scan_set

# --------------------------------------------------------------------------------------------
# Pure functions on made-up clouds and maps


def test_inlier_mask_drops_isolated_points():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 100, (4000, 2))
    floor = np.column_stack([xy, rng.normal(0, 0.05, 4000)])
    stray = np.array([[50.0, 50.0, 30.0], [10.0, 80.0, -25.0], [70.0, 20.0, 15.0]])
    keep = inlier_mask(np.vstack([floor, stray]))
    assert not keep[-3:].any()
    assert keep[:-3].mean() > 0.9
    assert inlier_mask(stray).all()  # too few points to judge: all kept


def _map(grid: GridSpec, h: np.ndarray) -> HeightMap:
    count = np.isfinite(h).astype(np.int64)
    return HeightMap(h, grid.x_mm, grid.y_mm, count, np.zeros(h.shape, bool), grid.cell_mm)


def _box_scene():
    """PRE: a 20 mm box on a flat floor; POST: the box lowered to 5 mm, seen from a bumped
    camera as the floor 3 mm low and tilted 0.1 deg about X and 0.05 deg about Y."""
    grid = GridSpec(0.0, -500.0, 300, 125, 4.0)
    xs, ys = np.meshgrid(grid.x_mm, grid.y_mm)
    box = (xs > 300) & (xs < 700) & (ys > -350) & (ys < -150)
    pre = np.where(box, 20.0, 0.0)
    post = np.where(box, 5.0, 0.0)
    bump = -3.0 + np.tan(np.radians(0.05)) * (xs - 600) + np.tan(np.radians(0.1)) * (ys + 250)
    rng = np.random.default_rng(2)
    noise = rng.normal(0, 0.05, xs.shape)
    return grid, _map(grid, pre + noise), _map(grid, post + bump + noise[::-1]), box


def test_floor_cells_leave_out_the_material_and_its_edge():
    grid, pre, post, box = _box_scene()
    mask, offset = floor_cells(pre, post)
    assert offset == pytest.approx(-3.0, abs=0.3)
    from scipy import ndimage

    # the box's cells and those whose centres lie within 10 mm of one of them
    near = ndimage.distance_transform_edt(~box) * grid.cell_mm <= 10.0
    assert not (mask & near).any()
    assert mask.sum() > 0.8 * (~near).sum()


def test_alignment_on_the_floor_recovers_the_volume():
    """The bump alone would add 3 mm x 0.6 m^2 of false change; aligned, the box's 15 mm over
    its 40 x 20 cm comes back within 1 %."""
    grid, pre, post, box = _box_scene()
    true_cm3 = box.sum() * grid.cell_mm**2 * 15.0 / 1000.0
    raw = volume_change(pre, post)
    assert raw.removed_cm3 > true_cm3 + 1500
    a = align_on_floor(pre, post)
    assert a.before_rms_mm > 2.5 and a.after_rms_mm < 0.1
    assert a.tilt_deg == pytest.approx(np.hypot(0.1, 0.05), abs=0.01)
    vc = volume_change(pre, apply_alignment(post, a))
    assert vc.net_cm3 == pytest.approx(-true_cm3, rel=0.01)
    # nothing to align on: one line
    covered = _map(grid, np.full(pre.shape, 20.0))
    with pytest.raises(Exception, match="bare-floor cells known in both maps"):
        align_on_floor(covered, post)


# --------------------------------------------------------------------------------------------
# reprocess: cloud.ply by open3d, outlier removal


@pytest.fixture(scope="module")
def beams10():
    return scan_set("beams", frames=BEAM_FRAMES)


def test_cloud_ply_is_open3d_s_and_lies_on_the_true_surface(beams10, tmp_path):
    import open3d as o3d

    scan = link_scan(beams10, tmp_path / "scan")
    proc = run_cli("reprocess", str(scan), *truth_args(beams10), "--jobs", "1")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((scan / "reprocess.json").read_text())
    pcd = o3d.io.read_point_cloud(str(scan / "cloud.ply"))
    pts = np.asarray(pcd.points)
    assert len(pts) == rep["cloud_points"] == rep["points"] > 7000
    assert pcd.has_colors()
    truth = read_scan_truth(beams10)
    err = pts[:, 2] - truth.height_at(pts[:, 0], pts[:, 1])
    assert np.nanmedian(np.abs(err)) < 0.1
    assert rep["outliers_removed"] is None and rep["inputs"]["remove_outliers"] is False
    # `view --info` reads it back (no window)
    info = run_cli("view", str(scan / "cloud.ply"), "--info")
    assert info.returncode == 0, info.stderr
    assert f"{len(pts)} points" in info.stdout
    hm_info = run_cli("view", str(scan / "heightmap.npz"), "--info")
    n_known = int(np.isfinite(load_npz(scan / "heightmap.npz").height_mm).sum())
    assert hm_info.returncode == 0 and f"{n_known} points" in hm_info.stdout


def test_remove_outliers_on_the_command_line(beams10, tmp_path):
    """The summary and the report count what was removed; the cloud holds the rest, and the
    cells lose the stray points at the beams' edges (10 frames)."""
    scan = link_scan(beams10, tmp_path / "scan")
    out = tmp_path / "out"
    plain = run_cli("reprocess", str(scan), *truth_args(beams10), "--jobs", "2", "-o",
                    str(out / "plain"))
    proc = run_cli("reprocess", str(scan), *truth_args(beams10), "--jobs", "2", "-o",
                   str(out / "sor"), "--remove-outliers")
    assert plain.returncode == 0 and proc.returncode == 0, proc.stderr
    rep = json.loads((out / "sor" / "scan" / "reprocess.json").read_text())
    n = rep["outliers_removed"]
    assert n > 0 and f"[{n} outlier points removed]" in proc.stdout
    assert rep["inputs"]["remove_outliers"] is True
    assert rep["cloud_points"] == rep["points"] - n == rep["points_gridded"] \
        + rep["points_outside_grid"]
    truth = read_scan_truth(beams10)
    errs = []
    for d in ("plain", "sor"):
        hm = load_npz(out / d / "scan" / "heightmap.npz")
        xs, ys = hm.centres()
        m = hm.measured
        errs.append(np.percentile(np.abs(hm.height_mm[m] - truth.height_at(xs[m], ys[m])), 99))
    assert errs[1] < errs[0], errs


def _reprocess(scan, out, *, remove_outliers: bool):
    """``reprocess`` in this process with the true camera and laser: (report, height map)."""
    from dozervision.laser import scan_pipeline as sp

    truth = scan / "truth"
    opts = sp.ReprocessOptions(output=out, camera=truth / "scan_camera.yaml",
                               laser=scan_set("pile") / "truth" / "laser.json", jobs=2,
                               ply=False, remove_outliers=remove_outliers, force=True)
    done = [e for e in sp.reprocess_scans([scan], opts) if isinstance(e, sp.ScanDone)]
    return done[0].report, load_npz(done[0].out / "heightmap.npz")


def outlier_figures(tmp_path) -> dict:
    """{scene: (errors without, errors with, points removed)} of the full pile and beam
    scans."""
    out = {}
    for scene in ("pile", "beams"):
        d = scan_set(scene)
        truth = read_scan_truth(d)
        _, plain = _reprocess(d, tmp_path / "plain", remove_outliers=False)
        rep, clean = _reprocess(d, tmp_path / "sor", remove_outliers=True)
        out[scene] = (heightmap_errors(plain, truth), heightmap_errors(clean, truth),
                      rep["outliers_removed"])
    return out


@pytest.mark.slow
def test_outlier_removal_helps_at_edges_not_on_the_pile(tmp_path):
    """Why ``--remove-outliers`` is off by default: on the stone pile the all-cell error drops
    by under 5 % while the scanned area with a height shrinks by over 2 points (below the
    95 % the rig needs: the stripes' points on stones go, and with them the bridges); on the
    beams it removes the stray points between a beam's top and the floor at its edges."""
    f = outlier_figures(tmp_path)
    plain, clean, removed = f["pile"]
    assert removed > 1000
    assert 0 <= plain.mae_all_mm - clean.mae_all_mm < 0.05 * plain.mae_all_mm, f["pile"]
    assert clean.known < plain.known - 0.02 and clean.known < 0.95 <= plain.known, f["pile"]
    plain, clean, removed = f["beams"]
    assert clean.mae_all_mm < 0.5 * plain.mae_all_mm, f["beams"]
    assert clean.p99_mm < 0.1 * plain.p99_mm, f["beams"]


# --------------------------------------------------------------------------------------------
# diff --align after a camera bump


@pytest.fixture(scope="module")
def bump_maps(tmp_path_factory):
    """Height maps (npz paths) of the pile, the bare floor, and the floor and the pile taken
    with the bumped camera, all processed with the calibrated camera."""
    out = tmp_path_factory.mktemp("bump")
    maps = {}
    for name, d in (("pile", scan_set("pile")), ("floor", scan_set("floor")),
                    ("bumped_floor", bumped_scan_set("floor")),
                    ("bumped_pile", bumped_scan_set("pile"))):
        _reprocess(d, out / name, remove_outliers=False)
        maps[name] = out / name / d.name / "heightmap.npz"
    return maps


def bump_figures(maps) -> dict:
    """{case: (true cm^3, without alignment, with)} for PRE = the pile and POST = the floor
    (the whole pile removed) or the pile again (nothing moved), unbumped and bumped; the
    volumes are the net change (post - pre, cm^3)."""
    from dozervision.laser.height_diff import diff_height_maps

    truth = read_scan_truth(scan_set("pile"))
    pre = load_npz(maps["pile"])
    rows = {}
    for post in ("floor", "bumped_floor", "bumped_pile"):
        raw = diff_height_maps(maps["pile"], maps[post], pictures=False)
        al = diff_height_maps(maps["pile"], maps[post], pictures=False, align=True)
        both = pre.known & raw.post.known
        true = 0.0 if post.endswith("pile") else -true_volume_cm3(truth, pre, both)
        rows[post] = (true, raw.change.net_cm3, al.change.net_cm3, al.alignment)
    return rows


@pytest.mark.slow
def test_alignment_undoes_a_camera_bump(bump_maps):
    rows = bump_figures(bump_maps)
    true, raw, aligned, a = rows["bumped_floor"]
    assert true < -4000
    assert abs(raw - true) > 0.3 * abs(true)  # the bumped floor reads ~3.5 mm low
    assert abs(aligned - true) < 0.04 * abs(true)
    assert a.before_rms_mm > 2.5 and a.after_rms_mm < 0.3
    true, raw, aligned, _ = rows["floor"]  # no bump: the alignment changes nothing
    assert abs(aligned - raw) < 0.001 * abs(raw)
    _, raw, aligned, _ = rows["bumped_pile"]  # nothing moved: the change is noise once aligned
    assert abs(raw) > 1500 and abs(aligned) < 0.05 * abs(raw)


@pytest.mark.slow
def test_diff_align_on_the_command_line(bump_maps, tmp_path):
    pre, post = str(bump_maps["pile"]), str(bump_maps["bumped_floor"])
    proc = run_cli("diff", pre, post, "--align", "--json", "--no-picture")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["alignment"]["floor_cells"] > 20000
    assert 2.5 < s["alignment"]["lift_mm"] < 4.0  # the bumped floor reads ~3.5 mm low
    text = run_cli("diff", pre, post, "--align", "-o", str(tmp_path)).stdout
    assert "aligned post on " in text and "bare-floor cells: lifted +3." in text
    # a pair with no bare floor in common: one line
    grid = GridSpec(0.0, -500.0, 60, 25, 20.0)
    full = _map(grid, np.full((25, 60), 20.0))
    save_npz(full, tmp_path / "a.npz")
    save_npz(full, tmp_path / "b.npz")
    assert_one_line_error(run_cli("diff", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"),
                                  "--align"), "a.npz", "b.npz", "nothing to align on")


# --------------------------------------------------------------------------------------------
# view


def test_view_errors_are_one_line(tmp_path):
    missing = tmp_path / "nope.ply"
    assert_one_line_error(run_cli("view", str(missing)), str(missing), "not found")
    text = tmp_path / "notes.ply"
    text.write_text("hello\n")
    assert_one_line_error(run_cli("view", str(text)), str(text), "not a PLY file")
    short = tmp_path / "short.ply"
    short.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\n"
                      b"property double x\nproperty double y\nproperty double z\nend_header\n"
                      + b"\0" * 100)
    proc = run_cli("view", str(short))
    assert_one_line_error(proc, str(short), "cut short", "announces 1000 points of 24 bytes")
    other = tmp_path / "picture.png"
    other.write_bytes(b"\x89PNG\r\n")
    assert_one_line_error(run_cli("view", str(other)), str(other),
                          "expected a .ply point cloud or a .npz height map")
    npz = tmp_path / "other.npz"
    np.savez(npz, image=np.zeros((4, 4)))
    assert_one_line_error(run_cli("view", str(npz)), str(npz), "not a height map")


def test_view_without_a_display_says_so(tmp_path):
    grid = GridSpec(0.0, 0.0, 10, 10, 2.0)
    save_npz(_map(grid, np.zeros((10, 10))), tmp_path / "hm.npz")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-m", "dozervision", "view", str(tmp_path / "hm.npz")],
                          capture_output=True, text=True, env=env, timeout=120)
    assert_one_line_error(proc, "no display to open the viewer on")
    assert load_view_cloud(tmp_path / "hm.npz").points_mm.shape == (100, 3)


if __name__ == "__main__":
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        for scene, (a, b, n) in outlier_figures(Path(tmp)).items():
            print(f"{scene}: {n} points removed; all-cell MAE {a.mae_all_mm:.4f} -> "
                  f"{b.mae_all_mm:.4f} mm, p99 {a.p99_mm:.3f} -> {b.p99_mm:.3f} mm, known "
                  f"{a.known:.4f} -> {b.known:.4f}")
        maps = {}
        for name, d in (("pile", scan_set("pile")), ("floor", scan_set("floor")),
                        ("bumped_floor", bumped_scan_set("floor")),
                        ("bumped_pile", bumped_scan_set("pile"))):
            _reprocess(d, Path(tmp) / name, remove_outliers=False)
            maps[name] = Path(tmp) / name / d.name / "heightmap.npz"
        for post, (true, raw, al, a) in bump_figures(maps).items():
            print(f"pile -> {post}: true {true:.1f} cm^3, net {raw:.1f} ({raw - true:+.1f}), "
                  f"aligned {al:.1f} ({al - true:+.1f}); floor {a.floor_cells} cells, RMS "
                  f"{a.before_rms_mm:.2f} -> {a.after_rms_mm:.2f} mm, lift {a.lift_mm:+.2f} "
                  f"mm, tilt {a.tilt_deg:.3f} deg")
