"""Reading image sets given as paths or globs, with one-line errors for every bad input."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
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


def read_all_grey(paths: list[Path], workers: int = 2) -> list[np.ndarray]:
    """Read many images in parallel (decoding releases the GIL); all must share one size."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        images = list(pool.map(read_grey, paths))
    check_same_size(paths, images)
    return images


def check_same_size(paths: list[Path], images: list[np.ndarray]) -> None:
    h0, w0 = images[0].shape[:2]
    for p, img in zip(paths, images, strict=True):
        if img.shape[:2] != (h0, w0):
            raise UserError(
                f"{p}: image is {img.shape[1]}x{img.shape[0]} px, but {paths[0]} is {w0}x{h0};"
                " all images must come from one camera"
            )
