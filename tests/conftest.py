from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# the real image sets live beside the repository (../shared/data); the variable points elsewhere
SHARED_DATA = Path(os.environ.get("DOZERVISION_SHARED_DATA", REPO.parent / "shared" / "data"))
REAL_DATA = SHARED_DATA / "chessboard"


@pytest.fixture(scope="session")
def calib_set() -> Path:
    """20 synthetic views of a 9x6 / 30 mm board, reference tracking camera, noise sd 2."""
    from dozervision.synth.datasets import calibration_set

    return calibration_set(seed=1, n_views=20)


@pytest.fixture(scope="session")
def calib_truth(calib_set: Path) -> dict:
    return json.loads((calib_set / "truth.json").read_text())


@pytest.fixture(scope="session")
def floor_dir() -> Path:
    from dozervision.synth.datasets import floor_set

    return floor_set(seed=1, n_images=2)


@pytest.fixture(scope="session")
def path_set() -> Path:
    """The synthetic robot's path among the rig's floor texture (tracking scene ``path``)."""
    from dozervision.synth.tracking import tracking_set

    return tracking_set("path")


@pytest.fixture(scope="session")
def true_camera_file(path_set: Path, tmp_path_factory) -> Path:
    """The true tracking camera of :func:`path_set` as a camera file."""
    from dozervision.camera.files import camera_from_json, save_camera

    meta = json.loads((path_set / "truth.json").read_text())
    out = tmp_path_factory.mktemp("cam") / "tracking_camera.yaml"
    save_camera(camera_from_json(meta["camera"]), out)
    return out


def real_set(name: str) -> Path:
    path = REAL_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data {path} not present")
    return path


def run_cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m dozervision ARGS`` as a real subprocess."""
    env = dict(os.environ)
    return subprocess.run(
        [sys.executable, "-m", "dozervision", *args], capture_output=True, text=True,
        cwd=cwd, env=env, timeout=600,
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
