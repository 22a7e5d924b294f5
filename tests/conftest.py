from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import sys
import tempfile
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


def pytest_configure(config: pytest.Config) -> None:
    """The tests render into their own cache, set before anything renders and inherited by
    every CLI subprocess: ``$DOZERVISION_TEST_CACHE``, default ``.pytest_cache/d/dozervision-synth``
    (a temporary directory without pytest's cache), never the demo's ``~/.cache/dozervision``."""
    path = os.environ.get("DOZERVISION_TEST_CACHE")
    if not path:
        cache = getattr(config, "cache", None)
        path = (str(cache.mkdir("dozervision-synth")) if cache is not None
                else os.path.join(tempfile.gettempdir(), "dozervision-test-cache"))
    os.environ["DOZERVISION_CACHE"] = path


def calibrate_synthetic_camera(calib_dir: Path, floor_dir: Path, out: Path) -> Path:
    """A camera file calibrated like a user's: intrinsics from the chessboard views of
    ``calib_dir`` (a :func:`dozervision.synth.datasets.calibration_set`), then the floor pose
    from the board of ``floor_dir`` (a ``floor_set``), through the library's calibration runs.
    Written to ``out`` (a ``.yaml`` camera file); returns it."""
    from dozervision.camera.calibration_run import calibrate_floor_images, calibrate_images

    calib = json.loads((calib_dir / "truth.json").read_text())
    floor = json.loads((floor_dir / "truth.json").read_text())
    intrinsics = out.with_name(out.stem + "_intrinsics.yaml")
    calibrate_images([str(calib_dir / "view_*.png")], tuple(calib["pattern"]),
                     calib["square_mm"], intrinsics)
    calibrate_floor_images([str(floor_dir / f) for f in floor["files"]], intrinsics,
                           tuple(floor["pattern"]), floor["square_mm"], out)
    return out


@pytest.fixture(scope="session")
def calibrated_tracking_camera(calib_set: Path, floor_dir: Path, tmp_path_factory) -> Path:
    """The synthetic tracking camera as calibrated from its chessboard sets (not the truth)."""
    out = tmp_path_factory.mktemp("calibrated") / "tracking_camera.yaml"
    return calibrate_synthetic_camera(calib_set, floor_dir, out)


def calibrate_scan_camera(out: Path) -> Path:
    """The synthetic scan camera (1024x768) as calibrated from 20 chessboard views and two
    images of the floor board (cached sets), not the true camera the scans are drawn with;
    written to ``out``."""
    from dozervision.synth.datasets import calibration_set, floor_set
    from dozervision.synth.rigs import scan_camera

    calib = calibration_set(seed=3, n_views=20, camera=scan_camera(with_floor_pose=False),
                            distance_mm=(1300.0, 2000.0))
    floor = floor_set(seed=3, n_images=2, camera=scan_camera())
    return calibrate_synthetic_camera(calib, floor, out)


@pytest.fixture(scope="session")
def calibrated_scan_camera(tmp_path_factory) -> Path:
    """:func:`calibrate_scan_camera`'s camera file, once per session."""
    return calibrate_scan_camera(tmp_path_factory.mktemp("calibrated") / "scan_camera.yaml")


@pytest.fixture(scope="session")
def c_header_program(tmp_path_factory) -> Path:
    """tests/c/test_header.c built on include/dozervision_protocol.h, strict C11, under
    AddressSanitizer and UBSan (any error aborts it). Without a C compiler the C tests are
    skipped, except in CI (``$CI`` set, as ``.ci/run`` runs): there they fail."""
    import shutil

    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        if os.environ.get("CI"):
            pytest.fail("no C compiler (cc, gcc or clang) in CI: the C header is not tested")
        pytest.skip("no C compiler (cc)")
    exe = tmp_path_factory.mktemp("c") / "test_header"
    cmd = [cc, "-std=c11", "-Wall", "-Wextra", "-Werror", "-pedantic", "-g",
           "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer",
           f"-I{REPO / 'include'}", str(REPO / "tests" / "c" / "test_header.c"), "-o", str(exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return exe
