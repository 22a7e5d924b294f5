"""The one way every file of the project is written: checked first, then atomically.

A file is written to a temporary file in its target directory, flushed and fsynced, then
renamed over the target (and the directory fsynced), so a reader sees the old file or the new
one, never half of one; on any error the temporary file is removed, the old file is untouched
and the error is one :class:`~dozervision.errors.UserError` line naming the file.

Before the work starts, :func:`check_outputs` refuses what could only end badly: a target that
is a directory or not a regular file (a device node is never replaced), a target that is also
one of the inputs (``calibrate -o views/*.png`` with a forgotten name), a missing or read-only
parent directory. A command calls it with every output and input it has, before it reads a
single image.

* :func:`write_bytes`, :func:`write_text` - one file, atomically;
* :func:`write_with` - one file whose writer needs a path (OpenCV's FileStorage, VideoWriter,
  ``np.savez``): it writes to a temporary path with the target's suffix, which is then renamed;
* :class:`OutputSet` - several files committed together: every file is staged first, and only
  when all are written are they renamed into place, the ``last`` one (e.g. the file a later run
  checks to see that the set is complete) at the end;
* :func:`remove_stale_temporaries` - what an interrupted run left (``.NAME.*.tmp``).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import stat
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from dozervision.errors import UserError, os_reason

__all__ = [
    "OutputSet",
    "TMP_SUFFIX",
    "check_outputs",
    "check_parent",
    "interrupts_held",
    "remove_stale_temporaries",
    "temporary_path",
    "write_bytes",
    "write_text",
    "write_with",
]

TMP_SUFFIX = ".tmp"


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_outputs(outputs: Iterable[str | os.PathLike[str] | None],
                  inputs: Iterable[str | os.PathLike[str] | None] = ()) -> None:
    """Refuse, before any work, outputs that cannot be written safely (one line each).

    Every non-None output must not be a directory or another non-regular file (device, FIFO,
    socket), must not be one of ``inputs`` (the same file, by inode, or the same path), and its
    parent must be an existing, writable directory. Inputs that do not exist are ignored here
    (the command reports them when it reads them).
    """
    ins = [Path(p) for p in inputs if p is not None]
    seen: dict[Path, Path] = {}
    for raw in outputs:
        if raw is None:
            continue
        path = Path(raw)
        key = Path(os.path.abspath(path))
        if key in seen:
            raise UserError(f"{path}: named as two outputs")
        seen[key] = path
        for i in ins:
            if key == Path(os.path.abspath(i)) or _same_file(path, i):
                raise UserError(f"{path}: is also an input; refusing to overwrite it")
        _check_target(path)


def _check_target(path: Path) -> None:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({os_reason(exc)})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise UserError(f"{path}: is a directory; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise UserError(f"{path}: is not a regular file (a device or pipe); refusing to "
                            f"replace it")
    check_parent(path)


def check_parent(path: str | os.PathLike[str]) -> None:
    """Refuse ``path`` (a file or a directory to be created) whose parent is missing or not
    writable, in one line naming ``path``."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{path}: the directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{path}: the directory {parent} is not writable")


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Hold back Ctrl-C (SIGINT) and SIGTERM for the block (a few renames): they take effect
    when it ends, so that a set of files is renamed whole. Only in the main thread; blocks
    nest."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def temporary_path(path: Path) -> Path:
    """A fresh temporary name beside ``path`` that keeps its suffix (``.NAME.RANDOM.SUFFIX.tmp``
    would hide the suffix from writers that choose the format by it, so the random part goes
    before the suffix): ``dir/.name.RANDOM.tmp.suffix``."""
    return path.with_name(f".{path.stem}.{secrets.token_hex(4)}{TMP_SUFFIX}{path.suffix}")


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a directory be fsynced
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _commit(tmp: Path, path: Path) -> None:
    """fsync ``tmp``, give it the usual permissions and rename it over ``path``."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    os.replace(tmp, path)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_with(path: str | os.PathLike[str], writer: Callable[[Path], object], *,
               check: Callable[[Path], None] | None = None) -> Path:
    """Write ``path`` atomically with ``writer(tmp_path)``, which must create ``tmp_path``.

    ``check(tmp_path)``, when given, may raise :class:`UserError` to reject what was written
    (e.g. a zero-byte file from a library that does not report a full disk). Returns ``path``.
    """
    path = Path(path)
    _check_target(path)
    tmp = temporary_path(path)
    try:
        writer(tmp)
        if not tmp.is_file():
            raise UserError(f"{path}: nothing was written")
        if check is not None:
            check(tmp)
        _commit(tmp, path)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({os_reason(exc)})") from None
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)
    return path


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see the module docstring). Returns ``path``."""

    def write(tmp: Path) -> None:
        with open(tmp, "xb") as fh:
            fh.write(data)
            fh.flush()

    return write_with(path, write, check=_size_is(len(data)))


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns ``path``."""
    return write_bytes(path, text.encode("utf-8"))


def _size_is(n: int) -> Callable[[Path], None]:
    def check(tmp: Path) -> None:
        if tmp.stat().st_size != n:
            raise UserError(f"{tmp}: short write ({tmp.stat().st_size} of {n} bytes)")

    return check


class OutputSet:
    """Files committed together: staged under temporary names, renamed only when all are
    written (the ``last`` one at the end), removed if anything fails.

    ::

        with OutputSet(out_dir, last="heightmap.npz") as files:
            files.write_bytes("heightmap.png", png)
            files.write_with("heightmap.npz", lambda p: np.savez_compressed(p, ...))
        # here all are in place; on an exception none of the new ones is
    """

    def __init__(self, directory: str | os.PathLike[str], *, last: str | None = None) -> None:
        self.directory = Path(directory)
        self.last = last
        self._staged: dict[str, Path] = {}

    def __enter__(self) -> OutputSet:
        return self

    def path(self, name: str) -> Path:
        """The final path of ``name``."""
        return self.directory / name

    def write_with(self, name: str, writer: Callable[[Path], object], *,
                   check: Callable[[Path], None] | None = None) -> None:
        """Stage ``name`` written by ``writer(tmp_path)`` (see :func:`write_with`)."""
        final = self.path(name)
        _check_target(final)
        tmp = temporary_path(final)
        self._staged[name] = tmp
        try:
            writer(tmp)
            if not tmp.is_file():
                raise UserError(f"{final}: nothing was written")
            if check is not None:
                check(tmp)
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError as exc:
            raise UserError(f"{final}: cannot write ({os_reason(exc)})") from None

    def write_bytes(self, name: str, data: bytes) -> None:
        def write(tmp: Path) -> None:
            with open(tmp, "xb") as fh:
                fh.write(data)

        self.write_with(name, write, check=_size_is(len(data)))

    def write_text(self, name: str, text: str) -> None:
        self.write_bytes(name, text.encode("utf-8"))

    def commit(self) -> list[Path]:
        """Rename every staged file into place, ``last`` at the end, with Ctrl-C held back
        (:func:`interrupts_held`). Returns the final paths."""
        order = sorted(self._staged, key=lambda n: n == self.last)
        done = []
        try:
            with interrupts_held():
                for name in order:
                    tmp = self._staged[name]
                    os.chmod(tmp, 0o666 & ~_umask())
                    os.replace(tmp, self.path(name))
                    done.append(self.path(name))
        except OSError as exc:
            raise UserError(f"{self.path(name)}: cannot write ({os_reason(exc)})") from None
        self._staged.clear()
        _fsync_dir(self.directory)
        return done

    def discard(self) -> None:
        """Remove every staged temporary file."""
        for tmp in self._staged.values():
            tmp.unlink(missing_ok=True)
        self._staged.clear()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self.commit()
            finally:
                self.discard()
        else:
            self.discard()


def remove_stale_temporaries(directory: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files an interrupted writer left in ``directory`` (names made by
    :func:`temporary_path`). Returns what was removed. Call it while holding the directory's
    lock, or when no other writer can be at work there."""
    removed = []
    for p in _temporaries(Path(directory)):
        with contextlib.suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def _temporaries(directory: Path) -> Iterator[Path]:
    if not directory.is_dir():
        return
    for p in directory.iterdir():
        name = p.name
        if name.startswith(".") and f"{TMP_SUFFIX}" in name and p.is_file():
            stem = name[1:].split(TMP_SUFFIX)[0]
            token = stem.rsplit(".", 1)[-1]
            if len(token) == 8 and all(c in "0123456789abcdef" for c in token):
                yield p
