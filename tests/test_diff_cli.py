"""``dozervision diff`` as a user runs it: real subprocesses, real files, one-line errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from conftest import assert_one_line_error, fill_fs, run_cli

from dozervision.errors import UserError
from dozervision.laser.height_diff import diff_height_maps
from dozervision.laser.heightmap import GridSpec, HeightMap
from dozervision.laser.heightmap_files import save_npz


def box_map(grid: GridSpec, height_mm: float, box: tuple[float, float, float, float],
            unknown_x_from: float | None = None) -> HeightMap:
    """A floor at 0 with a flat box of ``height_mm`` over box = (x0, x1, y0, y1), mm."""
    xs, ys = np.meshgrid(grid.x_mm, grid.y_mm)
    x0, x1, y0, y1 = box
    h = np.where((xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1), height_mm, 0.0)
    if unknown_x_from is not None:
        h[xs >= unknown_x_from] = np.nan
    count = np.isfinite(h).astype(np.int64) * 3
    return HeightMap(h, grid.x_mm, grid.y_mm, count, np.zeros(h.shape, bool), grid.cell_mm)


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    d = tmp_path_factory.mktemp("scans")
    grid = GridSpec(0.0, -500.0, 600, 250, 2.0)
    # a 20 mm pile over 300 x 100 mm lowered to 15 mm; after the pass X >= 1100 is unknown
    # (outside the pile): 150 cm^3 removed, nothing added
    save_npz(box_map(grid, 20.0, (200, 500, -300, -200)), d / "pre.npz")
    save_npz(box_map(grid, 15.0, (200, 500, -300, -200), unknown_x_from=1100), d / "post.npz")
    save_npz(box_map(GridSpec(0.0, -500.0, 400, 167, 3.0), 15.0, (200, 500, -300, -200)),
             d / "coarse.npz")
    np.savez(d / "other.npz", image=np.zeros((4, 4)))
    return d


def test_diff_prints_volumes_and_writes_the_picture(scans, tmp_path):
    out = tmp_path / "out"
    proc = run_cli("diff", str(scans / "pre.npz"), str(scans / "post.npz"), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "removed 150.00 cm^3 (7500 cells lowered, up to 5.00 mm)" in text
    assert "added   0.00 cm^3" in text
    assert "net     -150.00 cm^3" in text
    assert "compared 137500 cells known in both (91.7 % of the grid" in text
    for name in ("diff.png", "diff_mean_height.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[1] > 800, name
        assert f"wrote {out / name}" in text


def test_diff_json_and_default_output_beside_post(scans, tmp_path):
    pre, post = tmp_path / "a.npz", tmp_path / "b.npz"
    pre.write_bytes((scans / "pre.npz").read_bytes())
    post.write_bytes((scans / "post.npz").read_bytes())
    # swapped: the pile grows back, 150 cm^3 added
    proc = run_cli("diff", str(post), str(pre), "--json", "--threshold", "0.5")
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)
    assert s["added_cm3"] == pytest.approx(150.0) and s["removed_cm3"] == 0.0
    assert s["net_cm3"] == pytest.approx(150.0) and s["threshold_mm"] == 0.5
    assert s["cells_compared"] == 137500 and s["cell_mm"] == 2.0
    assert s["post_measured_fraction"] == 1.0
    assert (tmp_path / "diff.png").is_file() and s["pictures"][0] == str(tmp_path / "diff.png")
    proc = run_cli("diff", str(pre), str(post), "--json", "--no-picture")
    assert proc.returncode == 0 and json.loads(proc.stdout)["pictures"] == []


def test_diff_errors_are_one_line(scans, tmp_path):
    pre, post = str(scans / "pre.npz"), str(scans / "post.npz")
    missing = str(tmp_path / "nope.npz")
    assert_one_line_error(run_cli("diff", pre, missing), missing, "not found")
    other = str(scans / "other.npz")
    assert_one_line_error(run_cli("diff", other, post), other, "not a height map")
    text = tmp_path / "text.npz"
    text.write_text("hello\n")
    proc = run_cli("diff", pre, str(text))
    assert_one_line_error(proc, str(text), "not a height map", "it is a text file")
    assert "allow_pickle" not in proc.stderr
    objects = tmp_path / "objects.npz"
    np.savez(objects, height_mm=np.array([{"a": 1}], dtype=object))
    proc = run_cli("diff", pre, str(objects))
    assert_one_line_error(proc, str(objects), "it holds Python objects, not arrays of numbers")
    assert "allow_pickle" not in proc.stderr
    coarse = str(scans / "coarse.npz")
    assert_one_line_error(run_cli("diff", pre, coarse), pre, coarse, "different grids",
                          "cell 2 mm vs 3 mm")
    bad = run_cli("diff", pre, post, "--threshold", "-1")  # argparse: usage, then the error
    assert bad.returncode == 2
    assert "--threshold: expected a height in mm >= 0" in bad.stderr.splitlines()[-1]


def test_diff_with_no_cell_known_in_both(tmp_path):
    grid = GridSpec(0.0, 0.0, 10, 10, 2.0)
    a = box_map(grid, 1.0, (0, 20, 0, 20), unknown_x_from=10)
    h = np.where(np.isnan(a.height_mm), 2.0, np.nan)
    b = HeightMap(h, grid.x_mm, grid.y_mm, np.isfinite(h).astype(np.int64),
                  np.zeros(h.shape, bool), 2.0)
    save_npz(a, tmp_path / "a.npz")
    save_npz(b, tmp_path / "b.npz")
    assert_one_line_error(run_cli("diff", str(tmp_path / "a.npz"), str(tmp_path / "b.npz")),
                          "no cell is known in both")


def test_filled_cells_are_compared_unless_measured_only(scans, tmp_path):
    """Bridged cells (flagged filled) count by default; --measured-only leaves them out."""
    grid = GridSpec(0.0, -500.0, 600, 250, 2.0)
    pre = box_map(grid, 20.0, (200, 500, -300, -200))
    filled = np.zeros(pre.shape, bool)
    filled[:, 1::2] = True  # every other column of cells lies between two stripes
    pre = HeightMap(pre.height_mm, grid.x_mm, grid.y_mm, np.where(filled, 0, pre.count), filled,
                    2.0)
    save_npz(pre, tmp_path / "pre.npz")
    post = str(scans / "post.npz")
    both = run_cli("diff", str(tmp_path / "pre.npz"), post, "--json", "--no-picture")
    assert both.returncode == 0, both.stderr
    s = json.loads(both.stdout)
    assert s["cells_compared"] == 137500 and s["removed_cm3"] == pytest.approx(150.0)
    assert s["compared_filled_fraction"] == pytest.approx(0.5) and not s["measured_only"]
    only = run_cli("diff", str(tmp_path / "pre.npz"), post, "--json", "--no-picture",
                   "--measured-only")
    s = json.loads(only.stdout)
    assert s["cells_compared"] == 137500 // 2 and s["removed_cm3"] == pytest.approx(75.0)
    text = run_cli("diff", str(tmp_path / "pre.npz"), post, "--no-picture").stdout
    assert "cells known in both" in text and "50 % of them filled in either map" in text


def test_diff_height_maps_in_process(scans, tmp_path):
    d = diff_height_maps(scans / "pre.npz", scans / "post.npz", picture_dir=tmp_path)
    assert d.change.removed_cm3 == pytest.approx(150.0) and d.change.added_cm3 == 0.0
    assert d.change.cells_compared == 137500 and not d.measured_only
    assert d.pictures == (tmp_path / "diff.png", tmp_path / "diff_mean_height.png")
    assert all(p.is_file() for p in d.pictures)
    s = d.as_dict()
    assert s["pictures"] == [str(p) for p in d.pictures] and s["pre_measured_fraction"] == 1.0
    assert s["removed_cm3"] == d.change.removed_cm3 and s["pre"] == str(scans / "pre.npz")
    quiet = diff_height_maps(scans / "post.npz", scans / "pre.npz", threshold_mm=6.0,
                             pictures=False)
    assert quiet.pictures == () and quiet.change.added_cm3 == 0.0  # 5 mm changes <= 6 mm
    with pytest.raises(UserError, match="different grids"):
        diff_height_maps(scans / "pre.npz", scans / "coarse.npz", pictures=False)


def _pictures(d):
    return {n: (d / n).read_bytes() for n in ("diff.png", "diff_mean_height.png")}


def test_pictures_on_a_read_only_directory(scans, readonly_dir):
    mnt, make_readonly = readonly_dir
    pre, post = str(scans / "pre.npz"), str(scans / "post.npz")
    assert run_cli("diff", pre, post, "-o", str(mnt)).returncode == 0
    old = _pictures(mnt)
    make_readonly()
    proc = run_cli("diff", pre, post, "-o", str(mnt), "--threshold", "1")
    assert_one_line_error(proc, str(mnt / "diff.png"), "not writable")
    assert proc.stdout == "" and _pictures(mnt) == old  # checked before the comparison
    assert run_cli("diff", pre, post, "-o", str(mnt), "--no-picture").returncode == 0


def test_pictures_on_a_full_disk(scans, small_fs):
    pre, post = str(scans / "pre.npz"), str(scans / "post.npz")
    assert run_cli("diff", pre, post, "-o", str(small_fs)).returncode == 0
    old = _pictures(small_fs)
    fill_fs(small_fs, leave_bytes=4096)
    proc = run_cli("diff", pre, post, "-o", str(small_fs), "--threshold", "1")
    assert_one_line_error(proc, str(small_fs), "no space left on the device")
    assert _pictures(small_fs) == old
    assert sorted(p.name for p in small_fs.iterdir()) == [
        ".filler", "diff.png", "diff_mean_height.png"]


def test_pictures_directory_that_is_a_file_or_an_input(scans, tmp_path):
    pre, post = str(scans / "pre.npz"), str(scans / "post.npz")
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    assert_one_line_error(run_cli("diff", pre, post, "-o", str(a_file)), str(a_file),
                          "not a directory")
    maps = tmp_path / "maps"
    maps.mkdir()
    (maps / "diff.png").write_bytes((scans / "post.npz").read_bytes())
    assert_one_line_error(run_cli("diff", pre, str(maps / "diff.png"), "-o", str(maps)),
                          str(maps / "diff.png"), "is also an input")
    new = tmp_path / "new" / "pass3"  # a directory that does not exist yet is made
    assert run_cli("diff", pre, post, "-o", str(new)).returncode == 0
    assert (new / "diff.png").is_file()


def test_align_on_an_exact_floor_changes_nothing(scans, tmp_path):
    """Both floors at exactly 0: the alignment is the identity and the volumes stay."""
    proc = run_cli("diff", str(scans / "pre.npz"), str(scans / "post.npz"), "--align",
                   "-o", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "removed 150.00 cm^3 (7500 cells lowered, up to 5.00 mm)" in proc.stdout
    assert "bare-floor cells: lifted +0.00 mm, tilted 0.000 deg" in proc.stdout
    s = json.loads(run_cli("diff", str(scans / "pre.npz"), str(scans / "post.npz"), "--align",
                           "--json", "--no-picture").stdout)
    assert np.allclose(s["alignment"]["transform"], np.eye(4), atol=1e-9)
    assert s["alignment"]["after_rms_mm"] < 1e-9
    assert json.loads(run_cli("diff", str(scans / "pre.npz"), str(scans / "post.npz"),
                              "--json", "--no-picture").stdout)["alignment"] is None
