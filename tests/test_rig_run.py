"""The whole-rig run's pass directory between runs (``dozervision.synth.rig_run``); the run
itself is ``tests/test_demo.py -m slow``."""

from __future__ import annotations

from pathlib import Path

from conftest import assert_one_line_error, run_cli

from dozervision.synth.rig_run import PASS_ENTRIES, clear_pass


def test_a_previous_runs_pass_is_replaced(tmp_path: Path):
    """A second `make demo` into the same place: the old pass goes (the live scans would refuse
    its scans), an interrupted write's temporary file with it."""
    pas = tmp_path / "pass1"
    (pas / "pre").mkdir(parents=True)
    (pas / "pre" / "manifest.json").write_text("{}")
    for name in ("poses.csv", "pass.json", ".aux.0123abcd.tmp.csv"):
        (pas / name).write_text("x")
    clear_pass(pas)
    assert pas.is_dir() and not any(pas.iterdir())
    assert set(PASS_ENTRIES) >= {"pre", "poses.csv", "pass.json"}


def test_a_pass_directory_with_other_files_is_refused_before_any_work(tmp_path: Path):
    out = tmp_path / "demo"
    (out / "pass1").mkdir(parents=True)
    (out / "pass1" / "notes.txt").write_text("mine")
    proc = run_cli("demo", "--out", str(out))
    assert_one_line_error(proc, str(out / "pass1"), "notes.txt")
    assert (out / "pass1" / "notes.txt").read_text() == "mine"
    assert not (out / "tracking_camera.yaml").exists()  # nothing was calibrated
