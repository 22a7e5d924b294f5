"""Laser stripe extraction from one scan-camera image (A.6.3, SPEC pipeline 3).

The steps, for one laser-on image and the scan's laser-off image (grey, or colour BGR):

1. **Signals**: the grey images the laser is bright in (:mod:`.stripe_channels`: a grey image
   itself; for colour, the ``channel`` rule, ``auto`` by default: grey and the laser colour's
   excess over the other channels).
2. **Beam only**: ``on - off``, saturating at 0 (:func:`subtract_background`); 8-bit images are
   never subtracted in ``uint8`` arithmetic, which wraps. Without a laser-off image the
   background is estimated from the laser-on image itself (:func:`estimate_background`, an
   opening sized from the saturated plateaus' width).
3. **Search band**: every *line* of the image (a column when the stripe runs across the image,
   a row when it runs down it, see ``orientation``) is searched only between its band limits,
   the stretch the stripe can physically occupy (:func:`band_from_line`). A reflection
   brighter than the stripe outside the band is never taken.
4. **Candidates**: up to ``candidates`` pieces per line, its brightest local maxima above
   ``noise_k`` times the image's own noise sd and ``threshold_fraction`` of the line's peak
   (:func:`~.stripe_path.find_candidates`).
5. **Choice across lines**: the strong, continuous path through the candidates (dynamic
   programming, :func:`~.stripe_path.best_path`), without clutter and faded ends
   (:func:`~.stripe_path.keep_segments`); or the thesis's running-mean rule (A.6.3 step 4).
6. **Sub-pixel centre**: one of :data:`ESTIMATORS` (:mod:`dozervision.laser.estimators`) on
   the beam section around the chosen peak: the reference rig's mean of the thresholded
   pixels (``"mean"``, A.6.3 step 3), an intensity weighted centroid (``"centroid"``, the
   default), a 3-point Gaussian fit (``"gauss3"``) or a 1-D Steger line detector
   (``"steger"``); the beam above ``threshold_fraction`` (15 %, A.6.3 step 2) of the peak; a
   saturated plateau (two or more pixels at the image's top level) given one level.
7. **Reference line and c'**: a robust fit of the stripe on the known bare floor
   (:func:`fit_reference_line`, A.6.3 step 5) and every point's offset from it
   (:func:`offsets`, the c' of A.24-A.26).

Everything here is a pure function of numpy arrays. Pixel coordinates are full-image: u to the
right (the column index), v down (the row index), pixel centres at integers, so pixel ``i``
covers ``[i - 0.5, i + 0.5]``. Grey levels are the image's own units (0-255 for 8-bit
images). "Position" is the coordinate along the search axis (v for ``"columns"``, u for
``"rows"``); "line" is the index of the column (or row) the position belongs to.

Measured on exact synthetic stripes (``python tests/test_stripe.py`` prints the table) and on
the synthetic rig's rendered scans, the windowed centroid is the default: unbiased, within
0.1 px RMS at realistic sensor noise, saturated or not, with no special case; equal or best
once speckle (the dominant error of a real laser) is added; and the cheapest of the sub-pixel
estimators. ``"steger"`` is marginally better at low noise and costs about a third more;
``"gauss3"`` is best on sharp unsaturated beams and worst with noise or speckle. The rig config
chooses per rig.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np

from dozervision.laser.estimators import (
    DEFAULT_ESTIMATOR,
    ESTIMATORS,
    BeamSections,
    Estimator,
    _run_limits,
    _spans,
)
from dozervision.laser.stripe_channels import CHANNELS, laser_signals
from dozervision.laser.stripe_path import (
    Candidates,
    PathCosts,
    best_path_windows,
    choice_windows,
    diff_samples,
    find_candidates,
    keep_segments,
    noise_from,
    noise_sd,
    refine_centres,
)

__all__ = [
    "CHANNELS",
    "CHOICES",
    "DEFAULT_ESTIMATOR",
    "ESTIMATORS",
    "ORIENTATIONS",
    "BeamSections",
    "ReferenceLine",
    "Stripe",
    "band_from_line",
    "beam_sigma_from_width",
    "estimate_background",
    "extract_stripe",
    "fit_reference_line",
    "guess_orientation",
    "offsets",
    "orientation_from_direction",
    "subtract_background",
]

ORIENTATIONS: tuple[str, ...] = ("columns", "rows")

#: how a line's piece is chosen among its candidates (:func:`extract_stripe`'s ``choose``)
CHOICES: tuple[str, ...] = ("path", "running_mean", "brightest")

_PATH_MARGIN_LINES = 10  # the path is chosen over the lines with a choice and this many around



# --------------------------------------------------------------------------------------------
# The result


@dataclass(frozen=True)
class Stripe:
    """The stripe found in one image: one entry per image line (column or row).

    All arrays have one element per line, in line order (line ``i`` is column ``u = i`` for
    ``orientation == "columns"``, row ``v = i`` for ``"rows"``).

    - ``position_px``: sub-pixel stripe centre along the search axis (v for columns, u for
      rows), full-image px; NaN where the line has no stripe.
    - ``peak``: beam peak above background, grey levels (0 where no stripe). On a saturated
      line it is the saturation level minus the background there, a lower bound.
    - ``width_px``: width of the beam piece above the threshold, px (pixels counted).
    - ``saturated``: the laser-on image reached ``saturation_level`` inside the beam piece.
    - ``ambiguous``: another candidate piece more than ``max_beam_width_px`` away was present
      (the choice among them: :func:`extract_stripe`'s ``choose``).
    - ``orientation``: ``"columns"`` (one position per image column; the stripe runs roughly
      along the image rows) or ``"rows"`` (the transpose).
    - ``estimator``: the name in :data:`ESTIMATORS` that gave ``position_px``.

    Each point's quality and the candidates it was chosen from (empty when not recorded):

    - ``snr``: the chosen piece's peak over the image's noise sd (0 where no stripe);
    - ``signal``: index into ``signals`` of the image the point was measured in (-1: none);
    - ``signals``: names of the searched images (:mod:`~dozervision.laser.stripe_channels`:
      ``"grey"``, ``"red"``, ``"red-excess"``, ...);
    - ``candidates_px``: (n_lines, k) peak pixel of every candidate piece along the search
      axis, full-image px, strongest first (NaN: none);
    - ``candidate_snr``: (n_lines, k) their signal-to-noise ratios.
    """

    position_px: np.ndarray
    peak: np.ndarray
    width_px: np.ndarray
    saturated: np.ndarray
    ambiguous: np.ndarray
    orientation: str
    estimator: str
    snr: np.ndarray | None = None
    signal: np.ndarray | None = None
    signals: tuple[str, ...] = ("grey",)
    candidates_px: np.ndarray | None = None
    candidate_snr: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {self.orientation!r}")
        n = len(self.position_px)
        fills = {"snr": np.zeros(n, np.float32),
                 "signal": np.where(np.isfinite(self.position_px), 0, -1).astype(np.int8),
                 "candidates_px": np.full((n, 0), np.nan),
                 "candidate_snr": np.zeros((n, 0), np.float32)}
        for name, value in fills.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for name in ("peak", "width_px", "saturated", "ambiguous", "snr", "signal",
                     "candidates_px", "candidate_snr"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Stripe.{name} has {len(getattr(self, name))} entries, not {n}")

    def __len__(self) -> int:
        return len(self.position_px)

    @property
    def valid(self) -> np.ndarray:
        """Bool per line: the line has a stripe position."""
        return np.isfinite(self.position_px)

    @property
    def lines(self) -> np.ndarray:
        """Line index of every valid point (column u for ``"columns"``, row v for ``"rows"``)."""
        return np.flatnonzero(self.valid)

    @property
    def coverage(self) -> float:
        """Fraction of the image's lines that have a stripe position."""
        return float(np.mean(self.valid)) if len(self) else 0.0

    def uv(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) px of every line, NaN where it has no stripe."""
        line = np.arange(len(self), dtype=np.float64)
        line[~self.valid] = np.nan
        if self.orientation == "columns":
            return line, self.position_px.astype(np.float64)
        return self.position_px.astype(np.float64), line

    def points_uv(self, mask: np.ndarray | None = None) -> np.ndarray:
        """(N, 2) array of the (u, v) px of the valid points, in line order.

        ``mask`` (bool per line) selects further, e.g. ``~stripe.ambiguous``.
        """
        keep = self.valid if mask is None else self.valid & np.asarray(mask, dtype=bool)
        u, v = self.uv()
        return np.stack([u[keep], v[keep]], axis=1)


# --------------------------------------------------------------------------------------------
# Background


def subtract_background(on: np.ndarray, off: np.ndarray, *, signed: bool = False) -> np.ndarray:
    """The "beam only" image ``on - off`` (A.6.3 step 1), grey levels, same frame as the inputs.

    ``signed=False`` (the default) saturates at 0 and keeps the input dtype (``cv2.subtract``
    for integer images); ``signed=True`` returns the signed difference (int16 for 8-bit
    images, int32 for 16-bit, float32 otherwise). Neither wraps around, as ``uint8``
    arithmetic would.
    """
    on = np.asarray(on)
    off = np.asarray(off)
    if on.shape != off.shape:
        raise ValueError(f"laser-on image is {on.shape}, laser-off image is {off.shape}")
    floats = np.issubdtype(on.dtype, np.floating) and np.issubdtype(off.dtype, np.floating)
    if on.dtype != off.dtype and not floats:  # (float images are taken as float32 either way)
        raise ValueError(f"laser-on image is {on.dtype}, laser-off image is {off.dtype}")
    if signed:
        wide = {np.dtype(np.uint8): np.int16, np.dtype(np.uint16): np.int32}.get(
            on.dtype, np.float32)
        return on.astype(wide) - off.astype(wide)
    if on.dtype in (np.uint8, np.uint16):
        return cv2.subtract(on, off)
    diff = on.astype(np.float32) - off.astype(np.float32)
    np.maximum(diff, 0, out=diff)
    return diff


def estimate_background(
    on: np.ndarray,
    *,
    orientation: str = "columns",
    length_px: int | None = None,
    max_beam_width_px: float = 5.0,
) -> np.ndarray:
    """Background of a laser-on image without a laser-off image (``--no-laser-off``).

    Per line (column for ``"columns"``), a grey-level opening along the search axis with a
    segment ``length_px`` long (default ``4 * max_beam_width_px + 1``): whatever is narrower
    than that along the line, the stripe included, is removed, and the rest is taken as
    background.

    What it assumes: the beam (a saturated beam included) is narrower than ``length_px``
    along the search axis; the ambient image varies slowly over that length (texture finer
    than it, such as small bright stones, is kept in the "beam only" image and can be taken
    for stripe if brighter than the threshold); and the opening follows the lower envelope of
    the sensor noise, so the background comes out about one noise sd too low. Prefer a real
    laser-off image.
    """
    _check_orientation(orientation)
    on = np.asarray(on)
    if on.ndim != 2:
        raise ValueError(f"expected a grey image, got shape {on.shape}")
    n = int(length_px) if length_px is not None else int(4 * math.ceil(max_beam_width_px) + 1)
    if n < 1:
        raise ValueError(f"length_px must be >= 1, got {n}")
    ksize = (1, n) if orientation == "columns" else (n, 1)  # (width, height) in OpenCV
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, ksize)
    src = on if on.dtype in (np.uint8, np.uint16, np.float32) else on.astype(np.float32)
    return cv2.morphologyEx(src, cv2.MORPH_OPEN, kernel, borderType=cv2.BORDER_REPLICATE)


# --------------------------------------------------------------------------------------------
# Geometry helpers


def _check_orientation(orientation: str) -> None:
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")


def orientation_from_direction(du: float, dv: float) -> str:
    """Orientation for a stripe whose image direction is (du, dv) px.

    ``"columns"`` (one position per column) when the stripe runs closer to the image rows
    (``|du| >= |dv|``), else ``"rows"``. The direction comes from the laser geometry: the
    image of two points of the laser line on the floor.
    """
    return "columns" if abs(du) >= abs(dv) else "rows"


def beam_sigma_from_width(width_px: float, threshold_fraction: float = 0.15) -> float:
    """Gaussian beam sd, px, whose full width at ``threshold_fraction`` of the peak is
    ``width_px`` (for 15 %: width = 3.90 sd)."""
    return float(width_px) / (2.0 * math.sqrt(2.0 * math.log(1.0 / threshold_fraction)))


def band_from_line(
    floor_px: np.ndarray | ReferenceLine,
    n_lines: int,
    *,
    shift_px: float | np.ndarray,
    margin_px: float = 5.0,
) -> np.ndarray:
    """Search band, (n_lines, 2) px, from the floor line to the tallest material plus a margin.

    ``floor_px`` is the floor line's position on every line (an array, NaN where unknown) or a
    :class:`ReferenceLine`; ``shift_px`` (scalar or per line) is the signed displacement of
    the stripe along the search axis, px, that the tallest expected material causes (it comes
    from the triangulation geometry; its sign says which way raised material moves the
    stripe). Limits are inclusive, in full-image px along the search axis.
    """
    lines = np.arange(n_lines, dtype=np.float64)
    if isinstance(floor_px, ReferenceLine):
        base = floor_px.position_at(lines)
    else:
        base = np.asarray(floor_px, dtype=np.float64)
        if base.shape != (n_lines,):
            raise ValueError(f"floor line has shape {base.shape}, expected ({n_lines},)")
    top = base + np.asarray(shift_px, dtype=np.float64)
    return np.stack([np.minimum(base, top) - margin_px, np.maximum(base, top) + margin_px], 1)


def _band_limits(band, n_lines: int, n_search: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-line inclusive integer limits (lo, hi) along the search axis, or None (no band)."""
    if band is None:
        return None
    b = np.asarray(band, dtype=np.float64)
    if b.shape == (2,):
        b = np.broadcast_to(b, (n_lines, 2))
    elif b.shape == (2, n_lines) and n_lines != 2:
        b = b.T
    if b.shape != (n_lines, 2):
        raise ValueError(f"band must be (lo, hi) or shape ({n_lines}, 2), got {b.shape}")
    bad = ~np.isfinite(b).all(axis=1)
    lo = np.where(bad, n_search, np.floor(b[:, 0]))  # NaN and inf only where bad
    hi = np.where(bad, -1, np.ceil(b[:, 1]))
    lo = np.clip(lo, 0, n_search).astype(np.int64)
    hi = np.clip(hi, -1, n_search - 1).astype(np.int64)
    return lo, hi


# --------------------------------------------------------------------------------------------
# Extraction


def _lines_view(img: np.ndarray, orientation: str) -> np.ndarray:
    """The image as (n_lines, n_search), C-contiguous (one row per line)."""
    if orientation == "rows":
        return np.ascontiguousarray(img)
    if img.dtype in (np.uint8, np.uint16, np.float32, np.int16, np.float64):
        return cv2.transpose(img)
    return np.ascontiguousarray(img.T)


@dataclass(frozen=True, eq=False)
class _Slab:
    """The stretch of the image that holds every line's search band, one row per line.

    Index ``i`` along a row is full-image index ``s0 + i`` along the search axis. ``beam``:
    the beam-only grey levels (n_lines, S); ``masked``: the same with 0 outside each line's
    band (``beam`` itself without a band; neither is written to); ``lo``, ``hi``: each
    line's inclusive band limits, slab indices (``lo > hi``: not searched).
    """

    beam: np.ndarray
    masked: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    s0: int
    sigma: float = 1.0


def _noise_of(on: np.ndarray, off: np.ndarray, orientation: str, s0: int, s1: int) -> float:
    """The pixel noise sd, grey levels, of the beam-only image before it saturates at 0:
    :func:`~.stripe_path.noise_sd` of the signed ``on - off`` on every 4th line of the slab
    ``s0 <= index < s1`` along the search axis of the whole images ``on``, ``off`` (computed
    on the differences it samples only)."""
    n = on.shape[1] if orientation == "columns" else on.shape[0]
    m, s = (n + 3) // 4, s1 - s0
    if s < 2 or m == 0:
        return 0.5
    r, c = diff_samples(m, s)
    w = on.shape[1]
    # flat index of pixel c (along the search axis) of line 4 r, and the step to c + 1
    at, step = ((s0 + c) * w + 4 * r, w) if orientation == "columns" else (4 * r * w + s0 + c, 1)
    at = np.stack([at, at + step])
    wide = {np.dtype(np.uint8): np.int16, np.dtype(np.uint16): np.int32}.get(
        on.dtype, np.float32)  # exact: whole levels stay whole
    x = np.take(on.reshape(-1), at).astype(wide) - \
        np.take(np.asarray(off).reshape(-1), at).astype(wide)
    return noise_from(x[1], x[0])


def _search_slab(on: np.ndarray, off: np.ndarray | None, orientation: str, band,
                 open_px: int) -> _Slab:
    """Steps 1 and 2: the beam only (``on - off``, or ``on`` minus its estimated background,
    an opening ``open_px`` long) on the slab of the image that holds every line's band, with
    the band applied."""
    n_lines, n_search = (on.shape[1], on.shape[0]) if orientation == "columns" else on.shape
    limits = _band_limits(band, n_lines, n_search)
    if limits is None:
        lo = np.zeros(n_lines, np.int64)
        hi = np.full(n_lines, n_search - 1, np.int64)
    else:
        lo, hi = limits
    usable = lo <= hi
    # work on the slab of the image that holds every line's band: s0 <= index < s1
    s0 = int(lo[usable].min()) if usable.any() else 0
    s1 = int(hi[usable].max()) + 1 if usable.any() else 1
    cut = np.s_[s0:s1] if orientation == "columns" else np.s_[:, s0:s1]
    on_s = on[cut]
    off_s = estimate_background(on_s, orientation=orientation, length_px=open_px) \
        if off is None else np.asarray(off)[cut]
    beam = _lines_view(subtract_background(on_s, off_s), orientation)  # (n_lines, S)
    # the noise: of on - off before it saturates at 0; on - its opening is never negative
    sigma = noise_sd(beam) if off is None else _noise_of(on, off, orientation, s0, s1)
    lo, hi = lo - s0, hi - s0
    if band is None:
        masked = beam
    else:
        inband = _spans(lo, hi + 1, s1 - s0)
        masked = beam * inband if beam.dtype.kind in "iu" else \
            np.where(inband, beam, beam.dtype.type(0))
    return _Slab(beam, masked, lo, hi, s0, sigma)


def _beam_sections(
    slab: _Slab,
    on: np.ndarray,
    orientation: str,
    radius: int,
    threshold_fraction: float,
    saturation_level: float,
    rows: np.ndarray,
    centre: np.ndarray,
    sigma: float | None,
    plateau: bool = False,
) -> BeamSections:
    """Cut the beam sections of lines ``rows`` around their peak pixel ``centre`` (slab index).

    ``on`` is the whole laser-on image (C-contiguous), for the saturation test; ``radius``
    px either side of the peak; ``sigma`` the beam sd, px, or None to measure it on these
    lines (:func:`_measured_sigma`); ``plateau``: a pixel is saturated only where two or more
    in a row reach ``saturation_level`` (the image's top level found, not given).
    """
    n_search = slab.beam.shape[1]
    offs = np.arange(-radius, radius + 1)
    lo, hi = slab.lo[rows], slab.hi[rows]
    idx = centre.astype(np.int32)[:, None] + offs.astype(np.int32)[None, :]
    # every section inside its line's band (and so the image), or the pixels that are
    whole = bool(((centre - radius >= lo) & (centre + radius <= hi)).all())
    if not whole:
        inside = idx >= lo[:, None].astype(np.int32)
        inside &= idx <= hi[:, None].astype(np.int32)
        np.clip(idx, 0, n_search - 1, out=idx)
    # flat-index gathers (much faster than 2-D fancy indexing)
    vals = np.take(slab.beam.reshape(-1), rows[:, None] * n_search + idx).astype(np.float32)
    full = idx + slab.s0  # along the search axis of the whole image `on`
    flat = full * on.shape[1] + rows[:, None] if orientation == "columns" else \
        rows[:, None] * on.shape[1] + full
    sat = _at_least(np.take(on.reshape(-1), flat), saturation_level)
    if not whole:
        vals = np.where(inside, vals, np.float32(0.0))
        sat &= inside
    if plateau:
        pair = sat[:, 1:] & sat[:, :-1]
        sat[:, 1:-1] &= pair[:, 1:] | pair[:, :-1]
        sat[:, 0] &= pair[:, 0]
        sat[:, -1] &= pair[:, -1]
    any_sat_px = bool(sat.any())
    if any_sat_px:
        # a saturated pixel's value above background is unknown (>= saturation - background,
        # which varies with the background): give the whole plateau one level, so the flat
        # top is symmetric and does not lean towards the darker background
        top = np.where(sat, vals, 0.0).max(axis=1)
        vals = np.where(sat, top[:, None], vals)
    peak = vals[:, radius]
    thr = (threshold_fraction * peak).astype(np.float32)
    start, stop = _run_limits(vals > thr[:, None], radius)
    run = _spans(start, stop, vals.shape[1])
    width = np.maximum(stop - start, 0)  # = run.sum(axis=1)
    # the saturated plateau: the saturated pixels of the beam piece around the peak (the peak
    # pixel itself may be an unsaturated one beside the plateau, on a darker background)
    core_lo = np.zeros(len(rows), np.int64)
    core_hi = np.zeros(len(rows), np.int64)
    any_sat = np.zeros(len(rows), bool)
    if any_sat_px:
        sat_run = sat & run
        any_sat = sat_run.any(axis=1)
        core_lo[any_sat] = np.argmax(sat_run[any_sat], axis=1) - radius
        core_hi[any_sat] = radius - np.argmax(sat_run[any_sat, ::-1], axis=1)
    if sigma is None:
        sigma = _measured_sigma(width[~any_sat], threshold_fraction, radius)
    sig = np.full(len(rows), float(sigma))
    p = BeamSections(vals, offs, centre + slab.s0, thr, sat, core_lo, core_hi, sig)
    p._cache["run"] = run
    p._cache["width"] = width
    return p


def _at_least(raw: np.ndarray, level: float) -> np.ndarray:
    """``raw >= level``; for integer images against the next whole level (the same test,
    without converting every pixel to float)."""
    if raw.dtype.kind not in "iu" or not math.isfinite(level):
        return raw >= level
    whole = math.ceil(level)
    info = np.iinfo(raw.dtype)
    if whole > info.max:
        return np.zeros(raw.shape, bool)
    return raw >= max(whole, info.min)


def _measured_sigma(widths: np.ndarray, threshold_fraction: float, radius: int) -> float:
    """Beam sd, px, from the widths, px, at the threshold of the unsaturated lines' beam
    pieces ``widths`` (m,; sections of 2 radius + 1 px): sampled widths are whole pixels, so
    a trimmed mean around their median, kept within sensible bounds."""
    counts = np.bincount(widths, minlength=2 * radius + 2).tolist()  # (a few dozen)
    counts[0] = 0  # no beam
    total = sum(counts)
    if total:
        med, below = 0, counts[0]
        while below < 0.5 * total:  # the first width with half of them at or below it
            med += 1
            below += counts[med]
        near = [(i, c) for i, c in enumerate(counts) if abs(i - med) <= 2]
        w = sum(i * c for i, c in near) / sum(c for _, c in near)
    else:
        w = 5.0
    return min(max(beam_sigma_from_width(w, threshold_fraction), 0.6), radius / 3.0)


@dataclass(frozen=True, eq=False)
class _Found:
    """The per-line results of :func:`extract_stripe` as they are filled in (the fields of
    :class:`Stripe`)."""

    position: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    saturated: np.ndarray
    ambiguous: np.ndarray

    @classmethod
    def empty(cls, n_lines: int) -> _Found:
        return cls(np.full(n_lines, np.nan), np.zeros(n_lines, np.float32),
                   np.zeros(n_lines, np.float32), np.zeros(n_lines, bool), np.zeros(n_lines, bool))

    def fill(self, sections: BeamSections, lines: np.ndarray, estimator: Estimator) -> None:
        """Step 4 on ``lines``: their centre by ``estimator``, width, saturation and peak."""
        self.position[lines] = sections.centre + estimator(sections)
        self.width[lines] = sections.width
        self.saturated[lines] = (sections.saturated & sections.run).any(axis=1)
        self.peak[lines] = sections.values[:, sections.radius]

    def clear(self, lines: np.ndarray) -> None:
        """No stripe on ``lines`` (an index or bool mask)."""
        self.position[lines] = np.nan
        self.peak[lines] = 0.0
        self.width[lines] = 0.0
        self.saturated[lines] = False


def _running_reference(pos: np.ndarray, good: np.ndarray, half: int) -> np.ndarray:
    """Running mean of ``pos`` over the ``good`` lines within ``half`` lines, on every line.

    Lines with no good neighbour within ``half`` take the value interpolated between the
    nearest good lines on either side; NaN everywhere if no line is good.
    """
    n = len(pos)
    if not good.any():
        return np.full(n, np.nan)
    v = np.where(good, pos, 0.0)
    c = np.concatenate([[0.0], np.cumsum(v)])
    k = np.concatenate([[0], np.cumsum(good.astype(np.int64))])
    i = np.arange(n)
    a = np.clip(i - half, 0, n)
    b = np.clip(i + half + 1, 0, n)
    cnt = k[b] - k[a]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (c[b] - c[a]) / cnt
    have = cnt > 0
    if not have.all():
        gl = np.flatnonzero(have)
        mean[~have] = np.interp(np.flatnonzero(~have), gl, mean[gl])
    return mean


def _checked_args(orientation: str, estimator: str, threshold_fraction: float,
                  choose: str) -> None:
    """ValueError on a wrong argument of :func:`extract_stripe`."""
    if orientation != "auto":
        _check_orientation(orientation)
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown stripe estimator {estimator!r}; choose from "
                         f"{', '.join(ESTIMATORS)}")
    if not 0.0 < threshold_fraction < 1.0:
        raise ValueError(f"threshold_fraction must be in (0, 1), got {threshold_fraction}")
    if choose not in CHOICES:
        raise ValueError(f"choose must be one of {', '.join(CHOICES)}, got {choose!r}")


def guess_orientation(img: np.ndarray) -> str:
    """``"columns"`` or ``"rows"`` for a stripe in grey image ``img``, without a laser
    geometry: the brightest 0.2 % of the pixels of the image's top-hat (minus an 11 px square
    opening, on every 2nd pixel; wide bright areas go) are mostly the stripe, and they spread
    along it: ``"rows"`` (one position per row) when their rows spread more than their
    columns. Prefer the geometry's (:func:`orientation_from_direction`) when there is one."""
    sub = np.ascontiguousarray(np.asarray(img)[::2, ::2])
    if sub.dtype not in (np.uint8, np.uint16, np.float32):
        sub = sub.astype(np.float32)
    hat = cv2.morphologyEx(sub, cv2.MORPH_TOPHAT, np.ones((11, 11), np.uint8))
    level = np.quantile(hat, 0.998)
    r, c = np.nonzero(hat > level) if (hat > level).sum() >= 10 else np.nonzero(hat >= level)
    if r.size < 2:
        return "columns"
    return "rows" if np.std(r) > np.std(c) else "columns"


def _top_level(img: np.ndarray) -> float:
    """Saturation level of ``img`` when none is given: its top level, less 1 % (at least one
    level): colour-to-grey conversion and colour cameras clip at 252-254, not 255."""
    top = float(np.max(img))
    return top - max(1.0, 0.01 * top)


def _plateau_width(on: np.ndarray, orientation: str, step: int = 4) -> float:
    """Width, px, of the saturated plateaus of a raw laser-on image along the search axis
    (90th percentile of the runs of two or more pixels at its top level, on every
    ``step``-th line; 0 if under 1 % of the lines have one): a saturated core can be far wider
    than the beam's nominal width, and sizes the background opening and the candidates."""
    lines = _lines_view(on, orientation)[::step]
    sat = _at_least(lines, _top_level(lines))
    # runs of True along each line: the pads (False) make the changes alternate on / off
    pad = np.zeros((sat.shape[0], sat.shape[1] + 2), bool)
    pad[:, 1:-1] = sat
    flat = pad.ravel()
    flip = np.flatnonzero(flat[1:] != flat[:-1])
    runs = flip[1::2] - flip[::2]
    runs = runs[runs >= 2]
    if runs.size < 0.01 * len(lines):
        return 0.0
    return float(np.quantile(runs, 0.9))


def _candidates_of(signals, orientation: str, band, max_beam_width_px: float,
                   threshold_fraction: float, min_peak: float | None, noise_k: float,
                   k: int) -> tuple[list[_Slab], Candidates, int]:
    """Steps 1-3 on every signal: its slab, and the ``k`` strongest candidates of all signals
    per line (slab indices; every slab has the same extent). Also the half-window, px, of a
    candidate's local maximum."""
    w = _plateau_width(signals[0].on, orientation) if signals[0].off is None else 0.0
    mbw = int(math.ceil(max_beam_width_px))
    half = max(mbw, int(math.ceil(0.5 * w)) + 1)
    open_px = max(4 * mbw + 1, int(2 * math.ceil(w)) + 2 * mbw + 1)
    slabs, parts = [], []
    for i, sg in enumerate(signals):
        slab = _search_slab(np.ascontiguousarray(sg.on), sg.off, orientation, band, open_px)
        slabs.append(slab)
        if not sg.search:
            continue
        floor = float(min_peak) if min_peak is not None else noise_k * slab.sigma
        parts.append(find_candidates(slab.masked, k=k, half_px=half, floor=floor,
                                     sigma=slab.sigma, threshold_fraction=threshold_fraction,
                                     signal=i))
    lines = np.zeros(len(parts[0].index), bool)  # where the path is chosen: centres needed
    for a, b in choice_windows(sum(p.valid.sum(axis=1) for p in parts) > 1, _PATH_MARGIN_LINES):
        lines[a:b] = True
    parts = [refine_centres(p, [sl.masked for sl in slabs], lines, half) for p in parts]
    if len(parts) == 1:
        return slabs, parts[0], half
    cands = Candidates.merge(parts, k, 2.0 * half + 2.0)
    level = _colour_near(slabs[1], cands, 2 * half + 2)
    best = parts[1].peak[:, 0]
    typical = float(np.median(best[best > 0])) if (best > 0).any() else 1.0
    colour = np.minimum(level / max(typical, 1e-6), 1.0).astype(np.float32)
    return slabs, dataclasses.replace(cands, colour=colour), half


def _colour_near(slab: _Slab, cands: Candidates, near: int) -> np.ndarray:
    """(n_lines, k) the highest level of the colour excess's beam-only image ``slab`` within
    ``near`` px of every candidate of the first signal (0 for the others): a white core has
    no excess itself, its red halo has, and so has a core inside red-saturated light (the
    excess is 0 on the core, high beside it)."""
    raw = slab.beam
    n, k = cands.index.shape
    offs = np.arange(-near, near + 1)
    at = np.clip(cands.index[:, :, None] + offs, 0, raw.shape[1] - 1).reshape(n, -1)
    vals = np.take_along_axis(raw, at, axis=1).reshape(n, k, -1).max(axis=2)
    return np.where((cands.signal == 0) & cands.valid, vals, 0).astype(np.float32)


def _chosen(cands: Candidates, choose: str, costs: PathCosts, half: int,
            running_mean_lines: int) -> np.ndarray:
    """Step 5: the chosen candidate (column of ``cands``) of every line, -1 for none."""
    valid = cands.valid
    if choose == "path":
        pos = np.where(valid, cands.centre, np.nan).astype(np.float64)
        score = np.minimum(cands.snr / costs.snr_full, 1.0)
        if cands.colour is not None:  # colour evidence (stripe_path.PathCosts.colour)
            w = costs.colour
            score = np.where(cands.signal > 0, w * score, (1.0 - w) * score + w * cands.colour)
        pick = np.where(valid.any(axis=1), 0, -1)
        multi = valid[:, 1:].any(axis=1) if valid.shape[1] > 1 else np.zeros(len(pick), bool)
        windows = choice_windows(multi, _PATH_MARGIN_LINES)  # where there is a choice
        for (a, b), states in zip(windows, best_path_windows(pos, score, windows, costs),
                                  strict=True):
            pick[a:b] = states
        return pick
    pick = np.where(valid[:, 0], 0, -1)
    if choose == "brightest" or valid.shape[1] < 2:
        return pick
    # "running_mean": the thesis's rule (A.6.3 step 4) for a line with a second distinct piece
    second = valid[:, 1] & (np.abs(cands.index[:, 1] - cands.index[:, 0]) > half)
    ref = _running_reference(cands.index[:, 0].astype(np.float64), valid[:, 0] & ~second,
                             running_mean_lines)
    swap = second & (np.abs(cands.index[:, 1] - ref) < np.abs(cands.index[:, 0] - ref))
    return np.where(swap, 1, pick)


def _ambiguous(cands: Candidates, pick: np.ndarray, half: int) -> np.ndarray:
    """Lines with a candidate more than ``half`` px from the chosen one (another piece)."""
    if cands.index.shape[1] < 2:
        return np.zeros(len(pick), bool)
    rows = np.arange(len(pick))
    at = cands.index[rows, np.maximum(pick, 0)]
    far = cands.valid & (np.abs(cands.index - at[:, None]) > half)
    return far.any(axis=1) & (pick >= 0)


def extract_stripe(
    on: np.ndarray,
    off: np.ndarray | None,
    *,
    orientation: str = "columns",
    band: np.ndarray | tuple[float, float] | None = None,
    threshold_fraction: float = 0.15,
    max_beam_width_px: float = 5.0,
    estimator: str = DEFAULT_ESTIMATOR,
    saturation_level: float | None = None,
    min_peak: float | None = None,
    beam_sigma_px: float | None = None,
    running_mean_lines: int = 25,
    channel: str = "auto",
    wavelength_nm: float | None = None,
    choose: str = "path",
    noise_k: float = 9.5,
    candidates: int = 3,
    path_costs: PathCosts | None = None,
    relative_snr: float = 0.05,
) -> Stripe:
    """Find the laser stripe in one laser-on image (A.6.3 steps 1-5).

    - ``on``, ``off``: grey (H, W) or colour (H, W, 3, BGR) images of one shape and dtype,
      full-image px. ``off=None`` estimates the background from ``on``
      (:func:`estimate_background`, with a segment of 3 beam widths, at least
      ``4 * max_beam_width_px + 1``).
    - ``channel``, ``wavelength_nm``: which image of a colour frame is searched
      (:mod:`dozervision.laser.stripe_channels`: ``"auto"`` searches grey and the laser
      colour's excess, the colour from ``wavelength_nm`` or the frame); ignored for grey.
    - ``orientation``: ``"columns"`` gives one position per image column (the stripe runs
      roughly along the rows); ``"rows"`` one per image row; ``"auto"`` guesses it from the
      image (:func:`guess_orientation`); prefer the laser geometry's
      (:func:`orientation_from_direction`) or the rig config's.
    - ``band``: search limits along the search axis, inclusive, full-image px: ``(lo, hi)`` for
      every line or an (n_lines, 2) array (NaN: do not search that line); see
      :func:`band_from_line`. None searches the whole line.
    - ``threshold_fraction``: the beam is what lies above this fraction of each line's peak;
      a candidate piece needs this fraction of the line's brightest.
    - ``max_beam_width_px``: pieces closer than this are one; it sizes the sections too.
    - ``estimator``: a name in :data:`ESTIMATORS`.
    - ``saturation_level``: grey level at which the laser-on image is saturated; None: the
      image's own top level less 1 %, where two or more pixels in a row reach it (a plateau).
    - ``min_peak``: grey levels above background a piece needs to be a candidate; None (the
      default): ``noise_k`` times the image's noise sd (:func:`~.stripe_path.noise_sd`).
    - ``beam_sigma_px``: beam sd along the search axis, px, for the centroid window and the
      Steger smoothing; None measures it on this image (median width at the threshold).
    - ``choose``: how a line's piece is chosen among its ``candidates`` (at most that many per
      line): ``"path"`` (the default) the strong, continuous path over the lines
      (:func:`~.stripe_path.best_path` with ``path_costs``); ``"running_mean"`` the thesis's
      rule, the piece nearer the running mean of ``running_mean_lines`` lines either side
      (A.6.3 step 4); ``"brightest"`` no rule (the highest signal-to-noise ratio).
    - ``relative_snr``: a chosen point whose signal-to-noise ratio is below this fraction of
      the median of the chosen points' is dropped (a stripe's faded end, light scattered
      where the stripe is hidden); 0 keeps every point.

    Vectorised over lines; only the path's dynamic programming loops over lines, and only
    when a line has more than one candidate.
    """
    _checked_args(orientation, estimator, threshold_fraction, choose)
    signals = laser_signals(on, off, channel, wavelength_nm)
    if orientation == "auto":  # on the most laser-specific signal, the beam only if known
        last = [sg for sg in signals if sg.search][-1]
        orientation = guess_orientation(
            last.on if last.off is None else subtract_background(last.on, last.off))
    slabs, cands, half = _candidates_of(signals, orientation, band, max_beam_width_px,
                                        threshold_fraction, min_peak, noise_k, candidates)
    costs = path_costs or PathCosts(step_px=max(6.0, 2.0 * half))
    pick = _chosen(cands, choose, costs, half, running_mean_lines)
    rows = np.arange(len(pick))
    if choose == "path":
        pick = _trimmed(pick, cands, half, relative_snr)
    col = np.maximum(pick, 0)
    at = np.where(pick >= 0, cands.index[rows, col], -1)
    sig = np.where(pick >= 0, cands.signal[rows, col], -1).astype(np.int8)
    radius = max(int(math.ceil(max_beam_width_px)) + 4, 2 * half + 4)
    if beam_sigma_px is not None:
        radius = max(radius, int(math.ceil(3.0 * beam_sigma_px)) + 2)
    found = _Found.empty(len(pick))
    sigma = beam_sigma_px
    cut = partial(_cut_sections, orientation=orientation, radius=radius,
                  threshold_fraction=threshold_fraction, saturation_level=saturation_level)
    for i, sg in enumerate(signals):  # step 4, on each signal's points
        sel = np.flatnonzero(sig == i)
        if sel.size == 0:
            continue
        sections = cut(slabs[i], sg, sel, at[sel], sigma)
        found.fill(sections, sel, ESTIMATORS[estimator])
        sigma = float(sections.sigma_px[0]) if sigma is None else sigma
    own = [i for i, sg in enumerate(signals) if not sg.search]
    if own and (sig >= 0).any():  # measured again in the laser's own channel, unclipped
        i = own[0]
        sel = np.flatnonzero(sig >= 0)
        peak_at = _peak_near(slabs[i].masked, sel, at[sel], half)
        sections = cut(slabs[i], signals[i], sel, peak_at, None)
        clear = ~(sections.saturated & sections.run).any(axis=1) & ~found.saturated[sel]
        clear &= sections.values[:, sections.radius] >= noise_k * slabs[i].sigma
        if clear.any():
            found.fill(_subset(sections, clear), sel[clear], ESTIMATORS[estimator])
            sig[sel[clear]] = i
    snr = np.where(pick >= 0, cands.snr[rows, col], 0.0).astype(np.float32)
    if choose == "path":
        gone = _diffuse(found, snr)
        pick[gone], sig[gone], snr[gone] = -1, -1, 0.0
        found.clear(gone)
    found.ambiguous[:] = _ambiguous(cands, pick, half)
    cand_px = np.where(cands.valid, cands.index + slabs[0].s0, np.nan)
    return Stripe(found.position, found.peak, found.width, found.saturated, found.ambiguous,
                  orientation, estimator, snr=snr, signal=sig,
                  signals=tuple(sg.name for sg in signals), candidates_px=cand_px,
                  candidate_snr=cands.snr.astype(np.float32))


def _cut_sections(slab: _Slab, sg, rows: np.ndarray, centre: np.ndarray, sigma: float | None,
                  *, orientation: str, radius: int, threshold_fraction: float,
                  saturation_level: float | None) -> BeamSections:
    """:func:`_beam_sections` of signal ``sg`` (its saturation level found if not given)."""
    raw = np.ascontiguousarray(sg.on)
    level = saturation_level if saturation_level is not None else _top_level(raw)
    return _beam_sections(slab, raw, orientation, radius, threshold_fraction, level, rows,
                          centre, sigma, plateau=saturation_level is None)


def _peak_near(masked: np.ndarray, rows: np.ndarray, at: np.ndarray, half: int) -> np.ndarray:
    """Slab index of the brightest pixel of ``masked`` within ``half`` px of ``at`` on
    ``rows``."""
    cols = np.clip(at[:, None] + np.arange(-half, half + 1)[None, :], 0, masked.shape[1] - 1)
    vals = np.take(masked.reshape(-1), rows[:, None] * masked.shape[1] + cols)
    return cols[np.arange(len(rows)), np.argmax(vals, axis=1)]


def _subset(p: BeamSections, keep: np.ndarray) -> BeamSections:
    """The sections of the lines ``keep`` (bool) of ``p``."""
    q = BeamSections(p.values[keep], p.offsets, p.centre[keep], p.threshold[keep],
                     p.saturated[keep], p.core_lo[keep], p.core_hi[keep], p.sigma_px[keep])
    q._cache["run"] = p.run[keep]
    q._cache["width"] = p.width[keep]
    return q


def _trimmed(pick: np.ndarray, cands: Candidates, half: int, relative_snr: float
             ) -> np.ndarray:
    """The path's points without clutter and faded ends (:func:`~.stripe_path.keep_segments`)
    and without points under ``relative_snr`` of the median signal-to-noise ratio."""
    if not (pick >= 0).any():
        return pick
    rows = np.arange(len(pick))
    col = np.maximum(pick, 0)
    snr = cands.snr[rows, col]
    med = float(np.median(snr[pick >= 0]))
    pos = np.where(pick >= 0, cands.centre[rows, col], np.nan)
    seg = partial(keep_segments, break_px=max(2.0 * half, 6.0), min_lines=8, strong=0.5 * med)
    had = np.isfinite(pos)
    keep = seg(pos, snr) & (snr >= relative_snr * med)
    if not np.array_equal(keep, had):  # the same points again would keep them all
        keep &= seg(np.where(keep, pos, np.nan), snr)  # what the weak points held together
    return np.where(keep, pick, -1)


def _diffuse(found: _Found, snr: np.ndarray, weak: float = 0.25, wide: float = 2.0
             ) -> np.ndarray:
    """Bool per line: weak points (under ``weak`` of the median signal-to-noise ratio) on a
    piece more than ``wide`` times the stripe's usual width (the median over the points of
    at least half the median ratio): light scattered where the stripe is hidden."""
    have = np.isfinite(found.position)
    if not have.any():
        return have
    med = float(np.median(snr[have]))
    strong = have & (snr >= 0.5 * med)
    usual = float(np.median(found.width[strong])) if strong.any() else 0.0
    return have & (snr < weak * med) & (found.width > wide * max(usual, 1.0))


# --------------------------------------------------------------------------------------------
# Reference line and c'


@dataclass(frozen=True)
class ReferenceLine:
    """The stripe's line on the bare floor in one image (A.6.3 step 5).

    ``position = polyval(coef, (line - centre_px) / scale_px)``, px along the search axis, as a
    function of the line index (u for ``"columns"``, v for ``"rows"``); degree 1 is the
    thesis's straight line, degree 2 allows for lens distortion bending it.

    ``rms_px`` is the RMS residual of the inliers, px; ``inliers`` is a bool per input point
    (False for points not on the floor region as well).
    """

    coef: tuple[float, ...]
    centre_px: float
    scale_px: float
    orientation: str
    rms_px: float
    inliers: np.ndarray
    n_inliers: int

    def position_at(self, line: np.ndarray | float) -> np.ndarray:
        """Position along the search axis, px, of the reference line at line index ``line``."""
        t = (np.asarray(line, dtype=np.float64) - self.centre_px) / self.scale_px
        return np.polyval(self.coef, t)

    @property
    def slope(self) -> float:
        """d position / d line at the centre of the fitted range, px/px."""
        return float(self.coef[-2] / self.scale_px) if len(self.coef) > 1 else 0.0


def _line_and_pos(points_uv: np.ndarray, orientation: str) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    if orientation == "columns":
        return pts[:, 0], pts[:, 1]
    return pts[:, 1], pts[:, 0]


def _floor_points(
    points_uv: np.ndarray | Stripe, floor: np.ndarray | tuple[float, float] | None,
    orientation: str | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """The points of :func:`fit_reference_line`: (line index, position, on-floor mask,
    orientation), one entry per point (a :class:`Stripe`'s unambiguous valid points)."""
    if isinstance(points_uv, Stripe):
        if orientation is not None and orientation != points_uv.orientation:
            raise ValueError("orientation differs from the stripe's")
        orientation = points_uv.orientation
        keep = points_uv.valid & ~points_uv.ambiguous
        lines = np.flatnonzero(keep).astype(np.float64)
        pos = points_uv.position_px[keep].astype(np.float64)
        per_line = len(points_uv)
    else:
        orientation = orientation or "columns"
        _check_orientation(orientation)
        lines, pos = _line_and_pos(points_uv, orientation)
        keep = None
        per_line = len(lines)
    if floor is None:
        on_floor = np.ones(len(lines), bool)
    elif isinstance(floor, tuple):
        lo, hi = float(floor[0]), float(floor[1])
        on_floor = (lines >= min(lo, hi)) & (lines <= max(lo, hi))
    else:
        on_floor = np.asarray(floor, dtype=bool)
        if on_floor.shape != (per_line,):
            raise ValueError(f"floor mask has shape {on_floor.shape}, expected ({per_line},)")
        if keep is not None:
            on_floor = on_floor[keep]
        on_floor = on_floor.copy()
    on_floor &= np.isfinite(lines) & np.isfinite(pos)
    return lines, pos, on_floor, orientation


def _ransac_inliers(t: np.ndarray, y: np.ndarray, degree: int, inlier_px: float,
                    iterations: int, seed: int) -> np.ndarray:
    """RANSAC: the inliers (bool per point, residual <= ``inlier_px``) of the best of
    ``iterations`` polynomials through ``degree + 1`` random points (all points if none)."""
    m = len(t)
    vander = np.vander(t, degree + 1)
    rng = np.random.default_rng(seed)
    samples = np.stack([rng.choice(m, degree + 1, replace=False) for _ in range(iterations)])
    a = vander[samples]  # (iterations, d+1, d+1)
    b = y[samples]
    det = np.linalg.det(a)
    okh = np.abs(det) > 1e-12
    best = np.ones(m, bool)
    if okh.any():
        coefs = np.linalg.solve(a[okh], b[okh][..., None])[..., 0]  # (h, d+1)
        res = np.abs(vander @ coefs.T - y[:, None])  # (m, h)
        inl = res <= inlier_px
        count = inl.sum(axis=0)
        score = count - np.where(inl, res, 0).sum(axis=0) / (inlier_px * m + 1e-9)
        best = inl[:, int(np.argmax(score))]
    if best.sum() < degree + 1:
        best = np.ones(m, bool)
    return best


def _refit_inliers(t: np.ndarray, y: np.ndarray, best: np.ndarray, degree: int,
                   inlier_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the inliers, re-selected up to 5 times: (coefficients, inliers)."""
    coef = np.polyfit(t[best], y[best], degree)
    for _ in range(5):
        res = np.abs(np.polyval(coef, t) - y)
        new = res <= inlier_px
        if new.sum() < degree + 1 or np.array_equal(new, best):
            break
        best = new
        coef = np.polyfit(t[best], y[best], degree)
    return coef, best


def fit_reference_line(
    points_uv: np.ndarray | Stripe,
    floor: np.ndarray | tuple[float, float] | None = None,
    *,
    orientation: str | None = None,
    degree: int = 1,
    inlier_px: float = 1.0,
    iterations: int = 300,
    seed: int = 0,
) -> ReferenceLine:
    """Robust fit of the stripe on the known bare floor: RANSAC, then least squares.

    - ``points_uv``: (N, 2) (u, v) px, or a :class:`Stripe` (its unambiguous valid points).
    - ``floor``: which points lie on the known bare floor: a bool mask (over the points, or
      over the lines for a :class:`Stripe`), a ``(lo, hi)`` tuple, the range of line index of
      the stripe's "tail" (inclusive), or None (all points).
      Stones may still cover part of it: they are outliers.
    - ``orientation``: of the stripe (taken from a :class:`Stripe`; default ``"columns"``).
    - ``degree``: 1, a straight line (the thesis); 2 for a line bent by lens distortion.
    - ``inlier_px``: residual along the search axis, px, within which a point is on the line.

    Deterministic for a given ``seed``. Raises ValueError if fewer than ``degree + 2`` floor
    points remain.
    """
    lines, pos, on_floor, orientation = _floor_points(points_uv, floor, orientation)
    x_all, y_all = lines[on_floor], pos[on_floor]
    m = len(x_all)
    if m < degree + 2:
        raise ValueError(f"{m} stripe points on the bare floor: too few for a reference line")
    centre = float(0.5 * (x_all.min() + x_all.max()))
    scale = float(max(0.5 * (x_all.max() - x_all.min()), 1.0))
    t = (x_all - centre) / scale
    best = _ransac_inliers(t, y_all, degree, inlier_px, iterations, seed)
    coef, best = _refit_inliers(t, y_all, best, degree, inlier_px)
    r = np.polyval(coef, t[best]) - y_all[best]
    inliers = np.zeros(len(lines), bool)
    inliers[np.flatnonzero(on_floor)[best]] = True
    return ReferenceLine(tuple(float(c) for c in coef), centre, scale, orientation,
                         float(np.sqrt(np.mean(r * r))), inliers, int(best.sum()))


def offsets(stripe: Stripe | np.ndarray, line: ReferenceLine) -> np.ndarray:
    """c' of every stripe point: its position minus the reference line's, px (A.24-A.26).

    Measured along the search axis (v for ``"columns"``), in the image as captured (not
    undistorted): the raw height signal of the reference model. For a :class:`Stripe`, one
    value per line (NaN where no stripe); for (N, 2) (u, v) points, one per point.
    """
    if isinstance(stripe, Stripe):
        if stripe.orientation != line.orientation:
            raise ValueError(f"stripe is per {stripe.orientation}, the reference line per "
                             f"{line.orientation}")
        lines = np.arange(len(stripe), dtype=np.float64)
        return stripe.position_px - line.position_at(lines)
    lines, pos = _line_and_pos(stripe, line.orientation)
    return pos - line.position_at(lines)
