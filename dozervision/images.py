"""Image files: reading sets given as paths or globs, decoding with the decoder's complaints
heard, writing pictures safely; one-line errors for every bad input.

A decoder that meets damaged data (a truncated JPEG: "Premature end of JPEG file"; a PNG with
a bad checksum) often still returns an image, grey where the data ended, and prints its
complaint on stderr. :func:`decode_image` captures that complaint
(:mod:`dozervision.native`), so that such an image is never used as if it were whole and the
message names the file.
"""

from __future__ import annotations

import glob
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from dozervision.errors import UserError
from dozervision.native import captured, damage_report
from dozervision.outputs import write_bytes

#: the suffixes OpenCV can encode a picture to (and the project writes)
PICTURE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")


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


def decode_image(path: Path | str, flags: int = cv2.IMREAD_GRAYSCALE
                 ) -> tuple[np.ndarray | None, str | None]:
    """Decode an image file with ``cv2.imread(path, flags)``, hearing the decoder out.

    Returns the image (None if it could not be decoded) and what the decoder reported about
    damaged data (None if nothing; libpng's warnings on ancillary chunks do not count). Never
    prints: the native library's lines are captured.
    """
    with captured() as noise:
        img = cv2.imread(str(path), flags)
    return img, damage_report(noise)


def read_grey(path: Path) -> np.ndarray:
    """Read an image as 8-bit grey; an unreadable or damaged file is a one-line error naming it
    (a damaged file is not used even when the decoder returned part of it)."""
    return read_image(path, colour=False)


def read_image(path: Path | str, *, colour: bool = True) -> np.ndarray:
    """Read an image as it is stored: colour (H, W, 3) BGR, or grey (H, W) if the file is grey
    (``colour=False``: always 8-bit grey, as :func:`read_grey`); 8- or 16-bit as stored with
    ``colour=True``, an alpha channel dropped. An unreadable or damaged file is a one-line
    error naming it."""
    flags = (cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH) if colour else cv2.IMREAD_GRAYSCALE
    img, damage = decode_image(path, flags)
    if img is None:
        why = f": {damage}" if damage else ""
        raise UserError(f"{path}: cannot read image (corrupt or not an image{why})")
    if damage is not None:
        raise UserError(f"{path}: damaged image, the decoder reported '{damage}';"
                        " replace or remove it")
    if img.ndim == 3 and img.shape[2] == 4:
        img = np.ascontiguousarray(img[..., :3])
    return img


def encode_picture(image: np.ndarray, suffix: str = ".png", what: str = "picture") -> bytes:
    """``image`` encoded in the format of ``suffix`` (``.png``, ``.jpg``, ...), in memory.

    Encoding needs no disk, so it cannot fail for a full one; a failure is a one-line error.
    """
    with captured() as noise:
        ok, buf = cv2.imencode(suffix, image)
    if not ok:
        why = f" ({noise[0]})" if noise else ""
        raise UserError(f"cannot encode the {what} as {suffix}{why}")
    return buf.tobytes()


def write_picture(path: Path | str, image: np.ndarray) -> Path:
    """Write ``image`` to ``path`` in the format of its suffix, safely (encoded in memory, then
    :func:`dozervision.outputs.write_bytes`: a temporary file, fsync, rename). Returns the
    path; a failure is one line naming it."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in PICTURE_SUFFIXES:
        raise UserError(f"{path}: a picture is written as {', '.join(PICTURE_SUFFIXES)}")
    return write_bytes(path, encode_picture(image, suffix, what=str(path)))


def check_same_size(paths: list[Path], sizes: list[tuple[int, int]]) -> None:
    """All images must share one size, (width, height) px; the first odd one is named."""
    w0, h0 = sizes[0]
    for p, (w, h) in zip(paths, sizes, strict=True):
        if (w, h) != (w0, h0):
            raise UserError(
                f"{p}: image is {w}x{h} px, but {paths[0]} is {w0}x{h0};"
                " all images must come from one camera"
            )
