"""What native libraries print, captured (dozervision.native), and logs written whole line by
line (dozervision.streams): real file descriptors, real threads, a real full file system."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest
from conftest import fill_fs

from dozervision.errors import UserError
from dozervision.native import captured, damage_report, plain
from dozervision.streams import LineFile


def test_captured_takes_what_is_written_to_descriptor_2_and_gives_it_back():
    before = os.fstat(2)
    with captured() as outer:
        os.write(2, b"libpng error: Read Error\n")
        with captured() as inner:
            os.write(2, b"Premature end of JPEG file\n")
        assert inner == ["Premature end of JPEG file"]
    assert outer == ["libpng error: Read Error", "Premature end of JPEG file"]
    after = os.fstat(2)
    assert (before.st_dev, before.st_ino) == (after.st_dev, after.st_ino)  # fd 2 restored


def test_captures_in_threads_do_not_take_each_others_lines():
    got: dict[int, list[str]] = {}

    def work(k: int) -> None:
        lines: list[str] = []
        for _ in range(50):
            with captured() as noise:
                os.write(2, f"thread {k}\n".encode())
            lines += noise
        got[k] = lines

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(4):
        assert got[k] == [f"thread {k}"] * 50


def test_python_output_is_never_taken_by_a_capture():
    code = (
        "import os, sys\n"
        "from dozervision.native import captured, separate_python_stderr\n"
        "separate_python_stderr()\n"
        "with captured() as noise:\n"
        "    print('a warning of ours', file=sys.stderr, flush=True)\n"
        "    os.write(2, b'[mjpeg @ 0x55] overread 8\\n')\n"
        "print(noise)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60)
    assert proc.stdout.strip() == "['[mjpeg @ 0x55] overread 8']"
    assert proc.stderr == "a warning of ours\n"


def test_damage_reports_and_plain_lines():
    assert damage_report([]) is None
    assert damage_report(["libpng warning: iCCP: known incorrect sRGB profile"]) is None
    assert damage_report(["libpng warning: iCCP: x", "Premature end of JPEG file"]) == (
        "Premature end of JPEG file")
    assert plain("[ WARN:0@3.934] global cap_ffmpeg.cpp:219 write FFmpeg: Failed to write "
                 "frame") == "FFmpeg: Failed to write frame"
    assert plain("[mjpeg @ 0x55d] overread 8") == "[mjpeg @ 0x55d] overread 8"


def test_a_line_file_on_a_full_disk_keeps_whole_lines(small_fs):
    fill_fs(small_fs, 8000)
    log = LineFile(small_fs / "log.csv", "the test log")
    line = "0.062500,1,600.125,-249.853,742.101,-144.145,36.6694,1.62,862.415,tracked\n"
    written = 0
    with pytest.raises(UserError) as exc:
        for _ in range(10_000):
            log.append(line)
            written += 1
    log.close()
    msg = str(exc.value)
    assert "log.csv" in msg and "the test log" in msg and "no space left" in msg
    assert written > 10
    assert (small_fs / "log.csv").read_text() == line * written  # no torn last line


def test_a_line_file_refuses_what_check_outputs_refuses(tmp_path):
    with pytest.raises(UserError, match="is a directory"):
        LineFile(tmp_path, "the test log")
    with pytest.raises(UserError, match="does not exist"):
        LineFile(tmp_path / "none" / "x.csv", "the test log")
    (tmp_path / "x.csv").write_text("old\n")
    with pytest.raises(UserError, match="cannot write the test log"):
        LineFile(tmp_path / "x.csv", "the test log", exclusive=True)
    assert (tmp_path / "x.csv").read_text() == "old\n"
