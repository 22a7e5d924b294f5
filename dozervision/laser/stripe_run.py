"""``dozervision stripe``: the laser stripe of plain images, as a CSV of points and overlays.

For a user with only images (no scan directory, no laser geometry): every image is read as
stored (colour or grey, :func:`dozervision.images.read_image`), the optional laser-off image
is subtracted, and :func:`dozervision.laser.stripe.extract_stripe` finds the stripe with its
defaults (orientation guessed unless given, channel rule ``auto``). One CSV row per point
(:data:`CSV_COLUMNS`); ``overlay_dir`` gets a copy of every image with its points drawn.
Every file goes through :mod:`dozervision.outputs`.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dozervision.errors import UserError

__all__ = ["CSV_COLUMNS", "StripeRunResult", "draw_overlay", "run_stripe", "stripe_rows"]

#: the columns of the points CSV (docs/laser.md has the table)
CSV_COLUMNS: tuple[str, ...] = (
    "file", "line", "u_px", "v_px", "orientation", "signal", "snr", "peak", "width_px",
    "saturated", "ambiguous",
)


@dataclass(frozen=True)
class StripeRunResult:
    """What :func:`run_stripe` wrote: the CSV, the overlays, and per image (name, points,
    lines, orientation)."""

    output: Path
    overlays: tuple[Path, ...]
    images: tuple[tuple[str, int, int, str], ...]

    @property
    def points(self) -> int:
        return sum(n for _name, n, _lines, _o in self.images)


def stripe_rows(name: str, stripe) -> list[str]:  # noqa: ANN001 - a Stripe
    """CSV lines (no header) of the valid points of ``stripe`` found in image ``name``."""
    u, v = stripe.uv()
    out = []
    for i in np.flatnonzero(stripe.valid):
        sig = stripe.signals[stripe.signal[i]] if stripe.signal[i] >= 0 else ""
        out.append(f"{name},{i},{u[i]:.3f},{v[i]:.3f},{stripe.orientation},{sig},"
                   f"{stripe.snr[i]:.1f},{stripe.peak[i]:.1f},{stripe.width_px[i]:.0f},"
                   f"{int(stripe.saturated[i])},{int(stripe.ambiguous[i])}")
    return out


def draw_overlay(image: np.ndarray, stripe) -> np.ndarray:  # noqa: ANN001 - a Stripe
    """``image`` (grey or BGR) as 8-bit BGR with every point drawn: a green dot, yellow where
    the line was ambiguous, magenta where saturated; pixel-exact (no anti-aliasing)."""
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(float(img.max()), 1.0))
    out = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img[..., :3].copy()
    u, v = stripe.uv()
    ok = stripe.valid
    ui = np.clip(np.round(u[ok]).astype(np.int64), 0, out.shape[1] - 1)
    vi = np.clip(np.round(v[ok]).astype(np.int64), 0, out.shape[0] - 1)
    colour = np.tile(np.array([0, 255, 0], np.uint8), (len(ui), 1))
    colour[stripe.ambiguous[ok]] = (0, 255, 255)
    colour[stripe.saturated[ok]] = (255, 0, 255)
    out[vi, ui] = colour
    return out


def _overlay_paths(paths: list[Path], overlay_dir: Path | None) -> list[Path]:
    if overlay_dir is None:
        return []
    if not overlay_dir.is_dir():
        raise UserError(f"{overlay_dir}: no such directory (create it for the overlays)")
    out = [overlay_dir / f"{p.stem}_stripe.png" for p in paths]
    seen: dict[Path, Path] = {}
    for p, o in zip(paths, out, strict=True):
        if o in seen:
            raise UserError(f"{p}: its overlay {o.name} would overwrite that of {seen[o]};"
                            " give images with different names")
        seen[o] = p
    return out


def run_stripe(
    images: list[str], output: Path, *, laser_off: Path | None = None,
    orientation: str = "auto", channel: str = "auto", estimator: str | None = None,
    wavelength_nm: float | None = None, overlay_dir: Path | None = None,
    rig: Path | None = None,
) -> StripeRunResult:
    """Extract the stripe of every image (paths or globs) and write the points CSV to
    ``output`` and, with ``overlay_dir``, one overlay per image. ``rig``: a rig file whose
    ``[laser]`` wavelength (unless ``wavelength_nm`` is given), ``threshold_fraction`` and
    ``max_beam_width`` are used. One-line :class:`~dozervision.errors.UserError` on a bad
    input."""
    from dozervision.images import expand_images, read_image, write_picture
    from dozervision.laser.stripe import DEFAULT_ESTIMATOR, extract_stripe
    from dozervision.outputs import check_outputs, write_text

    kw = {}
    if rig is not None:
        from dozervision.config import load_rig

        laser = load_rig(rig).laser
        kw = {"threshold_fraction": laser.threshold_fraction,
              "max_beam_width_px": laser.max_beam_width_px}
        wavelength_nm = laser.wavelength_nm if wavelength_nm is None else wavelength_nm
    paths = expand_images(images)
    overlays = _overlay_paths(paths, overlay_dir)
    check_outputs([output, *overlays], [*paths, laser_off])
    off = read_image(laser_off) if laser_off is not None else None
    buf = io.StringIO()
    buf.write(",".join(CSV_COLUMNS) + "\n")
    done = []
    for k, path in enumerate(paths):
        img = read_image(path)
        if off is not None and off.shape != img.shape:
            raise UserError(f"{path}: image is {_size(img)}, the laser-off image {laser_off} "
                            f"is {_size(off)}; both must come from one camera")
        if channel not in ("auto", "grey") and img.ndim == 2:
            raise UserError(f"{path}: a grey image has no {channel} channel "
                            "(use --channel grey or auto)")
        s = extract_stripe(img, off, orientation=orientation, channel=channel,
                           estimator=estimator or DEFAULT_ESTIMATOR, wavelength_nm=wavelength_nm,
                           **kw)
        for row in stripe_rows(path.name, s):
            buf.write(row + "\n")
        done.append((path.name, int(s.valid.sum()), len(s), s.orientation))
        if overlays:
            write_picture(overlays[k], draw_overlay(img, s))
    write_text(output, buf.getvalue())
    return StripeRunResult(output, tuple(overlays), tuple(done))


def _size(img: np.ndarray) -> str:
    colour = "colour" if img.ndim == 3 else "grey"
    return f"{img.shape[1]}x{img.shape[0]} px {colour}"
