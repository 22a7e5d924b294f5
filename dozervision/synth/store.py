"""Synthetic data sets on disk: the cache they live in and the PNG files they are made of.

Sets are keyed by a hash of everything that defines them, so a second request with the same
seed and parameters reuses the files: the cache lives in ``$DOZERVISION_CACHE`` (default
``~/.cache/dozervision``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

DATASET_VERSION = 2  # bump when the renderer changes what it draws


def cache_root() -> Path:
    """The cache directory: ``$DOZERVISION_CACHE``, default ``~/.cache/dozervision``."""
    return Path(os.environ.get("DOZERVISION_CACHE", Path.home() / ".cache" / "dozervision"))


def cached(kind: str, params: dict, build: Callable[[Path], None]) -> Path:
    """Return the cached directory for (kind, params), building it with ``build`` if absent.

    A set is complete once its ``truth.json`` exists. The directory is built under a
    temporary name and renamed into place, so an interrupted build never leaves a
    half-written set behind.
    """
    key = hashlib.sha256(
        json.dumps({"kind": kind, "v": DATASET_VERSION, **params}, sort_keys=True).encode()
    ).hexdigest()[:16]
    final = cache_root() / f"{kind}-{key}"
    if (final / "truth.json").exists():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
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
    return final


def write_png(path: Path, img: np.ndarray, compression: int | None = None) -> None:
    """Write ``img`` as a PNG (``compression`` 0-9, None: OpenCV's default); OSError if not."""
    params = [] if compression is None else [cv2.IMWRITE_PNG_COMPRESSION, int(compression)]
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")
