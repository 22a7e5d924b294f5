"""The cache of synthetic data sets, and how the synth modules depend on one another."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dozervision.synth.store import cache_root, cached, source_digest, write_png

PRODUCER = "dozervision.synth.datasets"


def test_cached_builds_once_per_key_and_never_leaves_a_half_built_set(tmp_path, monkeypatch):
    monkeypatch.setenv("DOZERVISION_CACHE", str(tmp_path))
    builds = []

    def build(out):
        builds.append(out)
        write_png(out / "a.png", np.zeros((4, 5), np.uint8))
        (out / "truth.json").write_text("{}")

    first = cached("demo", {"seed": 1}, build, PRODUCER)
    assert first.parent == tmp_path and (first / "a.png").exists()
    assert cached("demo", {"seed": 1}, build, PRODUCER) == first and len(builds) == 1
    other = cached("demo", {"seed": 2}, build, PRODUCER)
    assert other != first and len(builds) == 2

    def broken(out):
        (out / "part.png").write_bytes(b"")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        cached("demo", {"seed": 3}, broken, PRODUCER)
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


def _write_package(root: Path, b_code: str) -> None:
    pkg = root / "probepkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(
        '"""Draws the set."""\n\ndef draw():\n    from probepkg import b\n    return b.level()\n')
    (pkg / "b.py").write_text(b_code)


@pytest.fixture
def probe_package(tmp_path, monkeypatch):
    """A package ``probepkg`` on sys.path: ``a`` imports ``b`` lazily, inside a function."""
    monkeypatch.syspath_prepend(str(tmp_path))
    _write_package(tmp_path, "def level():\n    return 90\n")
    source_digest.cache_clear()
    yield tmp_path
    source_digest.cache_clear()
    for name in [m for m in sys.modules if m.startswith("probepkg")]:
        del sys.modules[name]


def test_the_key_follows_the_code_of_every_module_the_producer_imports(probe_package):
    first = source_digest("probepkg.a")
    _write_package(probe_package, '"""Level."""\n\n# the grey level\ndef level():\n'
                   '    """Grey."""\n    return 90  # unchanged\n')
    source_digest.cache_clear()
    assert source_digest("probepkg.a") == first  # docstrings, comments and layout do not count
    _write_package(probe_package, "def level():\n    return 91\n")
    source_digest.cache_clear()
    assert source_digest("probepkg.a") != first  # a changed module imported lazily does


def test_a_producer_outside_the_package_counts_the_package_code_it_imports(probe_package):
    (probe_package / "probepkg" / "c.py").write_text(
        "from dozervision.synth.rigs import scan_camera\n")
    with_rigs = source_digest("probepkg.c")
    (probe_package / "probepkg" / "c.py").write_text("import json\n")
    source_digest.cache_clear()
    assert source_digest("probepkg.c") != with_rigs
    # the digest of a producer that imports rigs changes with rigs' code: it is in the graph
    from dozervision.synth import store

    graph = store._imported_names(
        ast.parse("from dozervision.synth.rigs import scan_camera"), "probepkg.c", False,
        frozenset({"probepkg", "dozervision"}))
    assert "dozervision.synth.rigs" in graph


def test_a_set_drawn_by_changed_code_is_rebuilt_and_replaces_the_old_one(
        probe_package, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("DOZERVISION_CACHE", str(cache))
    builds = []

    def build(out):
        builds.append(out)
        (out / "truth.json").write_text("{}")

    old = cached("probe", {"seed": 1}, build, "probepkg.a")
    other_params = cached("probe", {"seed": 2}, build, "probepkg.a")
    _write_package(probe_package, "def level():\n    return 91\n")
    source_digest.cache_clear()
    new = cached("probe", {"seed": 1}, build, "probepkg.a")
    assert new != old and len(builds) == 3
    assert not old.exists() and other_params.exists() and new.exists()
    assert cached("probe", {"seed": 1}, build, "probepkg.a") == new and len(builds) == 3


def test_the_real_producers_are_keyed_on_the_renderer_and_the_camera_model():
    """The scan key covers the modules it renders with, found through the imports."""
    from dozervision.synth import store

    names = set()
    todo = ["dozervision.synth.scan"]
    while todo:
        name = todo.pop()
        if name not in names:
            names.add(name)
            path = store._module_file(name)
            if path is not None:
                todo.extend(store._imported_names(ast.parse(path.read_text()), name,
                                                  path.name == "__init__.py",
                                                  frozenset({"dozervision"})))
    for needed in ("dozervision.synth.render", "dozervision.camera.model",
                   "dozervision.laser.plane", "dozervision.config", "dozervision.synth.rigs"):
        assert needed in names, needed
    assert source_digest("dozervision.synth.scan") != source_digest("dozervision.synth.tracking")


def test_the_tests_render_into_their_own_cache_and_subprocesses_inherit_it():
    home_cache = Path.home() / ".cache" / "dozervision"
    assert cache_root() != home_cache
    assert os.environ["DOZERVISION_CACHE"] == str(cache_root())
    out = subprocess.run(
        [sys.executable, "-c", "from dozervision.synth.store import cache_root; "
         "print(cache_root())"], capture_output=True, text=True, check=True).stdout.strip()
    assert out == str(cache_root())


def test_two_processes_asking_for_one_new_set_build_it_once(tmp_path):
    """Parallel test workers (and a demo beside the tests) share the cache: the second asker
    waits for the first builder instead of rendering the same set again."""
    script = (
        "import os, sys, time\n"
        "from pathlib import Path\n"
        "from dozervision.synth.store import cached\n"
        "def build(out):\n"
        "    (out / 'built_by').write_text(str(os.getpid()))\n"
        "    time.sleep(1.0)\n"
        "    (out / 'truth.json').write_text('{}')\n"
        "d = cached('twice', {'a': 1}, build, producer='dozervision.synth.store')\n"
        "print(os.getpid(), (d / 'built_by').read_text())\n"
    )
    env = {**os.environ, "DOZERVISION_CACHE": str(tmp_path)}
    procs = [subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=60)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    builders = {o[1] for o in outs}
    assert len(builders) == 1 and builders <= {o[0] for o in outs}
    left = [p.name for p in tmp_path.iterdir()]  # the set alone: no lock, no temporary
    assert len(left) == 1 and left[0].startswith("twice-")
