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
import math
from dataclasses import dataclass

import cv2
import numpy as np

from dozervision.laser.estimators import _run_limits

__all__ = [
    "Candidates",
    "PathCosts",
    "best_path",
    "best_path_windows",
    "choice_windows",
    "diff_samples",
    "find_candidates",
    "keep_segments",
    "noise_from",
    "noise_sd",
    "refine_centres",
]


def noise_sd(beam: np.ndarray, step: int = 4) -> float:
    """Robust sd of the pixel noise of a beam-only image (n_lines, S), grey levels.

    From the differences of neighbouring pixels along the search axis on every ``step``-th
    line: ``1.4826 * median |d| / sqrt 2`` (the MAD of one pixel's noise when the background
    is smooth over two pixels; stripe and clutter are too few pixels to move the median).
    At least 0.5 levels (8-bit quantisation leaves dark, noiseless areas at a median of 0).
    The median is of (at most) 8192 of the differences, evenly spread (:func:`diff_samples`).
    """
    sub = beam[::step]
    if sub.shape[1] < 2 or sub.size == 0:
        return 0.5
    r, c = diff_samples(*sub.shape)
    return noise_from(sub[r, c + 1], sub[r, c])


def diff_samples(n: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """(line, index) of the differences ``x[line, index + 1] - x[line, index]`` of an
    (n, s) image that :func:`noise_sd` uses: every ``max(1, n (s - 1) // 8192)``-th in
    line order."""
    total = n * (s - 1)
    at = np.arange(0, total, max(1, total // 8192))
    line = at // (s - 1)
    return line, at - line * (s - 1)


def noise_from(x1: np.ndarray, x0: np.ndarray) -> float:
    """:func:`noise_sd` from the pixel pairs ``x1``, ``x0`` (levels, one pair per
    difference; the differences of small integers are counted, others taken as float32)."""
    whole = x1.dtype.kind in "iu" and x1.dtype.itemsize <= 2  # exact in float32 too
    t = np.int32 if whole else np.float32
    d = np.abs(x1.astype(t) - x0.astype(t))
    mad = _whole_median(d) if whole else float(np.median(d))
    if mad == 0.0:  # quantised: the mean of |d| of a half-normal is sd * 2 / sqrt(pi)
        mad = float(np.mean(d.astype(np.float32))) * 0.6745 * np.sqrt(np.pi) / 2.0
    return max(1.4826 * mad / np.sqrt(2.0), 0.5)


def _whole_median(d: np.ndarray) -> float:
    """``np.median`` of non-negative integers ``d`` (non-empty), from their counts."""
    below = np.cumsum(np.bincount(d))  # below[v]: how many are <= v
    n = d.size
    lo, hi = np.searchsorted(below, [(n - 1) // 2, n // 2], side="right")
    return 0.5 * float(lo + hi)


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
    ``>= threshold_fraction`` of the line's brightest candidate.
    """
    n, s = masked.shape
    src = masked if masked.dtype in (np.uint8, np.uint16, np.float32) else \
        masked.astype(np.float32)
    index = np.full((n, k), -1, np.int64)
    peak = np.zeros((n, k), np.float32)
    # the brightest pixel of a line is its first candidate (argmax: the first of a flat top)
    a0, v0 = _first_max(src)
    first = v0 >= floor
    index[:, 0] = np.where(first, a0, -1)
    peak[:, 0] = np.where(first, v0, 0.0)
    if k < 2 or s < 2:
        return _made(index, peak, sigma, signal)
    # lines with anything else bright enough beyond +- half_px of it may have more: the
    # brightest pixel left with the first's neighbourhood blanked says
    near = np.clip(a0[:, None] + np.arange(-half_px, half_px + 1)[None, :], 0, s - 1)
    every = np.arange(n)[:, None]
    work = src.copy()
    work[every, near] = 0
    rest = work.max(axis=1).astype(np.float32)
    rows = np.flatnonzero(first & (rest >= np.maximum(floor, threshold_fraction * v0)))
    if rows.size == 0:
        return _made(index, peak, sigma, signal)
    # their local maxima: first pixels of the brightest stretch within +- half_px, more than
    # half_px from the first
    sub = np.ascontiguousarray(src[rows])
    dil = cv2.dilate(sub, np.ones((1, 2 * half_px + 1), np.uint8),
                     borderType=cv2.BORDER_CONSTANT, borderValue=0)
    is_max = sub == dil
    is_max[np.arange(len(rows))[:, None], near[rows]] = False
    is_max[:, 1:] &= sub[:, 1:] != sub[:, :-1]  # the first pixel of a flat top
    work = sub * is_max if sub.dtype.kind == "u" else np.where(is_max, sub, sub.dtype.type(0))
    local = np.arange(len(rows))
    for j in range(1, k):  # the next brightest maxima, one per pass
        if 2 * len(local) > len(work):  # most lines: all of them, without a copy
            a, v = _first_max(work)
            a, v = a[local], v[local]
        else:
            a, v = _first_max(work[local])
        ok = (v >= floor) & (v >= threshold_fraction * peak[rows[local], 0])
        local, a, v = local[ok], a[ok], v[ok]
        index[rows[local], j] = a
        peak[rows[local], j] = v
        if local.size == 0:
            break
        work[local, a] = 0
    return _made(index, peak, sigma, signal)


def _first_max(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index, value as float32) of the first largest element of every row of ``a``
    (``np.argmax``; for unsigned integers through the row maxima, which is faster)."""
    if a.dtype.kind == "u":
        top = a.max(axis=1)
        return np.argmax(a == top[:, None], axis=1), top.astype(np.float32)
    at = np.argmax(a, axis=1)
    return at, a[np.arange(len(a)), at].astype(np.float32)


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
    sel = np.flatnonzero(lines)
    k = index.shape[1]
    ix, pk, sn, ce, sg = index[sel], peak[sel], snr[sel], centre[sel], cands.signal[sel]
    for i, src in enumerate(sources):
        mine = (sg == i) & (ix >= 0)
        if not mine.any():
            continue
        lo, hi = _runs(src, sel, np.where(mine, ix, -1), pk, 2 * half_px + 2)
        ce = np.where(mine, 0.5 * (lo + hi), ce)
        for j in range(1, k):
            dup = np.zeros(len(sel), bool)
            for b in range(j):  # inside the run of a brighter one
                dup |= (ix[:, j] >= lo[:, b]) & (ix[:, j] <= hi[:, b])
            dup &= mine[:, j]
            ix[dup, j], pk[dup, j], sn[dup, j], ce[dup, j] = -1, 0.0, 0.0, np.nan
    index[sel], peak[sel], snr[sel], centre[sel] = ix, pk, sn, ce
    return dataclasses.replace(cands, index=index, peak=peak, snr=snr, centre=centre)


def _runs(src: np.ndarray, lines: np.ndarray, index: np.ndarray, peak: np.ndarray, r: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) slab px of the run above half its peak around every candidate ``index``
    (m, k; -1: none, lo > hi there) of the ``lines`` (m,) of ``src``, searched within ``r``
    px."""
    n, k = index.shape
    li, ci = np.nonzero(index >= 0)
    at = index[li, ci]
    cols = np.clip(at[:, None] + np.arange(-r, r + 1)[None, :], 0, src.shape[1] - 1)
    vals = np.take(src.reshape(-1), lines[li][:, None] * src.shape[1] + cols)
    above = vals >= (0.5 * peak[li, ci])[:, None]
    start, stop = _run_limits(above, r)
    lo = np.full((n, k), 0, np.int64)
    hi = np.full((n, k), -1, np.int64)
    lo[li, ci] = at - np.maximum(r - start, 0)  # the run is start .. stop - 1 about r
    hi[li, ci] = at + np.maximum(stop - 1 - r, 0)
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
    carries the position of the best state of the line before it, so the jump after a gap
    is priced too, at most ``costs.restart_cost`` (the stripe may come back anywhere after an
    occlusion). Minimises ``sum(jump costs) - sum(scores)`` over the lines.

    The prices of every jump between the candidates of consecutive lines are computed at once
    (numpy, :func:`_jump_prices`); the loop over the lines only adds and compares plain floats
    and prices the jumps from "skip", whose position depends on the path. Up to 3 candidates
    (the default) take an unrolled loop: fewer than 3 are padded with absent ones, which
    change nothing (an absent candidate costs infinity and is never chosen).
    """
    n, k = pos.shape
    if n == 0:
        return np.full(0, -1, np.int64)
    if k < 3:
        pad = np.full((n, 3 - k), np.nan)
        pos, score = np.hstack([pos, pad]), np.hstack([score, np.zeros((n, 3 - k))])
    valid = np.isfinite(pos)
    p0 = np.where(valid, pos, 0.0)
    gains = np.where(valid, score, -np.inf)
    price = _jump_prices(p0, costs)  # [line - 1, to c, from j]
    if pos.shape[1] == 3:  # one list per line: positions, gains, prices from the line before
        into = np.concatenate([np.zeros((1, 9)), price.reshape(n - 1, 9)])
        states = _path_3(np.concatenate([p0, gains, into], axis=1).tolist(), costs)
    else:
        states = _path_any(p0.tolist(), gains.tolist(), price.tolist(), costs)
    out = np.array(states, np.int64)
    out[out == pos.shape[1]] = -1  # skipped
    return out


def best_path_windows(pos: np.ndarray, score: np.ndarray, windows: list[tuple[int, int]],
                      costs: PathCosts = PathCosts()) -> list[np.ndarray]:
    """:func:`best_path` of every stretch ``[a, b)`` of ``windows`` of the lines of ``pos``,
    ``score`` (n_lines, k), each on its own: a list of (b - a,) arrays. For 3 candidates
    the numpy part is done once for all stretches."""
    if pos.shape[1] != 3 or not windows:
        return [best_path(pos[a:b], score[a:b], costs) for a, b in windows]
    lines = np.concatenate([np.arange(a, b) for a, b in windows])
    valid = np.isfinite(pos[lines])
    p0 = np.where(valid, pos[lines], 0.0)
    gains = np.where(valid, score[lines], -np.inf)
    # prices from the line before (a stretch's first line: from the stretch before, unused)
    into = np.concatenate([np.zeros((1, 9)), _jump_prices(p0, costs).reshape(-1, 9)])
    rows = np.concatenate([p0, gains, into], axis=1).tolist()
    out, at = [], 0
    for a, b in windows:
        states = np.array(_path_3(rows[at:at + b - a], costs), np.int64)
        states[states == 3] = -1  # skipped
        out.append(states)
        at += b - a
    return out


def _path_any(p_all: list, g_all: list, price: list, costs: PathCosts) -> list[int]:
    """:func:`best_path`'s state per line (k: skip) for any number k of candidates:
    positions ``p_all``, gains ``g_all`` (-inf: none) and jump prices ``price`` as lists."""
    n, k = len(p_all), len(p_all[0])
    free, slope, skip = costs.free_px, costs.step_cost / costs.step_px, costs.skip_cost
    restart = min(costs.restart_cost, costs.step_cost)
    inf = math.inf
    back = []
    cost = [-g for g in g_all[0]] + [0.0]
    w_skip = None  # the position a skip carries (None: nothing before it)
    for i in range(1, n):
        j0 = cost.index(min(cost))  # the first best state, as a strict < over the states
        w_from = p_all[i - 1][j0] if j0 < k else w_skip
        live = [j for j in range(k) if cost[j] < inf]
        c_skip = cost[k]
        new = [inf] * (k + 1)
        arg = [j0] * (k + 1)
        for c, (gc, pc, row) in enumerate(zip(g_all[i], p_all[i], price[i - 1], strict=True)):
            if gc == -inf:
                continue
            best, bj = inf, j0
            for j in live:  # from the candidates of line i - 1
                cj = cost[j] + row[j]
                if cj < best:
                    best, bj = cj, j
            cj = c_skip  # from "skip": at most a restart
            if w_skip is not None:
                d = abs(pc - w_skip) - free
                if d > 0:
                    cj += d * slope if d * slope < restart else restart
            if cj < best:
                best, bj = cj, k
            new[c] = best - gc
            arg[c] = bj
        new[k] = cost[j0] + skip
        back.append(arg)
        w_skip = w_from
        cost = new
    return _traced(back, cost.index(min(cost)), n)


def _path_3(rows: list, costs: PathCosts) -> list[int]:
    """:func:`_path_any` unrolled for 3 candidates (state 3: skip); the same sums and
    comparisons in the same order, so the same path. ``rows``: per line the 3 positions,
    the 3 gains and the 9 jump prices from the line before, ``[to c][from j]``."""
    n = len(rows)
    free, slope, skip = costs.free_px, costs.step_cost / costs.step_px, costs.skip_cost
    restart = min(costs.restart_cost, costs.step_cost)
    inf = math.inf
    ninf = -inf
    back = []
    q = rows[0][:3]
    c0, c1, c2 = (-g for g in rows[0][3:6])
    cs = 0.0
    ws = math.nan  # the position a skip carries (NaN: nothing before it, no price)
    for i in range(1, n):
        m = min(c0, c1, c2, cs)  # the first best state
        j0 = 0 if c0 == m else 1 if c1 == m else 2 if c2 == m else 3
        w_from = q[j0] if j0 < 3 else ws
        p0, p1, p2, g0, g1, g2, t00, t01, t02, t10, t11, t12, t20, t21, t22 = rows[i]
        q = (p0, p1, p2)
        if g0 == ninf:  # no candidate 0
            n0, a0 = inf, j0
        else:
            b, a0 = c0 + t00, 0  # infinite if absent: any other state beats it
            v = c1 + t01
            if v < b:
                b, a0 = v, 1
            v = c2 + t02
            if v < b:
                b, a0 = v, 2
            if cs < b:  # from "skip" (never below cs): at most a restart (NaN: free)
                d = abs(p0 - ws) - free
                v = cs + (d * slope if d * slope < restart else restart) if d > 0 else cs
                if v < b:
                    b, a0 = v, 3
            n0 = b - g0
        if g1 == ninf:  # no candidate 1
            n1, a1 = inf, j0
        else:
            b, a1 = c0 + t10, 0  # infinite if absent: any other state beats it
            v = c1 + t11
            if v < b:
                b, a1 = v, 1
            v = c2 + t12
            if v < b:
                b, a1 = v, 2
            if cs < b:  # from "skip" (never below cs): at most a restart (NaN: free)
                d = abs(p1 - ws) - free
                v = cs + (d * slope if d * slope < restart else restart) if d > 0 else cs
                if v < b:
                    b, a1 = v, 3
            n1 = b - g1
        if g2 == ninf:  # no candidate 2
            n2, a2 = inf, j0
        else:
            b, a2 = c0 + t20, 0  # infinite if absent: any other state beats it
            v = c1 + t21
            if v < b:
                b, a2 = v, 1
            v = c2 + t22
            if v < b:
                b, a2 = v, 2
            if cs < b:  # from "skip" (never below cs): at most a restart (NaN: free)
                d = abs(p2 - ws) - free
                v = cs + (d * slope if d * slope < restart else restart) if d > 0 else cs
                if v < b:
                    b, a2 = v, 3
            n2 = b - g2
        back.append((a0, a1, a2, j0))
        c0, c1, c2, cs = n0, n1, n2, m + skip
        ws = w_from
    m = min(c0, c1, c2, cs)
    return _traced(back, 0 if c0 == m else 1 if c1 == m else 2 if c2 == m else 3, n)


def _traced(back: list, last: int, n: int) -> list[int]:
    """The states of the best path, from the state ``last`` of the last line and every
    line's back pointers ``back[i - 1][state of line i]``."""
    out = [0] * n
    s = last
    for i in range(n - 1, -1, -1):
        out[i] = s
        if i:
            s = back[i - 1][s]
    return out


def _jump_prices(p: np.ndarray, costs: PathCosts) -> np.ndarray:
    """(n_lines - 1, k, k) the price of the jump from candidate j of line i to candidate c of
    line i + 1, at ``[i, c, j]``, for candidate positions ``p`` (n_lines, k) px: free up to
    ``free_px``, then ``step_cost / step_px`` per px up to ``step_cost``, then
    ``step_cost + far_cost_per_px`` per px beyond ``step_px`` (the rule of :class:`PathCosts`)."""
    d = np.abs(p[1:, :, None] - p[:-1, None, :]) - costs.free_px
    lin = d * (costs.step_cost / costs.step_px)
    far = costs.step_cost + costs.far_cost_per_px * (d - costs.step_px)
    return np.where(d > 0, np.where(lin < costs.step_cost, lin, far), 0.0)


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
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    if n_seg == 1:  # the (upper) median
        med = np.partition(q, count[0] // 2)[count // 2]
    else:
        order = np.lexsort((q, seg))  # by segment, then snr: medians by position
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
    if n <= 2 * margin:  # as a running count over 2 margin + 1 lines, centred
        grow = np.convolve(multi.astype(np.int64), np.ones(2 * margin + 1, np.int64),
                           "same") > 0
        edges = np.diff(np.concatenate([[0], grow.astype(np.int8), [0]]))
        return list(zip(np.flatnonzero(edges == 1).tolist(),
                        np.flatnonzero(edges == -1).tolist(), strict=True))[: n]
    at = np.flatnonzero(multi)
    start = np.maximum(at - margin, 0)
    stop = np.minimum(at + margin + 1, n)
    apart = start[1:] > stop[:-1]  # a gap between the two stretches
    return list(zip(start[np.concatenate([[True], apart])].tolist(),
                    stop[np.concatenate([apart, [True]])].tolist(), strict=True))
