"""The stripe extractor's inner functions as they were written first (plain, slower), to
prove that the faster ones in ``dozervision.laser`` give bit-identical results
(tests/test_stripe_path.py): :func:`reference_functions` maps each replaced name of
``dozervision.laser.stripe`` to its first version.

Copied unchanged from the extractor of issue 17 (``laser/stripe.py``, ``stripe_path.py``,
``estimators.py`` before the speed-up); do not "improve" them.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import cv2
import numpy as np

from dozervision.laser.estimators import BeamSections
from dozervision.laser.stripe import (
    Candidates,
    PathCosts,
    _lines_view,
    _Slab,
    _top_level,
    beam_sigma_from_width,
    estimate_background,
    subtract_background,
)


def noise_sd(beam: np.ndarray, step: int = 4) -> float:
    """Robust sd of the pixel noise of a beam-only image (n_lines, S), grey levels.

    From the differences of neighbouring pixels along the search axis on every ``step``-th
    line: ``1.4826 * median |d| / sqrt 2`` (the MAD of one pixel's noise when the background
    is smooth over two pixels; stripe and clutter are too few pixels to move the median).
    At least 0.5 levels (8-bit quantisation leaves dark, noiseless areas at a median of 0).
    """
    sub = beam[::step].astype(np.float32)
    if sub.shape[1] < 2 or sub.size == 0:
        return 0.5
    d = np.abs(np.diff(sub, axis=1)).ravel()
    d = d[:: max(1, d.size // 8192)]  # a median of 8192 values is exact enough
    mad = float(np.median(d))
    if mad == 0.0:  # quantised: the mean of |d| of a half-normal is sd * 2 / sqrt(pi)
        mad = float(np.mean(d)) * 0.6745 * np.sqrt(np.pi) / 2.0
    return max(1.4826 * mad / np.sqrt(2.0), 0.5)

def _made(index: np.ndarray, peak: np.ndarray, sigma: float, signal: int) -> Candidates:
    """Candidates from their peak pixels and levels (centre: the peak pixel)."""
    snr = peak / np.float32(sigma)
    centre = np.where(index >= 0, index, np.nan).astype(np.float64)
    return Candidates(index, peak, snr, np.full(index.shape, signal, np.int8), centre)

def find_candidates(masked: np.ndarray, *, k: int, half_px: int, floor: float, sigma: float,
                    threshold_fraction: float, signal: int = 0) -> Candidates:
    """The ``k`` brightest local maxima of every line of ``masked`` (n_lines, S), beam-only
    grey levels with 0 outside the band.

    A local maximum is the first pixel of the brightest stretch within ``half_px`` either
    side (so the maxima of one beam piece, its plateau included, are one candidate unless
    more than ``half_px`` apart); it counts at ``>= floor`` levels and at
    ``>= threshold_fraction`` of the line's brightest candidate. ``masked`` is written to and
    restored.
    """
    n, s = masked.shape
    src = masked if masked.dtype in (np.uint8, np.uint16, np.float32) else \
        masked.astype(np.float32)
    index = np.full((n, k), -1, np.int64)
    peak = np.zeros((n, k), np.float32)
    # the brightest pixel of a line is its first candidate (argmax: the first of a flat top)
    a0 = np.argmax(src, axis=1)
    v0 = src[np.arange(n), a0].astype(np.float32)
    first = v0 >= floor
    index[:, 0] = np.where(first, a0, -1)
    peak[:, 0] = np.where(first, v0, 0.0)
    if k < 2 or s < 2:
        return _made(index, peak, sigma, signal)
    # lines with anything else bright enough beyond +- half_px of it may have more: the
    # brightest pixel left with the first's neighbourhood blanked (and restored) says
    near = np.clip(a0[:, None] + np.arange(-half_px, half_px + 1)[None, :], 0, s - 1)
    every = np.arange(n)[:, None]
    work = src if src is masked else src.copy()
    kept = work[every, near]
    work[every, near] = 0
    rest = work[np.arange(n), np.argmax(work, axis=1)].astype(np.float32)
    work[every, near] = kept
    rows = np.flatnonzero(first & (rest >= np.maximum(floor, threshold_fraction * v0)))
    if rows.size == 0:
        return _made(index, peak, sigma, signal)
    sub = np.ascontiguousarray(src[rows])
    dil = cv2.dilate(sub, np.ones((1, 2 * half_px + 1), np.uint8),
                     borderType=cv2.BORDER_CONSTANT, borderValue=0)
    is_max = (sub == dil) & (np.abs(np.arange(s)[None, :] - a0[rows, None]) > half_px)
    is_max[:, 1:] &= sub[:, 1:] != sub[:, :-1]  # the first pixel of a flat top
    work = np.where(is_max, sub, sub.dtype.type(0))
    local = np.arange(len(rows))
    for j in range(1, k):  # the next brightest maxima, one per pass
        a = np.argmax(work[local], axis=1)
        v = work[local, a].astype(np.float32)
        ok = (v >= floor) & (v >= threshold_fraction * peak[rows[local], 0])
        local, a, v = local[ok], a[ok], v[ok]
        index[rows[local], j] = a
        peak[rows[local], j] = v
        if local.size == 0:
            break
        work[local, a] = 0
    return _made(index, peak, sigma, signal)

def refine_centres(cands: Candidates, sources: list[np.ndarray], lines: np.ndarray,
                   half_px: int) -> Candidates:
    """``cands`` with, on the ``lines`` (bool per line) where the path is chosen, every
    candidate's centre (the middle of its run above half its peak, in its own signal's
    beam-only slab ``sources[signal]``) and a weaker candidate inside a brighter one's run of
    the same signal dropped (the same piece). Elsewhere the centre stays the peak pixel."""
    index, peak, snr = cands.index.copy(), cands.peak.copy(), cands.snr.copy()
    centre = cands.centre.copy()
    n, k = index.shape
    for i, src in enumerate(sources):
        mine = (cands.signal == i) & (index >= 0) & lines[:, None]
        if not mine.any():
            continue
        lo, hi = _runs(src, np.where(mine, index, -1), peak, 2 * half_px + 2)
        centre = np.where(mine, 0.5 * (lo + hi), centre)
        for j in range(1, k):
            inside = (index[:, j, None] >= lo[:, :j]) & (index[:, j, None] <= hi[:, :j])
            dup = inside.any(axis=1) & mine[:, j]
            index[dup, j], peak[dup, j], snr[dup, j], centre[dup, j] = -1, 0.0, 0.0, np.nan
    return dataclasses.replace(cands, index=index, peak=peak, snr=snr, centre=centre)

def _runs(src: np.ndarray, index: np.ndarray, peak: np.ndarray, r: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) slab px of the run above half its peak around every candidate ``index``
    (n, k; -1: none, lo > hi there), searched within ``r`` px."""
    n, k = index.shape
    li, ci = np.nonzero(index >= 0)
    at = index[li, ci]
    cols = np.clip(at[:, None] + np.arange(-r, r + 1)[None, :], 0, src.shape[1] - 1)
    vals = np.take(src.reshape(-1), li[:, None] * src.shape[1] + cols)
    above = vals >= (0.5 * peak[li, ci])[:, None]
    fwd = ~above[:, r:]
    n_f = np.where(fwd.any(axis=1), fwd.argmax(axis=1), r + 1)
    bwd = ~above[:, r::-1]
    n_b = np.where(bwd.any(axis=1), bwd.argmax(axis=1), r + 1)
    lo = np.full((n, k), 0, np.int64)
    hi = np.full((n, k), -1, np.int64)
    lo[li, ci] = at - np.maximum(n_b - 1, 0)
    hi[li, ci] = at + np.maximum(n_f - 1, 0)
    return lo, hi

def best_path(pos: np.ndarray, score: np.ndarray, costs: PathCosts
              ) -> np.ndarray:
    """The chosen candidate of every line, (n_lines,) int (-1: no point), by dynamic
    programming over the lines.

    ``pos`` (n_lines, k) px candidate positions along the search axis (NaN: none), ``score``
    (n_lines, k) what each earns (>= 0). States per line: its k candidates and "skip"; a skip
    carries the position of the point before it, so the jump after a gap is priced too, at
    most ``costs.restart_cost`` (the stripe may come back anywhere after an occlusion).
    Minimises ``sum(jump costs) - sum(scores)`` over the lines. The loop runs over plain
    floats of ``k + 1`` states per line (faster than numpy on arrays this small).
    """
    n, k = pos.shape
    out = np.full(n, -1, np.int64)
    if n == 0:
        return out
    valid = np.isfinite(pos)
    p_all = np.where(valid, pos, 0.0).tolist()
    g_all = np.where(valid, score, -np.inf).tolist()
    free, slope, cap, skip = costs.free_px, costs.step_cost / costs.step_px, costs.step_cost, \
        costs.skip_cost
    restart = min(costs.restart_cost, cap)
    far, reach = costs.far_cost_per_px, costs.step_px
    back = []
    cost = [-g for g in g_all[0]] + [0.0]
    where = [*p_all[0], None]
    ks = range(k)
    states = range(k + 1)
    inf = np.inf
    for i in range(1, n):
        p, g = p_all[i], g_all[i]
        j0 = min(states, key=cost.__getitem__)
        live = [(j, cost[j], where[j]) for j in states if cost[j] < inf]
        new, arg = [inf] * k, [j0] * k
        for c in ks:
            gc = g[c]
            if gc == -inf:
                continue
            best, bj = inf, j0
            pc = p[c]
            for j, cj, w in live:
                if w is not None:
                    d = abs(pc - w) - free
                    if d > 0:
                        if j == k:  # after a gap: at most a restart
                            cj += d * slope if d * slope < restart else restart
                        else:
                            cj += d * slope if d * slope < cap else cap + far * (d - reach)
                if cj < best:
                    best, bj = cj, j
            new[c] = best - gc
            arg[c] = bj
        arg.append(j0)
        back.append(arg)
        where = [*p, where[j0]]
        cost = [*new, cost[j0] + skip]
    s = min(states, key=cost.__getitem__)
    for i in range(n - 1, -1, -1):
        out[i] = s
        if i:
            s = back[i - 1][s]
    out[out == k] = -1
    return out

def keep_segments(pos: np.ndarray, snr: np.ndarray, *, break_px: float, min_lines: int,
                  strong: float, end_fraction: float = 0.35) -> np.ndarray:
    """Bool per line: the chosen points worth keeping.

    The points (``pos`` px, NaN: none) split into segments where consecutive points jump by
    more than ``break_px`` or more than 4 lines lie between them. A segment is kept if it has
    ``min_lines`` points or more, or its median ``snr`` is at least ``strong``: short, weak
    bits apart from the stripe are clutter. A kept segment loses its faded ends: the points
    before its first and after its last point of at least ``end_fraction`` of its median
    ``snr`` (a stripe fading out at the edge of the lit area, scattered light beyond it; a
    weak stretch between strong ones stays).
    """
    have = np.flatnonzero(np.isfinite(pos))
    keep = np.zeros(len(pos), bool)
    if have.size == 0:
        return keep
    jump = np.abs(np.diff(pos[have])) > break_px
    gap = np.diff(have) > 4
    seg = np.concatenate([[0], np.cumsum(jump | gap)])
    n_seg = int(seg[-1]) + 1
    count = np.bincount(seg, minlength=n_seg)
    q = snr[have]
    order = np.lexsort((q, seg))  # by segment, then snr: medians by position
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    med = q[order][start + count // 2]
    ok = (count >= min_lines) | (med >= strong)
    solid = q >= end_fraction * med[seg]
    j = np.arange(len(have))
    first = np.minimum.reduceat(np.where(solid, j, len(have)), start)  # segments are runs
    last = np.maximum.reduceat(np.where(solid, j, -1), start)
    keep[have] = ok[seg] & (j >= first[seg]) & (j <= last[seg])
    return keep

def choice_windows(multi: np.ndarray, margin: int) -> list[tuple[int, int]]:
    """Stretches [a, b) of lines around the lines with a choice (``multi``), ``margin``
    lines either side, merged where they touch: the path is found on these only."""
    if not multi.any():
        return []
    n = len(multi)
    grow = np.convolve(multi.astype(np.int64), np.ones(2 * margin + 1, np.int64), "same") > 0
    edges = np.diff(np.concatenate([[0], grow.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(),
                    strict=True))[: n]

def _run_through_centre(mask: np.ndarray, r: int) -> np.ndarray:
    """(m, K) bool: the connected run of ``mask`` that contains index ``r`` of each row."""
    k = mask.shape[1]
    fwd = ~mask[:, r:]
    n_f = np.where(fwd.any(axis=1), fwd.argmax(axis=1), k - r)  # run covers r .. r + n_f - 1
    bwd = ~mask[:, r::-1]
    n_b = np.where(bwd.any(axis=1), bwd.argmax(axis=1), r + 1)  # ... and r - n_b + 1 .. r
    j = np.arange(k)[None, :]
    return (j >= (r + 1 - n_b)[:, None]) & (j < (r + n_f)[:, None])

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

def _noise_of(on_s: np.ndarray, off_s: np.ndarray, orientation: str) -> float:
    """The pixel noise sd, grey levels, of the beam-only image before it saturates at 0:
    from the signed ``on - off`` on every 4th line (:func:`~.stripe_path.noise_sd`)."""
    take = np.s_[:, ::4] if orientation == "columns" else np.s_[::4]
    sub = on_s[take].astype(np.float32) - np.asarray(off_s)[take].astype(np.float32)
    return noise_sd(sub.T if orientation == "columns" else sub, step=1)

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
    if off is None:
        off_s = estimate_background(on_s, orientation=orientation, length_px=open_px)
        sigma = None  # on - its opening is never negative: measured on the beam below
    else:
        off_s = np.asarray(off)[cut]
        sigma = _noise_of(on_s, off_s, orientation)
    beam = _lines_view(subtract_background(on_s, off_s), orientation)  # (n_lines, S)
    if sigma is None:
        sigma = noise_sd(beam)
    lo, hi = lo - s0, hi - s0
    if band is None:
        masked = beam.copy()
    else:
        idx = np.arange(s1 - s0, dtype=np.int16)[None, :]
        inband = (idx >= lo.astype(np.int16)[:, None])
        inband &= idx <= hi.astype(np.int16)[:, None]
        masked = np.where(inband, beam, beam.dtype.type(0))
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

def _plateau_width(on: np.ndarray, orientation: str, step: int = 4) -> float:
    """Width, px, of the saturated plateaus of a raw laser-on image along the search axis
    (90th percentile of the runs of two or more pixels at its top level, on every
    ``step``-th line; 0 if under 1 % of the lines have one): a saturated core can be far wider
    than the beam's nominal width, and sizes the background opening and the candidates."""
    lines = _lines_view(on, orientation)[::step]
    sat = lines >= _top_level(lines)
    edges = np.diff(np.pad(sat, ((0, 0), (1, 1))).astype(np.int8), axis=1)
    starts = np.flatnonzero(edges.ravel() == 1)
    ends = np.flatnonzero(edges.ravel() == -1)
    runs = ends - starts
    runs = runs[runs >= 2]
    if runs.size < 0.01 * len(lines):
        return 0.0
    return float(np.quantile(runs, 0.9))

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
    keep = seg(pos, snr) & (snr >= relative_snr * med)
    keep &= seg(np.where(keep, pos, np.nan), snr)  # what the weak points held together
    return np.where(keep, pick, -1)


def best_path_windows(pos: np.ndarray, score: np.ndarray, windows: list[tuple[int, int]],
                      costs: PathCosts) -> list[np.ndarray]:
    """The first way: :func:`best_path` on each stretch of lines in turn."""
    return [best_path(pos[a:b], score[a:b], costs) for a, b in windows]


def reference_functions() -> dict:
    """Name in ``dozervision.laser.stripe`` -> its first version."""
    return {"noise_sd": noise_sd, "find_candidates": find_candidates,
            "refine_centres": refine_centres, "best_path_windows": best_path_windows,
            "keep_segments": keep_segments, "choice_windows": choice_windows,
            "_band_limits": _band_limits, "_noise_of": _noise_of, "_search_slab": _search_slab,
            "_beam_sections": _beam_sections, "_measured_sigma": _measured_sigma,
            "_plateau_width": _plateau_width, "_trimmed": _trimmed}
