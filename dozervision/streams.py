"""Logs written as they happen: whole lines or nothing, the one way the project streams a file.

A log (the pose log, a recording's ``timestamps.csv``) is written where it is named from its
first line on, so it can be followed while the run goes on and a crash loses no line. It
cannot be renamed into place at the end as the other outputs are (:mod:`dozervision.outputs`);
instead :class:`LineFile` keeps it whole line by line:

* the path is checked first (:func:`dozervision.outputs.check_outputs`: not a directory or a
  device, not an input, a writable directory);
* every :meth:`LineFile.append` is one ``os.write`` of whole lines, in the kernel when it
  returns (no buffer of ours to lose);
* a write that fails (a full disk) or writes only part is cut back to the last whole line,
  and is one :class:`~dozervision.errors.UserError` line naming the file: the lines before it
  stay, a torn line never does;
* :meth:`LineFile.close` fsyncs.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from dozervision.errors import UserError, os_reason
from dozervision.outputs import check_outputs

__all__ = ["LineFile"]


class LineFile:
    """A text file written line by line (see the module doc); ``what`` names it in messages
    (``"the pose log"``). ``exclusive``: the file must not exist yet."""

    def __init__(self, path: str | os.PathLike[str], what: str, *,
                 exclusive: bool = False) -> None:
        self.path = Path(path)
        self.what = what
        check_outputs([self.path])
        flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
        try:
            self._fd = os.open(self.path, flags | getattr(os, "O_CLOEXEC", 0), 0o666)
        except OSError as exc:
            raise UserError(f"{self.path}: cannot write {what} ({os_reason(exc)})") from None
        self.size = 0  # bytes of whole lines in the file

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def append(self, text: str) -> None:
        """Write ``text`` (whole lines, each ending with a newline) at the end of the file."""
        if self._fd < 0:
            raise ValueError(f"{self.path}: closed")
        data = text.encode("utf-8")
        done = 0
        try:
            while done < len(data):
                n = os.write(self._fd, data[done:])
                if n <= 0:
                    raise OSError(28, "no space left on the device")
                done += n
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self.size)  # no torn line
                os.lseek(self._fd, self.size, os.SEEK_SET)
            raise UserError(f"{self.path}: cannot write {self.what} ({os_reason(exc)})"
                            ) from None
        self.size += len(data)

    def close(self) -> None:
        """fsync and close (the lines survive a power cut too). Idempotent."""
        if self._fd < 0:
            return
        fd, self._fd = self._fd, -1
        try:
            os.fsync(fd)
        except OSError:
            pass  # what could be written is there; a failed write was reported
        finally:
            os.close(fd)
