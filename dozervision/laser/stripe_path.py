"""Choosing the stripe across lines: candidate pieces, the image's noise and the best path.

A real laser-on image has, on most lines, more than one bright piece: the stripe, speckle
and clutter on a textured floor, marker edges, a reflection. Judged line by line (the
brightest piece, or the piece nearer a running mean, A.6.3 step 4) the wrong one is often
taken. Here every line keeps up to ``k`` candidate pieces (:func:`find_candidates`: local
maxima of the beam-only image, at least ``noise_k`` noise sd above background, :func:`noise_sd`)
and the stripe is the path through them that is strong and continuous (:func:`best_path`):
dynamic programming over the lines, each candidate earning its strength (its signal-to-noise
ratio, capped, so a reflection brighter than the stripe earns no more than the stripe) and
each change of position between consecutive points costing in proportion to the jump, capped:
a real depth step (the stripe moving onto material) costs a fixed price that the lines
beyond it repay, a lone bright speck does not. A line may have no point (the path "skips"
it, earning nothing).

Pure functions of numpy arrays; the only loop is the path's, over the lines with a choice
to make (and a few around them), on plain floats of ``k + 1`` states per line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = [
    "Candidates",
    "PathCosts",
    "best_path",
    "choice_windows",
    "find_candidates",
    "keep_segments",
    "noise_sd",
    "refine_centres",
]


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


@dataclass(frozen=True)
class Candidates:
    """Up to ``k`` candidate pieces per line, brightest first. Arrays (n_lines, k):

    - ``index``: peak pixel along the search axis, slab index (-1: no candidate);
    - ``peak``: beam-only level at the peak, grey levels (0 where none);
    - ``snr``: ``peak`` over the signal's noise sd (0 where none);
    - ``signal``: which signal (index) the candidate comes from;
    - ``centre``: middle of the piece's run above half its peak, slab px (float; a saturated
      plateau's middle, not its first pixel), what the path compares between lines;
    - ``colour``: for a candidate of the first signal (grey), how much of the laser's colour
      is on and around it, 0-1: the colour excess's beam-only level within a few beam widths,
      over the typical (median) level of the excess's own strongest pieces (None: one
      signal).
    """

    index: np.ndarray
    peak: np.ndarray
    snr: np.ndarray
    signal: np.ndarray
    centre: np.ndarray
    colour: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        return self.index >= 0

    @staticmethod
    def merge(parts: list[Candidates], k: int, near_px: float) -> Candidates:
        """The ``k`` candidates of highest ``snr`` of several signals' candidates (one slab),
        per line. A candidate of a later signal within ``near_px`` of one of the first is the
        same piece seen again (a coloured halo beside a white core) and is dropped: the first
        signal's stands for it."""
        first = parts[0].index
        drop = [np.zeros(first.shape, bool)]
        for p in parts[1:]:
            d = np.abs(p.index[:, :, None] - first[:, None, :])
            same = (d <= near_px) & (first[:, None, :] >= 0) & (p.index >= 0)[:, :, None]
            drop.append(same.any(axis=2))
        gone = np.concatenate(drop, axis=1)
        idx = np.concatenate([p.index for p in parts], axis=1)
        idx = np.where(gone, -1, idx)
        peak = np.where(gone, 0.0, np.concatenate([p.peak for p in parts], axis=1))
        snr = np.where(gone, 0.0, np.concatenate([p.snr for p in parts], axis=1))
        sig = np.concatenate([p.signal for p in parts], axis=1)
        centre = np.where(gone, np.nan, np.concatenate([p.centre for p in parts], axis=1))
        order = np.argsort(-snr, axis=1, kind="stable")[:, :k]

        def take(a: np.ndarray) -> np.ndarray:
            return np.take_along_axis(a, order, axis=1)

        return Candidates(take(idx), take(peak), take(snr), take(sig), take(centre))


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


def _made(index: np.ndarray, peak: np.ndarray, sigma: float, signal: int) -> Candidates:
    """Candidates from their peak pixels and levels (centre: the peak pixel)."""
    snr = peak / np.float32(sigma)
    centre = np.where(index >= 0, index, np.nan).astype(np.float64)
    return Candidates(index, peak, snr, np.full(index.shape, signal, np.int8), centre)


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


@dataclass(frozen=True)
class PathCosts:
    """The path's prices, in units of one full-strength point.

    - ``snr_full``: signal-to-noise ratio at which a candidate earns the full 1 (weaker ones
      earn ``snr / snr_full``);
    - ``free_px``: jumps up to this many px between consecutive points are free (the stripe's
      own slope and jitter);
    - ``step_px``, ``step_cost``: a jump costs ``step_cost * (|jump| - free_px) / step_px``, at
      most ``step_cost`` plus ``far_cost_per_px`` per px beyond: a real depth step costs about
      ``step_cost`` points, repaid by the lines beyond it, and where the stripe steps, a
      parallel reflection further off costs more to step onto than the stripe's own step;
    - ``skip_cost``: a line without a point, beside lines with points, costs this much (it
      keeps a weak stretch of stripe from being dropped for a brief strong one elsewhere);
    - ``restart_cost``: the most a jump costs after lines without a point (an occlusion: the
      stripe comes back where the surface is);
    - ``colour``: with a colour frame's two signals (grey, then the laser colour's excess),
      the share of a point's worth that is colour evidence: a grey piece earns
      ``1 - colour`` times its strength plus ``colour`` times that of the excess on the same
      piece (the piece has the laser's colour), a piece only the excess sees ``colour``
      times its strength. A bright white object (a pipe, a lamp's glare) then earns less
      than a faint red line beside it, and a white core with a red halo earns most.
    """

    snr_full: float = 20.0
    free_px: float = 1.5
    step_px: float = 6.0
    step_cost: float = 4.0
    skip_cost: float = 0.0
    restart_cost: float = 4.0
    far_cost_per_px: float = 0.02
    colour: float = 0.6


def best_path(pos: np.ndarray, score: np.ndarray, costs: PathCosts = PathCosts()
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
