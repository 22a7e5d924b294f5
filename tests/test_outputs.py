"""dozervision.outputs on real file systems: a full tmpfs, a read-only mount, a device node."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from conftest import fill_fs

from dozervision.errors import UserError
from dozervision.outputs import (
    OutputSet,
    check_outputs,
    remove_stale_temporaries,
    temporary_path,
    write_bytes,
    write_text,
    write_with,
)


def leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name != ".filler")


def test_a_write_replaces_the_file_whole(tmp_path):
    target = tmp_path / "cam.yaml"
    target.write_text("old\n")
    os.chmod(target, 0o644)
    assert write_text(target, "new\n") == target
    assert target.read_text() == "new\n"
    assert leftovers(tmp_path) == ["cam.yaml"]
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~_umask()


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


def test_a_full_disk_is_one_line_and_keeps_the_old_file(small_fs):
    target = small_fs / "cam.yaml"
    target.write_text("the old calibration\n")
    fill_fs(small_fs)
    with pytest.raises(UserError) as info:
        write_bytes(target, b"x" * 100_000)
    assert str(info.value) == f"{target}: cannot write (no space left on the device)"
    assert target.read_text() == "the old calibration\n"
    assert leftovers(small_fs) == ["cam.yaml"]


def test_a_writer_that_fails_silently_is_caught_by_its_check(small_fs):
    target = small_fs / "report.png"
    target.write_bytes(b"old")

    def writer(tmp: Path) -> None:
        tmp.write_bytes(b"")  # a library that reports no error on a full disk

    def nonempty(tmp: Path) -> None:
        if tmp.stat().st_size == 0:
            raise UserError(f"{target}: the picture could not be written")

    with pytest.raises(UserError, match="could not be written"):
        write_with(target, writer, check=nonempty)
    assert target.read_bytes() == b"old" and leftovers(small_fs) == ["report.png"]


def test_a_read_only_directory_is_refused_before_the_work(readonly_dir):
    mnt, make_readonly = readonly_dir
    (mnt / "cam.yaml").write_text("old\n")
    make_readonly()
    with pytest.raises(UserError, match=r"cam\.yaml: the directory .* is not writable"):
        check_outputs([mnt / "cam.yaml"])
    with pytest.raises(UserError, match="read-only file system|not writable"):
        write_text(mnt / "cam.yaml", "new\n")
    assert (mnt / "cam.yaml").read_text() == "old\n"


def test_a_device_node_is_never_replaced(char_device):
    with pytest.raises(UserError, match="not a regular file"):
        check_outputs([char_device])
    with pytest.raises(UserError, match="not a regular file"):
        write_text(char_device, "x")
    assert stat.S_ISCHR(os.stat(char_device).st_mode)


def test_an_output_that_is_an_input_is_refused(tmp_path):
    view = tmp_path / "view_00.png"
    view.write_bytes(b"\x89PNG")
    link = tmp_path / "same.png"
    os.link(view, link)
    for out in (view, link, Path(os.path.relpath(view))):
        with pytest.raises(UserError, match="is also an input"):
            check_outputs([out], inputs=[view])
    check_outputs([tmp_path / "cam.yaml"], inputs=[view])  # a different file is fine


def test_directories_and_missing_parents_are_refused(tmp_path):
    with pytest.raises(UserError, match="is a directory"):
        check_outputs([tmp_path])
    with pytest.raises(UserError, match="does not exist"):
        check_outputs([tmp_path / "nope" / "cam.yaml"])
    with pytest.raises(UserError, match="two outputs"):
        check_outputs([tmp_path / "a", tmp_path / "a"])


def test_an_output_set_commits_all_or_nothing(tmp_path):
    (tmp_path / "heightmap.npz").write_bytes(b"old npz")
    with pytest.raises(RuntimeError):
        with OutputSet(tmp_path, last="heightmap.npz") as files:
            files.write_bytes("heightmap.png", b"png")
            files.write_bytes("heightmap.npz", b"new npz")
            raise RuntimeError("interrupted")
    assert leftovers(tmp_path) == ["heightmap.npz"]
    assert (tmp_path / "heightmap.npz").read_bytes() == b"old npz"

    with OutputSet(tmp_path, last="heightmap.npz") as files:
        files.write_bytes("heightmap.npz", b"new npz")
        files.write_text("report.json", "{}")
    assert leftovers(tmp_path) == ["heightmap.npz", "report.json"]
    assert (tmp_path / "heightmap.npz").read_bytes() == b"new npz"


def test_an_output_set_on_a_full_disk_leaves_the_old_set(small_fs):
    (small_fs / "heightmap.npz").write_bytes(b"old")
    fill_fs(small_fs, leave_bytes=20_000)
    with pytest.raises(UserError, match="no space left"):
        with OutputSet(small_fs, last="heightmap.npz") as files:
            files.write_bytes("heightmap.png", b"p" * 10_000)
            files.write_bytes("cloud.ply", b"c" * 200_000)
            files.write_bytes("heightmap.npz", b"new")
    assert leftovers(small_fs) == ["heightmap.npz"]
    assert (small_fs / "heightmap.npz").read_bytes() == b"old"


def test_stale_temporaries_are_recognised_and_nothing_else(tmp_path):
    stale = temporary_path(tmp_path / "cloud.ply")
    stale.write_bytes(b"half")
    keep = [tmp_path / ".hidden", tmp_path / "cloud.ply", tmp_path / ".x.tmp.json"]
    for p in keep:
        p.write_bytes(b"k")
    assert stale.suffix == ".ply" and stale.name.startswith(".cloud.")
    assert remove_stale_temporaries(tmp_path) == [stale]
    assert all(p.exists() for p in keep)
