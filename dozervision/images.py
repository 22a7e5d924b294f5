"""Reading image sets given as paths or globs, with one-line errors for every bad input."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from dozervision.errors import UserError


def expand_images(patterns: Iterable[str]) -> list[Path]:
    """Paths and globs -> a sorted, de-duplicated list of files. Nothing matching is an error."""
    out: list[Path] = []
    seen = set()
    for pat in patterns:
        matches = sorted(glob.glob(pat)) if glob.has_magic(pat) else [pat]
        if glob.has_magic(pat) and not matches:
            raise UserError(f"{pat}: no image matches this pattern")
        for m in matches:
            p = Path(m)
            if not p.exists():
                raise UserError(f"{p}: no such file")
            if p.is_dir():
                raise UserError(f"{p}: is a directory, not an image (use a glob like '{p}/*.png')")
            key = os.path.realpath(p)
            if key not in seen:
                seen.add(key)
                out.append(p)
    if not out:
        raise UserError("no images given")
    return out


def read_grey(path: Path) -> np.ndarray:
    """Read an image as 8-bit grey; an unreadable file is a one-line error naming it."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UserError(f"{path}: cannot read image (corrupt or not an image)")
    return img


def check_same_size(paths: list[Path], sizes: list[tuple[int, int]]) -> None:
    """All images must share one size, (width, height) px; the first odd one is named."""
    w0, h0 = sizes[0]
    for p, (w, h) in zip(paths, sizes, strict=True):
        if (w, h) != (w0, h0):
            raise UserError(
                f"{p}: image is {w}x{h} px, but {paths[0]} is {w0}x{h0};"
                " all images must come from one camera"
            )
