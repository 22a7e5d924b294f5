"""Synthetic data sets on disk: the cache they live in and the PNG files they are made of.

A set is keyed by a hash of everything that defines it: its parameters and the code that
produces it (:func:`source_digest`: the module that builds it and every ``dozervision`` module
it imports, directly or not), so a change of what is drawn makes a new set and nobody has to
bump a version by hand. The cache lives in ``$DOZERVISION_CACHE`` (default
``~/.cache/dozervision``); the tests use their own (``tests/conftest.py``).
"""

from __future__ import annotations

import ast
import contextlib
import fcntl
import functools
import hashlib
import importlib.util
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np


def cache_root() -> Path:
    """The cache directory: ``$DOZERVISION_CACHE``, default ``~/.cache/dozervision``."""
    return Path(os.environ.get("DOZERVISION_CACHE", Path.home() / ".cache" / "dozervision"))


def _module_file(name: str) -> Path | None:
    """The source file of module ``name`` (a package's ``__init__.py``), None if not found."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _imported_names(tree: ast.Module, name: str, is_package: bool,
                    roots: frozenset[str]) -> set[str]:
    """The modules (and their parent packages) under the top-level packages ``roots`` that
    ``tree``, the code of module ``name``, imports."""
    found: set[str] = set()
    base = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                parts = base.split(".")
                root = ".".join(parts[: len(parts) - node.level + 1])
                mod = f"{root}.{mod}" if mod else root
            targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
        for t in targets:
            parts = t.split(".")
            if parts[0] in roots:
                found.update(".".join(parts[:k]) for k in range(1, len(parts) + 1))
    return found


def _code_dump(tree: ast.Module) -> str:
    """The code of a parsed module without docstrings, comments or layout."""
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
                and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


@functools.cache
def source_digest(module: str) -> str:
    """A hash of the code of ``module`` and of every module it imports from its own top-level
    package or from ``dozervision`` (so a producer outside the package, e.g. a test's helper
    module, counts the package's code it uses too).

    The import graph is followed in the source (every ``import`` statement, also those inside
    functions), so a module imported lazily counts too. Docstrings, comments and layout do
    not count: editing them keeps the cached sets. Hex, 16 characters.
    """
    roots = frozenset({module.partition(".")[0], __name__.partition(".")[0]})
    seen: dict[str, str] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if path is None:
            seen[name] = ""
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        todo.extend(_imported_names(tree, name, path.name == "__init__.py", roots))
        seen[name] = _code_dump(tree)
    digest = hashlib.sha256()
    for name in sorted(seen):
        digest.update(f"{name}\0{seen[name]}\0".encode())
    return digest.hexdigest()[:16]


def set_key(kind: str, params: dict, producer: str) -> str:
    """The cache key of a set: ``params`` hash then the :func:`source_digest` of ``producer``."""
    p = hashlib.sha256(json.dumps({"kind": kind, **params}, sort_keys=True).encode())
    return f"{p.hexdigest()[:12]}-{source_digest(producer)}"


def cached(kind: str, params: dict, build: Callable[[Path], None], producer: str) -> Path:
    """Return the cached directory for (kind, params, producer's code), built if absent.

    ``producer`` is the module whose code draws the set (e.g. ``"dozervision.synth.scan"``);
    its :func:`source_digest` is part of the key. A set is complete once its ``truth.json``
    exists. The directory is built under a temporary name and renamed into place, so an
    interrupted build never leaves a half-written set behind; once it is in place, the sets
    of the same parameters drawn by older code are removed.
    """
    params_key, _, code_key = set_key(kind, params, producer).partition("-")
    final = cache_root() / f"{kind}-{params_key}-{code_key}"
    if (final / "truth.json").exists():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    # one builder per set: another process asking for it meanwhile (parallel test workers)
    # waits for it instead of rendering the same frames a second time
    with _build_lock(final.parent / f".{final.name}.lock"):
        if (final / "truth.json").exists():
            return final
        tmp = Path(tempfile.mkdtemp(prefix=f".{kind}-", dir=final.parent))
        try:
            build(tmp)
            try:
                tmp.rename(final)
            except OSError:  # built concurrently by someone else: keep theirs
                shutil.rmtree(tmp, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    for old in final.parent.glob(f"{kind}-{params_key}-*"):
        if old != final and old.name.count("-") == final.name.count("-"):
            shutil.rmtree(old, ignore_errors=True)
    return final


@contextlib.contextmanager
def _build_lock(path: Path) -> Iterator[None]:
    """An exclusive lock (flock) on ``path`` for the block, the file removed at its end; no
    lock where none can be taken (concurrent builders then both build, and one keeps its
    set)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        yield
        return
    try:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        # removed while held: a waiter then finds the set built (or builds it itself)
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)  # releases the lock


def write_png(path: Path, img: np.ndarray, compression: int | None = None) -> None:
    """Write ``img`` as a PNG (``compression`` 0-9, None: OpenCV's default); OSError if not."""
    params = [] if compression is None else [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")
