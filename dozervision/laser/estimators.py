"""Sub-pixel stripe-centre estimators (A.6.3 step 3 and better) on beam sections.

A *beam section* is the cut through the laser beam along one image line's search axis: the
background-subtracted grey levels of the pixels around the line's peak (:class:`BeamSections`
holds those of many lines at once). Every estimator maps the sections of ``m`` lines to their
sub-pixel centre offsets from the peak pixel, px; :data:`ESTIMATORS` names them (the rig
config's ``laser.stripe_estimator`` and ``reprocess --estimator`` choose one). This module needs
numpy only, so the command line can offer the names without loading OpenCV;
:func:`dozervision.laser.stripe.extract_stripe` builds the sections and applies one.

Which is best where is measured in :mod:`dozervision.laser.stripe`'s docstring.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from dozervision.laser import ESTIMATOR_NAMES

__all__ = [
    "DEFAULT_ESTIMATOR",
    "ESTIMATORS",
    "ESTIMATOR_NAMES",
    "BeamSections",
    "Estimator",
    "est_centroid",
    "est_gauss3",
    "est_mean",
    "est_steger",
]

DEFAULT_ESTIMATOR = ESTIMATOR_NAMES[0]


@dataclass(frozen=True)
class BeamSections:
    """Background-subtracted beam sections around the peak of ``m`` lines: the estimators'
    input.

    Arrays are ``(m, K)``, one row per line, ``K = 2 * R + 1`` pixels along the search axis
    centred on the line's peak pixel (offsets ``-R .. R`` px). Pixels outside the image or the
    search band are 0 and never saturated.

    - ``values``: grey levels above background (float32).
    - ``offsets``: (K,) px of each column of ``values`` relative to ``centre``.
    - ``centre``: (m,) full-image index along the search axis of each line's peak pixel.
    - ``threshold``: (m,) grey levels: the beam is what lies above it.
    - ``saturated``: (m, K) bool, the laser-on image reached the saturation level there.
    - ``core_lo``, ``core_hi``: (m,) px offsets of the first and last saturated pixel of the
      beam piece around the peak (0, 0 on an unsaturated line).
    - ``sigma_px``: (m,) beam sd along the search axis, px (from the beam width).
    """

    values: np.ndarray
    offsets: np.ndarray
    centre: np.ndarray
    threshold: np.ndarray
    saturated: np.ndarray
    core_lo: np.ndarray
    core_hi: np.ndarray
    sigma_px: np.ndarray
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def radius(self) -> int:
        return (len(self.offsets) - 1) // 2

    @property
    def core_mid(self) -> np.ndarray:
        """(m,) px offset of the middle of the saturated plateau (0 when unsaturated)."""
        return 0.5 * (self.core_lo + self.core_hi)

    @property
    def above(self) -> np.ndarray:
        """(m, K) bool: above the threshold."""
        if "above" not in self._cache:
            self._cache["above"] = self.values > self.threshold[:, None]
        return self._cache["above"]

    @property
    def run(self) -> np.ndarray:
        """(m, K) bool: the connected run of above-threshold pixels containing the peak."""
        if "run" not in self._cache:
            self._cache["run"] = _run_through_centre(self.above, self.radius)
        return self._cache["run"]

    @property
    def width(self) -> np.ndarray:
        """(m,) int: pixels in :attr:`run`."""
        if "width" not in self._cache:
            self._cache["width"] = self.run.sum(axis=1)
        return self._cache["width"]


Estimator = Callable[[BeamSections], np.ndarray]
"""Maps :class:`BeamSections` of ``m`` lines to (m,) sub-pixel offsets from ``centre``, px (NaN
where it cannot estimate)."""


def _run_through_centre(mask: np.ndarray, r: int) -> np.ndarray:
    """(m, K) bool: the connected run of ``mask`` that contains index ``r`` of each row."""
    start, stop = _run_limits(mask, r)
    return _spans(start, stop, mask.shape[1])


def _run_limits(mask: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """(start, stop) per row of ``mask`` (m, K) bool: its connected run through index ``r``
    is ``start .. stop - 1`` (``start = r + 1``, ``stop = r`` where ``mask[r]`` is False), so
    ``max(stop - start, 0)`` pixels."""
    k = mask.shape[1]
    rows = np.arange(mask.shape[0])
    fwd = mask[:, r:]
    n_f = np.argmin(fwd, axis=1)  # the first False at or after r (0 if none: checked)
    n_f[fwd[rows, n_f]] = k - r  # True there: the run reaches the end
    bwd = mask[:, r::-1]
    n_b = np.argmin(bwd, axis=1)
    n_b[bwd[rows, n_b]] = r + 1
    return r + 1 - n_b, r + n_f


def _spans(start: np.ndarray, stop: np.ndarray, k: int) -> np.ndarray:
    """(m, k) bool: True at ``start .. stop - 1`` of each row (any integers: clipped to the
    row; nothing where ``stop <= start``)."""
    if k > 256:  # a table of k + 2 rows would be large: compare instead
        j = np.arange(k)[None, :]
        return (j >= np.asarray(start)[:, None]) & (j < np.asarray(stop)[:, None])
    at_or_after = np.arange(k)[None, :] >= np.arange(k + 2)[:, None]  # row a: j >= a
    a = np.take(at_or_after, np.minimum(np.maximum(start, 0), k + 1), axis=0)
    return a > np.take(at_or_after, np.minimum(np.maximum(stop, 0), k + 1), axis=0)


def est_mean(p: BeamSections) -> np.ndarray:
    """The reference rig's estimator (A.6.3 step 3): mean index of the thresholded pixels.

    Unweighted, over the beam piece (the connected run above the threshold around the peak);
    its resolution is half a pixel at best and speckle moves whole pixels in or out.
    """
    run = p.run
    n = run.sum(axis=1)
    s = (run * p.offsets[None, :]).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, s / np.maximum(n, 1), np.nan)


def est_centroid(p: BeamSections) -> np.ndarray:
    """Intensity-weighted centroid above the threshold in a window of 3 sd around the peak.

    Weights ``max(value - threshold, 0)`` inside ``|offset - plateau middle| <= 3 sd + plateau
    half-width``: the window holds the whole above-threshold beam wherever the true centre
    lies within the peak pixel, so it does not truncate one side; on a saturated line the flat
    top is symmetric about the centre and still centres the estimate.
    """
    half = 3.0 * p.sigma_px + 0.5 * (p.core_hi - p.core_lo)
    cols = _needed(p, half)
    k = p.offsets[None, cols].astype(np.float32)
    win = np.abs(k - p.core_mid[:, None]) <= half[:, None]
    w = np.where(win, p.values[:, cols] - p.threshold[:, None], np.float32(0.0))
    np.maximum(w, 0.0, out=w)
    sw = w.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(sw > 0, (w * k).sum(axis=1) / sw, np.nan)


def _needed(p: BeamSections, half: np.ndarray) -> slice:
    """Columns of the sections within ``half`` px (per line) of some line's plateau middle."""
    k_lo = max(int(np.floor(np.min(p.core_mid - half))), -p.radius)
    k_hi = min(int(np.ceil(np.max(p.core_mid + half))), p.radius)
    return slice(k_lo + p.radius, k_hi + p.radius + 1)


def _gauss3_raw(p: BeamSections) -> np.ndarray:
    """3-point Gaussian fit (a parabola through the logs of the peak and its two neighbours).

    Exact for a sampled Gaussian; on a saturated line the top is flat and it is wrong by up
    to half the plateau (see :func:`est_gauss3`).
    """
    r = p.radius
    a = np.log(np.maximum(p.values[:, r - 1], 0.5))
    b = np.log(np.maximum(p.values[:, r], 0.5))
    c = np.log(np.maximum(p.values[:, r + 1], 0.5))
    den = a - 2.0 * b + c
    with np.errstate(invalid="ignore", divide="ignore"):
        d = 0.5 * (a - c) / den
    ok = (den < 0) & (np.abs(d) <= 1.0)
    return np.where(ok, d, np.nan)


def est_gauss3(p: BeamSections) -> np.ndarray:
    """3-point Gaussian fit; saturated lines fall back to the windowed centroid.

    A saturated peak has no curvature to fit (the log-parabola through a flat top lands
    anywhere on the plateau), so those lines are measured by :func:`est_centroid` instead;
    they remain flagged in :attr:`Stripe.saturated`.
    """
    d = _gauss3_raw(p)
    sat = (p.saturated & p.run).any(axis=1)
    if sat.any():
        d = np.where(sat, est_centroid(p), d)
    return d


_STEGER_STEPS = 3  # Newton steps from the peak pixel: quadratic convergence, < 1e-3 px left


def est_steger(p: BeamSections) -> np.ndarray:
    """1-D Steger: zero of the first derivative of the Gaussian-smoothed beam section.

    The section is taken as a sum of pixel-centred samples and smoothed with a Gaussian of sd
    matched to the beam (its own sd; on a saturated line at least ``plateau / sqrt 3``, above
    Steger's bound ``plateau / (2 sqrt 3)`` for a bar-shaped line, where the smoothed top is
    still flat). The zero of the derivative is found by three Newton steps from the plateau
    middle with the analytic first and second derivatives, so it is the zero of the
    continuous smoothed section, not of a resampled one. Uses every
    pixel of the window, below the threshold too, so it averages noise over more pixels than
    the centroid does; it is best at low noise.
    """
    plateau = (p.core_hi - p.core_lo + 1).astype(np.float64)
    s = np.maximum(p.sigma_px, np.where(plateau > 1, plateau / math.sqrt(3.0), 0.0))
    reach = 4.0 * s + 1.0
    cols = _needed(p, reach)
    k = p.offsets[None, cols].astype(np.float32)
    win = np.abs(k - p.core_mid[:, None]) <= reach[:, None]
    vals = np.where(win, p.values[:, cols], np.float32(0.0))
    x = p.core_mid.astype(np.float32)
    inv2 = (1.0 / (s * s)).astype(np.float32)[:, None]
    for _ in range(_STEGER_STEPS):
        dx = x[:, None] - k
        dx2 = dx * dx * inv2
        vg = vals * np.exp(-0.5 * dx2)
        d1 = -(vg * dx).sum(axis=1)  # S'(x), times sigma^2 sqrt(2 pi) sigma: signs only matter
        d2 = (vg * (dx2 - 1.0)).sum(axis=1)  # S''(x), times the same
        with np.errstate(invalid="ignore", divide="ignore"):
            # Newton where the smoothed section is concave, else half a pixel uphill
            step = np.where(d2 < 0, -d1 / d2, 0.5 * np.sign(d1))
        x = x + np.clip(step, -1.0, 1.0)
    x = x.astype(np.float64)
    ok = np.isfinite(x) & (np.abs(x - p.core_mid) <= 1.5 + 0.5 * plateau)
    return np.where(ok, x, np.nan)


ESTIMATORS: dict[str, Estimator] = {
    "mean": est_mean,
    "centroid": est_centroid,
    "gauss3": est_gauss3,
    "steger": est_steger,
}
"""Sub-pixel stripe-centre estimators by name (the rig config's choice)."""


if set(ESTIMATORS) != set(ESTIMATOR_NAMES):  # one list of names: dozervision.laser
    raise ImportError(f"estimators {sorted(ESTIMATORS)} differ from the names "
                      f"{sorted(ESTIMATOR_NAMES)} in dozervision/laser/__init__.py")
