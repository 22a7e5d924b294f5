"""JSON-lines log of protocol frames and link events, and messages as JSON-friendly dicts.

Used by the serial link (:mod:`dozervision.link.serial_link`, ``--log`` of ``track``) and by the
PC1 emulator (:mod:`dozervision.link.pc1_emulator`, ``--log`` of ``sim-pc1``).
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from enum import IntEnum, IntFlag
from pathlib import Path
from typing import Any

from dozervision.link import protocol as p
from dozervision.streams import LineFile

__all__ = ["FrameLog", "message_fields"]


def _json_value(v: Any) -> Any:
    if isinstance(v, IntFlag):
        return int(v)
    if isinstance(v, IntEnum):
        return v.name
    if isinstance(v, float):
        if math.isnan(v):
            return None
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
    return v


def message_fields(msg: p.Message) -> dict[str, Any]:
    """The fields of ``msg`` as JSON values: enum names, flags as ints, NaN as null."""
    return {name: _json_value(v) for name, v in zip(msg._NAMES, msg._GET(msg), strict=True)}


class FrameLog:
    """JSON-lines log of frames and events, one object per line, thread-safe.

    Frame lines: ``{"t": unix s, "dir": "tx"|"rx", "msg": NAME, "seq": n, "fields": {...}}``,
    optionally with ``"fault": "dropped"|"corrupted"`` (the emulator's injected faults).
    Event lines: ``{"t": unix s, "dir": "event", "event": NAME, "detail": text}``.

    A stream (:class:`dozervision.streams.LineFile`): the path is checked first (an existing
    directory, not a device or a directory itself), every line is in the kernel when the call
    returns (a crash loses none), and a write that fails (a full disk) is a
    :class:`~dozervision.errors.UserError` naming the file, with the lines before it whole.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._file = LineFile(self.path, "the frame log")
        self._lock = threading.Lock()
        self.lines = 0

    def frame(self, direction: str, msg: p.Message, seq: int, fault: str | None = None) -> None:
        """Log one frame sent (``"tx"``) or received (``"rx"``)."""
        rec: dict[str, Any] = {"t": round(time.time(), 6), "dir": direction, "msg": msg.NAME,
                               "seq": seq, "fields": message_fields(msg)}
        if fault:
            rec["fault"] = fault
        self._write(rec)

    def event(self, name: str, detail: str = "") -> None:
        """Log an event (port opened/lost, link up/lost, ...)."""
        self._write({"t": round(time.time(), 6), "dir": "event", "event": name,
                     "detail": detail})

    def _write(self, rec: dict[str, Any]) -> None:
        line = json.dumps(rec, separators=(",", ":")) + "\n"
        with self._lock:
            if self._file.closed:
                return
            self._file.append(line)
            self.lines += 1

    def close(self) -> None:
        """Close the file (fsynced). Idempotent."""
        with self._lock:
            self._file.close()
