"""The cache of synthetic data sets, and how the synth modules depend on one another."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from dozervision.synth.store import cached, write_png


def test_cached_builds_once_per_key_and_never_leaves_a_half_built_set(tmp_path, monkeypatch):
    monkeypatch.setenv("DOZERVISION_CACHE", str(tmp_path))
    builds = []

    def build(out):
        builds.append(out)
        write_png(out / "a.png", np.zeros((4, 5), np.uint8))
        (out / "truth.json").write_text("{}")

    first = cached("demo", {"seed": 1}, build)
    assert first.parent == tmp_path and (first / "a.png").exists()
    assert cached("demo", {"seed": 1}, build) == first and len(builds) == 1
    other = cached("demo", {"seed": 2}, build)
    assert other != first and len(builds) == 2

    def broken(out):
        (out / "part.png").write_bytes(b"")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        cached("demo", {"seed": 3}, broken)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, other.name])


def test_write_png_failure_is_an_oserror(tmp_path):
    with pytest.raises(OSError, match="cannot write"):
        write_png(tmp_path / "no" / "such" / "dir.png", np.zeros((2, 2), np.uint8))


def test_the_tracking_and_scan_scenes_do_not_import_the_chessboard_sets():
    """synth.tracking and synth.scan stand on render/store/camera.files, not on datasets."""
    code = ("import sys, dozervision.synth.tracking, dozervision.synth.scan; "
            "print(sorted(m for m in sys.modules if m.startswith('dozervision.synth.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert "dozervision.synth.datasets" not in out and "dozervision.synth.store" in out
