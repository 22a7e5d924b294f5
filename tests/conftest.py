from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import sys
import time
from collections.abc import Callable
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


def _mount_tmpfs(target: Path, options: str) -> bool:
    target.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(target)],
                          capture_output=True, text=True)
    return proc.returncode == 0


@pytest.fixture
def small_fs(tmp_path: Path):
    """A real, nearly full file system: a 256 KiB tmpfs (needs root and mount; skipped
    otherwise). Yields its mount point; fill it further with :func:`fill_fs`."""
    mnt = tmp_path / "small_fs"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "size=256k"):
        pytest.skip("a small tmpfs needs root and mount(8)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill_fs(mnt: Path, leave_bytes: int = 0) -> None:
    """Fill the file system of ``mnt`` until at most ``leave_bytes`` are free."""
    st = os.statvfs(mnt)
    free = st.f_bavail * st.f_frsize
    with open(mnt / ".filler", "wb") as fh:
        with contextlib.suppress(OSError):
            fh.write(b"\0" * max(0, free - leave_bytes))
            fh.flush()
            os.fsync(fh.fileno())


@pytest.fixture
def readonly_dir(tmp_path: Path):
    """A real read-only directory (a tmpfs remounted read-only, so that root cannot write it
    either). Yields (path, populate) where ``populate(name, data)`` puts a file there first."""
    mnt = tmp_path / "ro_fs"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "size=1m"):
        pytest.skip("a read-only tmpfs needs root and mount(8)")

    def make_readonly() -> None:
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True, capture_output=True)

    try:
        yield mnt, make_readonly
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.fixture
def char_device(tmp_path: Path) -> Path:
    """A character device node (like /dev/null: major 1, minor 3) made with mknod in a
    temporary directory (needs root; skipped otherwise)."""
    dev = tmp_path / "null"
    try:
        os.mknod(dev, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    except (PermissionError, OSError) as exc:
        pytest.skip(f"mknod: {exc}")
    return dev


def wait_until(cond: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    """Poll ``cond`` every 10 ms until it holds or ``timeout_s`` passes; its last value."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()
