"""Laser stripe extraction from one scan-camera image (A.6.3, SPEC pipeline 3).

The steps, for one laser-on image and the scan's laser-off image:

1. **Beam only**: ``on - off``, saturating at 0 (:func:`subtract_background`); 8-bit images are
   never subtracted in ``uint8`` arithmetic, which wraps. Without a laser-off image the
   background is estimated from the laser-on image itself (:func:`estimate_background`).
2. **Search band**: every *line* of the image (a column when the stripe runs across the image,
   a row when it runs down it, see ``orientation``) is searched only between its band limits,
   the stretch the stripe can physically occupy (:func:`band_from_line`). A reflection
   brighter than the stripe outside the band is never taken.
3. **Peak and threshold**: the brightest pixel of the line; the beam is what lies above
   ``threshold_fraction`` of that peak (15 % by default, A.6.3 step 2). Lines whose peak is
   below ``min_peak`` have no stripe (NaN).
4. **Sub-pixel centre**: one of :data:`ESTIMATORS` (:mod:`dozervision.laser.estimators`) on
   the beam section around the peak (the cut through the beam along the line): the reference
   rig's mean of the thresholded pixels (``"mean"``, A.6.3 step 3), an intensity
   weighted centroid (``"centroid"``, the default), a 3-point Gaussian fit (``"gauss3"``) or a
   1-D Steger line detector (``"steger"``).
5. **Two pieces**: a line with a second beam piece more than ``max_beam_width_px`` away keeps
   the piece nearer the running mean of the stripe (A.6.3 step 4) and is flagged ``ambiguous``.
6. **Reference line and c'**: a robust fit of the stripe on the known bare floor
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
    _run_through_centre,
)

__all__ = [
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
    "offsets",
    "orientation_from_direction",
    "subtract_background",
]

ORIENTATIONS: tuple[str, ...] = ("columns", "rows")

_GAP_CLOSE_PX = 2  # this few below-threshold px (speckle holes) do not split a beam piece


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
    - ``ambiguous``: a second beam piece more than ``max_beam_width_px`` away was present; the
      piece nearer the running mean of the stripe was kept (A.6.3 step 4).
    - ``orientation``: ``"columns"`` (one position per image column; the stripe runs roughly
      along the image rows) or ``"rows"`` (the transpose).
    - ``estimator``: the name in :data:`ESTIMATORS` that gave ``position_px``.
    """

    position_px: np.ndarray
    peak: np.ndarray
    width_px: np.ndarray
    saturated: np.ndarray
    ambiguous: np.ndarray
    orientation: str
    estimator: str

    def __post_init__(self) -> None:
        if self.orientation not in ORIENTATIONS:
            raise ValueError(f"orientation must be one of {ORIENTATIONS}, got {self.orientation!r}")
        n = len(self.position_px)
        for name in ("peak", "width_px", "saturated", "ambiguous"):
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
    if on.dtype != off.dtype:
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
    lo = np.where(bad, n_search, np.floor(np.nan_to_num(b[:, 0])))
    hi = np.where(bad, -1, np.ceil(np.nan_to_num(b[:, 1])))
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
    band (its own array: the second-piece search writes into it and restores it); ``lo``,
    ``hi``: each line's inclusive band limits, slab indices (``lo > hi``: not searched).
    """

    beam: np.ndarray
    masked: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    s0: int


def _search_slab(on: np.ndarray, off: np.ndarray | None, orientation: str, band,
                 max_beam_width_px: float) -> _Slab:
    """Steps 1 and 2: the beam only (``on - off``, or ``on`` minus its estimated background)
    on the slab of the image that holds every line's band, with the band applied."""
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
    if off is None:
        off_s = estimate_background(on_s, orientation=orientation,
                                    max_beam_width_px=max_beam_width_px)
    else:
        off_s = np.asarray(off)[cut]
    beam = _lines_view(subtract_background(on_s, off_s), orientation)  # (n_lines, S)
    lo, hi = lo - s0, hi - s0
    if band is None:
        masked = beam.copy()
    else:
        idx = np.arange(s1 - s0, dtype=np.int16)[None, :]
        inband = (idx >= lo.astype(np.int16)[:, None])
        inband &= idx <= hi.astype(np.int16)[:, None]
        masked = np.where(inband, beam, beam.dtype.type(0))
    return _Slab(beam, masked, lo, hi, s0)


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
) -> BeamSections:
    """Cut the beam sections of lines ``rows`` around their peak pixel ``centre`` (slab index).

    ``on`` is the whole laser-on image (C-contiguous), for the saturation test; ``radius``
    px either side of the peak; ``sigma`` the beam sd, px, or None to measure it on these
    lines (:func:`_measured_sigma`).
    """
    n_search = slab.beam.shape[1]
    offs = np.arange(-radius, radius + 1)
    idx = centre[:, None] + offs[None, :]
    inside = (idx >= slab.lo[rows, None]) & (idx <= slab.hi[rows, None])
    idxc = np.clip(idx, 0, n_search - 1)
    # flat-index gathers (much faster than 2-D fancy indexing)
    vals = np.take(slab.beam.reshape(-1), rows[:, None] * n_search + idxc).astype(np.float32)
    vals[~inside] = 0.0
    full = idxc + slab.s0  # along the search axis of the whole image `on`
    flat = full * on.shape[1] + rows[:, None] if orientation == "columns" else \
        rows[:, None] * on.shape[1] + full
    raw = np.take(on.reshape(-1), flat)
    sat = (raw >= saturation_level) & inside
    any_sat_px = bool(sat.any())
    if any_sat_px:
        # a saturated pixel's value above background is unknown (>= saturation - background,
        # which varies with the background): give the whole plateau one level, so the flat
        # top is symmetric and does not lean towards the darker background
        top = np.where(sat, vals, 0.0).max(axis=1)
        vals = np.where(sat, top[:, None], vals)
    peak = vals[:, radius]
    thr = (threshold_fraction * peak).astype(np.float32)
    run = _run_through_centre(vals > thr[:, None], radius)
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
        sigma = _measured_sigma(run[~any_sat], threshold_fraction, radius)
    sig = np.full(len(rows), float(sigma))
    p = BeamSections(vals, offs, centre + slab.s0, thr, sat, core_lo, core_hi, sig)
    p._cache["run"] = run
    return p


def _measured_sigma(runs: np.ndarray, threshold_fraction: float, radius: int) -> float:
    """Beam sd, px, from the widths at the threshold of the unsaturated lines' beam pieces
    ``runs`` (m, 2 radius + 1): sampled widths are whole pixels, so a trimmed mean around their
    median, kept within sensible bounds."""
    counts = np.bincount(runs.sum(axis=1), minlength=runs.shape[1] + 1)
    counts[0] = 0  # no beam
    if counts.sum():
        med = int(np.searchsorted(np.cumsum(counts), 0.5 * counts.sum()))
        near = np.arange(len(counts))
        near = (np.abs(near - med) <= 2) * counts
        w = float((near * np.arange(len(counts))).sum() / near.sum())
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
        self.width[lines] = sections.run.sum(axis=1)
        self.saturated[lines] = (sections.saturated & sections.run).any(axis=1)
        self.peak[lines] = sections.values[:, sections.radius]

    def stripe(self, orientation: str, estimator: str) -> Stripe:
        return Stripe(self.position, self.peak, self.width, self.saturated, self.ambiguous,
                      orientation, estimator)


def _second_pieces(
    masked: np.ndarray, arg: np.ndarray, peak: np.ndarray, sel: np.ndarray, *,
    threshold_fraction: float, min_peak: float, max_beam_width_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Step 5's candidates: the lines of ``sel`` with a second, distinct beam piece.

    Each line's peak ``arg`` +- ``max_beam_width_px`` is blanked (and restored after); the
    brightest pixel left is a second piece if it counts (>= the threshold and ``min_peak``)
    and a gap below the threshold separates it from the first (else it is the wide skirt or
    plateau of the same beam). Returns those lines and their second peaks (slab indices).
    """
    half = int(math.floor(max_beam_width_px))
    n_cut = masked.shape[1]
    near = np.clip(arg[sel, None] + np.arange(-half, half + 1)[None, :], 0, n_cut - 1)
    kept = masked[sel[:, None], near]
    masked[sel[:, None], near] = 0
    arg2 = np.argmax(masked[sel], axis=1)
    rest = masked[sel, arg2].astype(np.float32)
    masked[sel[:, None], near] = kept
    is_cand = rest >= np.maximum(threshold_fraction * peak[sel], min_peak)
    if not is_cand.any():
        return np.empty(0, np.int64), np.empty(0, np.int64)
    cand, arg2 = sel[is_cand], arg2[is_cand]
    below = masked[cand] <= (threshold_fraction * peak[cand])[:, None]
    prefix = np.zeros((len(cand), n_cut + 1), np.int32)
    np.cumsum(below, axis=1, out=prefix[:, 1:])
    a = np.minimum(arg[cand], arg2) + 1
    b = np.maximum(arg[cand], arg2)
    r = np.arange(len(cand))
    distinct = prefix[r, b] - prefix[r, a] > _GAP_CLOSE_PX
    return cand[distinct], arg2[distinct].astype(np.int64)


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


def _checked_image(on: np.ndarray, off: np.ndarray | None, orientation: str, estimator: str,
                   threshold_fraction: float) -> np.ndarray:
    """``on`` as a C-contiguous grey image, after checking the arguments (ValueError)."""
    _check_orientation(orientation)
    if estimator not in ESTIMATORS:
        raise ValueError(f"unknown stripe estimator {estimator!r}; choose from "
                         f"{', '.join(ESTIMATORS)}")
    if not 0.0 < threshold_fraction < 1.0:
        raise ValueError(f"threshold_fraction must be in (0, 1), got {threshold_fraction}")
    on = np.ascontiguousarray(on)
    if on.ndim != 2:
        raise ValueError(f"expected a grey image, got shape {on.shape}")
    if off is not None and np.shape(off) != on.shape:
        raise ValueError(f"laser-on image is {on.shape}, laser-off image is {np.shape(off)}")
    return on


def extract_stripe(
    on: np.ndarray,
    off: np.ndarray | None,
    *,
    orientation: str = "columns",
    band: np.ndarray | tuple[float, float] | None = None,
    threshold_fraction: float = 0.15,
    max_beam_width_px: float = 5.0,
    estimator: str = DEFAULT_ESTIMATOR,
    saturation_level: float = 255,
    min_peak: float = 20.0,
    beam_sigma_px: float | None = None,
    running_mean_lines: int = 25,
) -> Stripe:
    """Find the laser stripe in one laser-on image (A.6.3 steps 1-4).

    - ``on``, ``off``: grey images (H, W) of one dtype, full-image px. ``off=None`` estimates
      the background from ``on`` (:func:`estimate_background`, which says what it assumes).
    - ``orientation``: ``"columns"`` gives one position per image column (the stripe runs
      roughly along the rows); ``"rows"`` one per image row. Take it from the laser geometry
      (:func:`orientation_from_direction`) or the rig config; it is never guessed here.
    - ``band``: search limits along the search axis, inclusive, full-image px: ``(lo, hi)`` for
      every line or an (n_lines, 2) array (NaN: do not search that line); see
      :func:`band_from_line`. None searches the whole line.
    - ``threshold_fraction``: the beam is what lies above this fraction of each line's peak.
    - ``max_beam_width_px``: a second piece whose peak is further than this from the kept
      piece's makes the line ``ambiguous``; it also sizes the beam-section window.
    - ``estimator``: a name in :data:`ESTIMATORS`.
    - ``saturation_level``: grey level at which the laser-on image is saturated.
    - ``min_peak``: grey levels above background a line's peak needs to count as stripe (and a
      second piece to count as one); below it the line has no stripe.
    - ``beam_sigma_px``: beam sd along the search axis, px, for the centroid window and the
      Steger smoothing; None measures it on this image (median width at the threshold).
    - ``running_mean_lines``: half-length, in lines, of the running mean that decides between
      two pieces.

    Vectorised over lines, the two-piece rule included: of the pieces of a line, the brightest
    and the brightest one apart from it are the candidates (pieces dimmer than the threshold
    or ``min_peak`` do not count).
    """
    on = _checked_image(on, off, orientation, estimator, threshold_fraction)
    slab = _search_slab(on, off, orientation, band, max_beam_width_px)
    n_lines = slab.masked.shape[0]
    arg = np.argmax(slab.masked, axis=1)
    peak = slab.masked[np.arange(n_lines), arg].astype(np.float32)
    found = _Found.empty(n_lines)
    sel = np.flatnonzero(peak >= min_peak)
    if sel.size == 0:
        return found.stripe(orientation, estimator)
    radius = int(math.ceil(max_beam_width_px)) + 4
    if beam_sigma_px is not None:
        radius = max(radius, int(math.ceil(3.0 * beam_sigma_px)) + 2)
    cut = partial(_beam_sections, slab, on, orientation, radius, threshold_fraction,
                  saturation_level)
    fn = ESTIMATORS[estimator]
    first = cut(sel, arg[sel], beam_sigma_px)
    found.fill(first, sel, fn)
    amb, second = _second_pieces(slab.masked, arg, peak, sel,
                                 threshold_fraction=threshold_fraction, min_peak=min_peak,
                                 max_beam_width_px=max_beam_width_px)
    if amb.size:
        found.ambiguous[amb] = True
        ref = _running_reference(found.position, np.isfinite(found.position) & ~found.ambiguous,
                                 running_mean_lines)[amb]
        # no reference to compare with (NaN): keep the brightest piece
        swap = np.abs(second + slab.s0 - ref) < np.abs(arg[amb] + slab.s0 - ref)
        moved = amb[swap]
        if moved.size:
            found.fill(cut(moved, second[swap], float(first.sigma_px[0])), moved, fn)
    return found.stripe(orientation, estimator)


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
