"""What native libraries (libpng, libjpeg, FFmpeg, OpenCV's own log) print, captured.

Native code writes its warnings straight to file descriptor 2 (``libpng error: Read Error``,
``Premature end of JPEG file``, ``[mjpeg @ 0x...] ...``, ``[ WARN:0@3.8] global
cap_ffmpeg.cpp ...``), without the name of the file it was working on and beside the one line
the project prints. Every OpenCV call that reads or writes a file runs inside
:func:`captured`, which points descriptor 2 at a private file for the call's duration and hands
the lines over; the caller turns them into its own message naming the file (or into nothing,
when they do not matter).

Captures are serialised by one process-wide lock (two threads cannot both own descriptor 2),
and nest (an inner capture sees its own lines; the outer one sees them too).
:func:`separate_python_stderr` gives Python's ``sys.stderr`` a descriptor of its own, so that
what Python code prints (warnings, a progress bar, in any thread) is never taken by a capture
running at the same time; the command line calls it once at start.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
import threading
from collections.abc import Callable, Iterator
from typing import IO

__all__ = ["captured", "damage_report", "plain", "separate_python_stderr"]

_LOCK = threading.RLock()
_state = threading.local()  # .depth: captures open in this thread
_sink: IO[bytes] | None = None
_separated = False

#: lines of libpng that are about ancillary data (colour profiles, text chunks), not pixels
_BENIGN_PREFIXES = ("libpng warning:",)


def _sink_file() -> IO[bytes] | None:
    """The private file descriptor 2 points at during a capture (made once, unlinked)."""
    global _sink
    if _sink is None:
        import tempfile  # here, not at start-up: most commands never capture

        try:
            _sink = tempfile.TemporaryFile(prefix="dozervision-native-")
        except OSError:
            try:  # no room for a temporary file: the lines are silenced, not captured
                _sink = open(os.devnull, "r+b")  # noqa: SIM115 (kept open for the process)
            except OSError:
                return None
    return _sink


@contextlib.contextmanager
def captured() -> Iterator[list[str]]:
    """Capture what native code writes to descriptor 2 inside the block.

    The yielded list holds the non-empty lines once the block has ended (also when it ends
    with an exception). If descriptor 2 cannot be redirected, nothing is captured (the list
    stays empty) and the block runs as it would.
    """
    lines: list[str] = []
    with _LOCK:
        depth = getattr(_state, "depth", 0)
        sink = _sink_file()
        if sink is None:
            yield lines
            return
        saved = -1
        if depth == 0:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            try:
                sink.seek(0)
                sink.truncate()
                saved = os.dup(2)
                os.dup2(sink.fileno(), 2)
            except OSError:
                if saved >= 0:
                    os.close(saved)
                yield lines
                return
        start = os.fstat(sink.fileno()).st_size
        _state.depth = depth + 1
        try:
            yield lines
        finally:
            _state.depth = depth
            if depth == 0:
                os.dup2(saved, 2)
                os.close(saved)
            lines.extend(_read_from(sink, start))


def _read_from(sink: IO[bytes], start: int) -> list[str]:
    try:
        size = os.fstat(sink.fileno()).st_size
        if size <= start:
            return []
        sink.seek(start)
        text = sink.read(size - start).decode("utf-8", errors="replace")
    except OSError:
        return []
    return [ln.strip() for ln in text.splitlines() if ln.strip()]


_OPENCV_LOG = re.compile(r"^\[\s*(?:WARN|ERROR|INFO|DEBUG)[^\]]*\]\s*(?:global\s+)?"
                         r"(?:\S+\.(?:cpp|hpp|c|h):\d+\s+)?(?:\S+\s+)?")


def plain(line: str) -> str:
    """A captured line without OpenCV's log prefix (``[ WARN:0@3.9] global cap_ffmpeg.cpp:219
    write FFmpeg: Failed to write frame`` -> ``FFmpeg: Failed to write frame``)."""
    m = _OPENCV_LOG.match(line)
    if m is None or "cpp:" not in line[: m.end()] and "global" not in line[: m.end()]:
        return line.strip()
    return line[m.end():].strip() or line.strip()


def damage_report(lines: list[str]) -> str | None:
    """What a decoder said about damaged data, from its captured ``lines``: the first line that
    is not about ancillary data (libpng's warnings on colour profiles and text chunks), or None
    when there is none."""
    for ln in lines:
        if not ln.startswith(_BENIGN_PREFIXES):
            return plain(ln)
    return None


def separate_python_stderr() -> Callable[[], None]:
    """Point ``sys.stderr`` at a duplicate of descriptor 2, so that a capture (which moves
    descriptor 2 for a moment) never takes what Python prints. Child processes still inherit
    descriptor 2 itself. Returns the function that undoes it; a second call does nothing.

    Nothing is done when ``sys.stderr`` is not the process's descriptor 2 (a test's capture,
    a redirect made by the caller).
    """
    global _separated
    stream = sys.stderr
    try:
        on_fd2 = not _separated and stream is not None and stream.fileno() == 2
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        on_fd2 = False
    if not on_fd2:
        return lambda: None
    try:
        fd = os.dup(2)
    except OSError:
        return lambda: None
    stream.flush()
    own = open(fd, "w", buffering=1, encoding=stream.encoding,  # noqa: SIM115
               errors=stream.errors or "backslashreplace", closefd=True)
    sys.stderr = own
    _separated = True

    def undo() -> None:
        global _separated
        with contextlib.suppress(Exception):
            own.flush()
        if sys.stderr is own:
            sys.stderr = stream
        with contextlib.suppress(Exception):
            own.close()
        _separated = False

    return undo
