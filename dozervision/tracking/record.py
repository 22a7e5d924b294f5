"""Recording a frame source as a clean image sequence: ``track --record DIR``.

The frames are recorded as the tracker receives them (8-bit grey, before any drawing), one
lossless PNG each, ``frame_000000.png``, ``frame_000001.png``, ..., with their capture times
in ``timestamps.csv`` (``file,t_s``), the sidecar an image-sequence source reads back
(:mod:`dozervision.tracking.sources`): ``track --source DIR`` on a recording tracks exactly as
the original run did.

Every frame is written safely (encoded in memory, a temporary file, fsync, rename), and its
row is added to ``timestamps.csv`` (flushed) before the frame file is put in place, so after a
crash every frame file there has its time (a time whose frame is missing is reported, not an
error, when the recording is read back). A frame the source could not read is recorded as
the blank frame the tracker got, so the indices and times of the recording are the source's.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dozervision.errors import UserError, os_reason
from dozervision.images import encode_picture
from dozervision.outputs import check_outputs, check_parent, write_bytes
from dozervision.streams import LineFile
from dozervision.tracking.sources import IMAGE_SUFFIXES, SIDECAR_NAME

__all__ = ["FRAME_PATTERN", "Recorder", "check_record_dir"]

FRAME_PATTERN = "frame_{:06d}.png"


def check_record_dir(directory: Path, inputs: list[Path] = ()) -> None:
    """Refuse, before any work, a ``--record`` directory that cannot hold a new recording: a
    file, a missing or read-only parent, a directory that already holds images or a
    ``timestamps.csv`` (two recordings would mix), or the source's own directory."""
    if directory.exists():
        if not directory.is_dir():
            raise UserError(f"{directory}: --record names a directory, and this is a file")
        for i in inputs:
            if Path(os.path.abspath(i)).parent == Path(os.path.abspath(directory)):
                raise UserError(f"{directory}: is the source's own directory; record into "
                                "another one")
        held = [p for p in directory.iterdir()
                if p.suffix.lower() in IMAGE_SUFFIXES or p.name == SIDECAR_NAME]
        if held:
            raise UserError(f"{directory}: already holds a recording or images ({held[0].name}"
                            f"{f' and {len(held) - 1} more' if len(held) > 1 else ''}); "
                            "record into a new or empty directory")
        check_outputs([directory / SIDECAR_NAME], inputs)
        return
    check_parent(directory)


class Recorder:
    """Writes every frame given to :meth:`add` into ``directory`` (see the module doc)."""

    def __init__(self, directory: Path | str) -> None:
        self.directory = Path(directory)
        check_record_dir(self.directory)
        self.frames = 0
        try:
            self.directory.mkdir(exist_ok=True)
        except OSError as exc:
            raise UserError(f"{self.directory}: cannot start the recording "
                            f"({os_reason(exc)})") from None
        self._sidecar = LineFile(self.directory / SIDECAR_NAME, "the recording's times",
                                 exclusive=True)
        self._sidecar.append("file,t_s\n")

    def add(self, image: np.ndarray, t_s: float) -> Path:
        """Record one grey frame captured at ``t_s`` (s, the source's clock). Returns its
        path; a failed write is a :class:`UserError` naming it."""
        name = FRAME_PATTERN.format(self.frames)
        data = encode_picture(image, ".png", what=name)
        self._sidecar.append(f"{name},{float(t_s)!r}\n")  # repr: the time reads back exactly
        path = write_bytes(self.directory / name, data)
        self.frames += 1
        return path

    def close(self) -> None:
        """Close ``timestamps.csv`` (fsynced). Idempotent."""
        self._sidecar.close()
