"""``dozervision stripe`` as a real subprocess: CSV points against the rendered truth,
overlays, the channel rule on a colour frame, and one-line errors for bad input."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import SHARED_DATA, assert_one_line_error, run_cli
from test_stripe import Scene, render

from dozervision.laser.stripe_run import CSV_COLUMNS


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def grey_pair(tmp_path: Path) -> tuple[Path, Path, np.ndarray]:
    """A laser-on and a laser-off grey PNG of the exact stripe model, and the true v per
    column (NaN where occluded)."""
    on, off, truth = render(Scene(occluded=((200, 230),)), 3)
    cv2.imwrite(str(tmp_path / "on.png"), on)
    cv2.imwrite(str(tmp_path / "off.png"), off)
    return tmp_path / "on.png", tmp_path / "off.png", truth


def test_points_csv_and_overlay(grey_pair, tmp_path):
    on, off, truth = grey_pair
    out = tmp_path / "stripes.csv"
    (tmp_path / "ov").mkdir()
    proc = run_cli("stripe", str(on), "--laser-off", str(off), "-o", str(out),
                   "--overlay", str(tmp_path / "ov"))
    assert proc.returncode == 0, proc.stderr
    assert "on.png: " in proc.stdout and f"wrote {out}" in proc.stdout
    rows = _rows(out)
    assert list(rows[0]) == list(CSV_COLUMNS)
    assert {r["orientation"] for r in rows} == {"columns"}  # guessed: the stripe runs across
    lines = np.array([int(r["line"]) for r in rows])
    v = np.array([float(r["v_px"]) for r in rows])
    u = np.array([float(r["u_px"]) for r in rows])
    assert np.array_equal(u, lines)
    # one row per lit column, none where the stripe is occluded, each within 0.2 px
    lit = np.flatnonzero(np.isfinite(truth))
    assert len(rows) >= len(lit) - 4 and not np.isin(lines, np.arange(202, 228)).any()
    assert np.max(np.abs(v - truth[lines])) < 0.2
    assert {r["signal"] for r in rows} == {"grey"}
    assert all(r["saturated"] in ("0", "1") and r["ambiguous"] in ("0", "1") for r in rows)
    ov = cv2.imread(str(tmp_path / "ov" / "on_stripe.png"))
    assert ov.shape == (200, 320, 3)
    green = (ov[..., 1] == 255) & (ov[..., 0] == 0) & (ov[..., 2] == 0)
    assert green[np.round(v).astype(int), lines].mean() > 0.95


def test_colour_frame_red_laser(tmp_path):
    """A red line on a grey-textured scene: found by ``auto`` (with and without the
    laser-off frame) and ``red``; in ``blue``, laser-off subtracted, there is nothing."""
    on, off, truth = render(Scene(amplitude=90.0), 4)
    amb = off.astype(np.float32)
    beam = np.clip(on.astype(np.float32) - amb, 0, None)
    cv2.imwrite(str(tmp_path / "red.png"),
                np.dstack([amb, amb, amb + beam]).clip(0, 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "off.png"), np.dstack([off] * 3))
    with_off = ("--laser-off", str(tmp_path / "off.png"))
    for channel, extra in (("auto", ()), ("auto", with_off), ("red", with_off)):
        out = tmp_path / f"{channel}.csv"
        proc = run_cli("stripe", str(tmp_path / "red.png"), "--channel", channel, *extra,
                       "-o", str(out))
        assert proc.returncode == 0, proc.stderr
        rows = _rows(out)
        lines = np.array([int(r["line"]) for r in rows])
        v = np.array([float(r["v_px"]) for r in rows])
        assert len(rows) >= 0.95 * 320 and np.median(np.abs(v - truth[lines])) < 0.3
        assert channel == "red" or {r["signal"] for r in rows} <= {"grey", "red-excess", "red"}
    out = tmp_path / "blue.csv"
    proc = run_cli("stripe", str(tmp_path / "red.png"), "--channel", "blue", *with_off,
                   "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert len(_rows(out)) < 0.05 * 320


def test_bad_inputs_are_one_line(grey_pair, tmp_path):
    on, off, _ = grey_pair
    out = str(tmp_path / "s.csv")
    assert_one_line_error(run_cli("stripe", str(tmp_path / "nope.png"), "-o", out), "nope.png")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 10), np.uint8))
    assert_one_line_error(run_cli("stripe", str(on), "--laser-off", str(small), "-o", out),
                          "small.png", "one camera")
    assert_one_line_error(run_cli("stripe", str(on), "--channel", "red", "-o", out),
                          "on.png", "grey image")
    assert_one_line_error(run_cli("stripe", str(on), "-o", out, "--overlay",
                                  str(tmp_path / "missing")), "missing")
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert_one_line_error(run_cli("stripe", str(bad), "-o", out), "bad.png")
    assert_one_line_error(run_cli("stripe", str(on), "-o", str(tmp_path)), str(tmp_path))
    assert_one_line_error(run_cli("stripe", str(on), "-o", str(on)), "input")
    assert_one_line_error(run_cli("stripe", str(on), "--orientation", "diagonal", "-o", out),
                          "orientation")
    assert not (tmp_path / "s.csv").exists()


@pytest.mark.realdata
def test_real_images(tmp_path):
    data = SHARED_DATA / "laser_real"
    if not (data / "webcam_14.png").is_file():
        pytest.skip(f"real data {data} not present")
    out = tmp_path / "s.csv"
    proc = run_cli("stripe", str(data / "webcam_14.png"), str(data / "webcam_1.png"),
                   "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    rows = _rows(out)
    per = {name: [r for r in rows if r["file"] == name] for name in ("webcam_14.png",
                                                                     "webcam_1.png")}
    # webcam_14: the stripe is visible on rows 30-765, near column 301-305
    u = np.array([float(r["u_px"]) for r in per["webcam_14.png"]])
    assert len(u) >= 720 and np.all(np.abs(u - 303) < 12)
    assert {r["orientation"] for r in rows} == {"rows"}
    assert 450 <= len(per["webcam_1.png"]) <= 560
