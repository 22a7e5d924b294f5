"""Errors that are the user's to fix.

A :class:`UserError` is printed by the CLI as one line (``dozervision: error: ...``) and the
process exits with code 2; it never shows a traceback. Its message names the file or option
and says what is wrong. The whole rule (exit codes, Ctrl-C, how outputs are written) is in
docs/errors.md.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path


class UserError(Exception):
    """Bad input from the user: a file, an option or a data set that cannot be used."""

    exit_code = 2


def os_reason(exc: OSError) -> str:
    """What an OSError means to a user, in a few words (``no space left on the device``)."""
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno == errno.EROFS:
        return "read-only file system"
    if exc.errno == errno.EDQUOT:
        return "disk quota exceeded"
    return exc.strerror or str(exc)


#: a file system with less free space than this is taken as full when a library that does not
#: report write errors (OpenCV's FileStorage, FFmpeg) left a file short
FULL_DISK_BYTES = 1 << 20


def full_disk_note(path: str | os.PathLike[str]) -> str:
    """``" (no space left on the device)"`` when the file system holding ``path`` is (nearly)
    full, else ``""``: the likely reason a library's file came out short."""
    directory = Path(path).parent
    try:
        st = os.statvfs(directory if str(directory) else ".")
    except OSError:
        return ""
    return " (no space left on the device)" if st.f_bavail * st.f_frsize < FULL_DISK_BYTES else ""
