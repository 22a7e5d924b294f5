"""`dozervision aux` as a real subprocess: aux.csv from a pose log and height maps, run again
on its own output, and one-line errors for bad inputs."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dozervision.config import DEFAULT_RIG_PATH
from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import save_npz
from dozervision.link.protocol import ProfileValid
from dozervision.tracking.poselog import COLUMNS, OPTIONAL_COLUMNS, PoseLogWriter, read_pose_log
from dozervision.tracking.tracker import FrameResult, Pose

NX, NY, CELL = 600, 250, 2.0


def run(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dozervision", "aux", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


def write_map(path: Path, height: np.ndarray) -> Path:
    x = (np.arange(NX) + 0.5) * CELL
    y = -500 + (np.arange(NY) + 0.5) * CELL
    count = np.where(np.isfinite(height), 1, 0)
    save_npz(HeightMap(height, x, y, count, np.zeros(height.shape, bool), CELL), path)
    return path


def pose(t: float, frame: int, x_b: float, y_b: float, heading: float) -> FrameResult:
    r = math.radians(heading)
    p = Pose(t, frame, x_b - 120 * math.cos(r), y_b - 120 * math.sin(r), x_b, y_b, heading,
             math.nan if frame == 0 else 10.0, x_b + 150 * math.cos(r))
    return FrameResult(t, frame, "tracked", p)


def write_log(path: Path, results: list[FrameResult]) -> Path:
    with PoseLogWriter(path) as w:
        for r in results:
            w.write(r)
    return path


@pytest.fixture
def inputs(tmp_path: Path) -> dict[str, Path]:
    X, _ = np.meshgrid((np.arange(NX) + 0.5) * CELL, np.zeros(NY))
    results = [pose(0.0, 0, 400.0, -250.0, 0.0), pose(0.0625, 1, 420.0, -250.0, 20.0),
               FrameResult(0.125, 2, "lost", None), pose(0.1875, 3, 1100.0, -250.0, 0.0)]
    return {"pre": write_map(tmp_path / "pre.npz", 5.0 + 0.01 * X),
            "post": write_map(tmp_path / "post.npz", np.full((NY, NX), 3.0)),
            "log": write_log(tmp_path / "poses.csv", results)}


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_aux_appends_the_variables_and_replaces_them_on_a_second_run(inputs, tmp_path):
    out = tmp_path / "aux.csv"
    p = run("--heightmap", inputs["pre"], "--poses", inputs["log"], "--post", inputs["post"],
            "-o", out)
    assert p.returncode == 0, p.stderr
    assert "4 rows, 3 with a pose" in p.stdout and f"wrote {out}" in p.stdout
    rows = read_csv(out)
    assert tuple(rows[0]) == COLUMNS + OPTIONAL_COLUMNS
    # heading 0 at x_b = 400: the plane 5 + 0.01 X is 9 under the blade, 10.5 at x_a = 550
    assert float(rows[0]["h_b_mm"]) == pytest.approx(9.0, abs=1e-3)
    assert float(rows[0]["h_a_mm"]) == pytest.approx(10.5, abs=1e-3)
    assert float(rows[0]["h_c_mm"]) == pytest.approx(5 + 0.01 * 280, abs=1e-3)
    assert float(rows[0]["h_dr_mm"]) == pytest.approx(0.0, abs=1e-3)
    assert int(rows[0]["flags"]) == 0x7F and float(rows[0]["known_min"]) == 1.0
    assert float(rows[1]["h_a_mm"]) == pytest.approx(5 + 0.01 * (420 + 150 * math.cos(
        math.radians(20))), abs=1e-3)
    assert float(rows[0]["z_b_mm"]) == 3.0 and float(rows[0]["z_c_mm"]) == 3.0
    lost = rows[2]
    assert lost["status"] == "lost" and lost["flags"] == "0"
    assert all(lost[c] == "" for c in OPTIONAL_COLUMNS if c != "flags")
    edge = rows[3]  # x_a = 1250 mm, past the removal edge at 1200 mm
    assert edge["h_a_mm"] == "" and edge["h_b_mm"] != ""
    assert int(edge["flags"]) & ProfileValid.H_A_PAST_EDGE
    assert [r.status for r in read_pose_log(out)] == ["tracked", "tracked", "lost", "tracked"]
    # again on its own output, without --post: the columns replaced, not duplicated
    again = tmp_path / "aux2.csv"
    p = run("--heightmap", inputs["pre"], "--poses", out, "-o", again)
    assert p.returncode == 0, p.stderr
    rows2 = read_csv(again)
    assert tuple(rows2[0]) == COLUMNS + OPTIONAL_COLUMNS[:9]
    assert [r["h_b_mm"] for r in rows2] == [r["h_b_mm"] for r in rows]


def test_thesis_regions_agree_at_heading_zero_and_differ_when_turned(inputs, tmp_path):
    rough = write_map(tmp_path / "rough.npz",
                      np.random.default_rng(2).normal(10, 2, (NY, NX)))
    a, b = tmp_path / "rot.csv", tmp_path / "thesis.csv"
    for out, form in ((a, "rotated"), (b, "thesis")):
        p = run("--heightmap", rough, "--poses", inputs["log"], "--regions", form, "-o", out)
        assert p.returncode == 0, p.stderr
    ra, rb = read_csv(a), read_csv(b)
    assert ra[0]["h_a_mm"] == rb[0]["h_a_mm"] and ra[0]["h_r_l_mm"] == rb[0]["h_r_l_mm"]
    assert abs(float(ra[1]["h_r_l_mm"]) - float(rb[1]["h_r_l_mm"])) > 1e-3  # heading 20 deg


def one_line_error(p: subprocess.CompletedProcess, *words: str) -> None:
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    for w in words:
        assert w in lines[0], lines[0]


def test_bad_inputs_are_one_line_errors(inputs, tmp_path):
    out = tmp_path / "aux.csv"
    bad_log = tmp_path / "bad.csv"
    bad_log.write_text("t_s,frame,x,y\n0,1,2,3\n")
    one_line_error(run("--heightmap", inputs["pre"], "--poses", bad_log, "-o", out),
                   str(bad_log), "not a pose log")
    short = tmp_path / "short.csv"
    short.write_text(inputs["log"].read_text().replace("0.062500,1,", "0.062500,1,1,", 1))
    one_line_error(run("--heightmap", inputs["pre"], "--poses", short, "-o", out),
                   f"{short}:3", "fields")
    text_map = tmp_path / "map.npz"
    text_map.write_text("hello\n")
    one_line_error(run("--heightmap", text_map, "--poses", inputs["log"], "-o", out),
                   str(text_map), "not a height map")
    far = write_log(tmp_path / "far.csv", [pose(0.0, 0, 5000.0, 3000.0, 0.0)])
    one_line_error(run("--heightmap", inputs["pre"], "--poses", far, "-o", out),
                   str(inputs["pre"]), "covers none of the poses")
    one_line_error(run("--heightmap", inputs["pre"], "--poses", inputs["log"], "-o",
                       inputs["log"]), str(inputs["log"]), "also an input")
    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_RIG_PATH.read_text().replace('blade_width = "200 mm"',
                                                        'blade_width = "0 mm"'))
    one_line_error(run("--heightmap", inputs["pre"], "--poses", inputs["log"], "--rig", rig,
                       "-o", out), str(rig), "blade_width")
    assert not out.exists()


def test_plot_and_the_exact_method(inputs, tmp_path):
    out, png = tmp_path / "aux.csv", tmp_path / "plots" / "aux.png"
    png.parent.mkdir()
    p = run("--heightmap", inputs["pre"], "--poses", inputs["log"], "--post", inputs["post"],
            "--method", "fast", "-o", out, "--plot", png)
    assert p.returncode == 0, p.stderr
    assert f"wrote {png}" in p.stdout
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > img.shape[1] * 0.7  # map above, curves below
    exact = tmp_path / "exact.csv"
    p = run("--heightmap", inputs["pre"], "--poses", inputs["log"], "--post", inputs["post"],
            "--method", "exact", "-o", exact)
    assert p.returncode == 0, p.stderr
    for a, b in zip(read_csv(exact), read_csv(out), strict=True):  # the same numbers
        assert a.keys() == b.keys()
        for key in a:
            assert (a[key] == b[key] or abs(float(a[key]) - float(b[key])) <= 1e-3), key
    # --plot over an input is refused before anything is written
    again = tmp_path / "again.csv"
    one_line_error(run("--heightmap", inputs["pre"], "--poses", inputs["log"], "-o", again,
                       "--plot", inputs["pre"]), str(inputs["pre"]), "also an input")
    assert not again.exists()


def test_the_removal_edge_is_the_rigs_x_max_not_the_maps_end(inputs, tmp_path):
    """The task space ends at [heightmap] x_max (the removal edge, mode 7): h_a with x_a past
    it is unknown with its own bit, though the map has heights there."""
    rig = tmp_path / "rig.toml"
    rig.write_text(DEFAULT_RIG_PATH.read_text().replace('x_max = "1200 mm"', 'x_max = "900 mm"'))
    log = write_log(tmp_path / "edge.csv", [pose(0.0, 1, 700.0, -250.0, 0.0),
                                            pose(0.0625, 2, 800.0, -250.0, 0.0),
                                            pose(0.125, 3, 800.0, -250.0, 89.0)])
    out = tmp_path / "aux.csv"
    p = run("--heightmap", inputs["pre"], "--poses", log, "--rig", rig, "-o", out)
    assert p.returncode == 0, p.stderr
    before, past, turned = read_csv(out)
    assert float(before["h_a_mm"]) == pytest.approx(5 + 0.01 * 850, abs=1e-3)  # x_a = 850
    assert int(before["flags"]) == 0x7F
    assert past["h_a_mm"] == "" and past["h_b_mm"] != ""  # x_a = 950 > 900
    assert int(past["flags"]) == (0x7F & ~ProfileValid.H_A) | ProfileValid.H_A_PAST_EDGE
    # heading 89 deg: x_a = 800 + 150 cos 89 deg = 802.6 mm, before the edge
    assert int(turned["flags"]) & ProfileValid.H_A and turned["h_a_mm"] != ""
