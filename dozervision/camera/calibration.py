"""Intrinsic calibration from chessboard views, with the checks a user needs to trust it.

Every error figure here is the RMS of the 2-D per-point reprojection error in px
(sqrt(mean(|observed - projected|^2)) over the points in question), the statistic OpenCV's
calibrateCamera returns. The camera model is OpenCV's (A.1-A.8).

Beyond OpenCV's calibrateCamera this module:

* rejects outlier views (RMS far above the rest) and recalibrates without them;
* reports the standard deviation of every intrinsic parameter;
* predicts each view from a calibration made without it (leave-one-view-out): a data set can
  fit itself well (low RMS) while its parameters are meaningless, and then the held-out error
  is large;
* measures how much of the image the corners covered and warns when they never reached the
  image corners, where distortion is largest.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from dozervision.camera.chessboard import board_points
from dozervision.camera.files import INTRINSIC_NAMES
from dozervision.camera.model import CalibrationInfo, CameraModel
from dozervision.errors import UserError

COVERAGE_GRID = (4, 4)  # (columns, rows) of the coarse coverage grid
OUTLIER_FACTOR = 3.0  # a view is an outlier when its RMS > 3 x the median view RMS ...
OUTLIER_MIN_EXCESS_PX = 0.3  # ... and more than 0.3 px above it
LOO_WARN_FACTOR = 2.0  # held-out error more than 2 x the fit error: over-fitted parameters
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CalibrationOptions:
    rational: bool = False  # k4-k6 (CALIB_RATIONAL_MODEL)
    fix_k3: bool = False
    zero_tangent: bool = False
    release_object: bool = False  # calibrateCameraRO: board points refined (non-flat boards)
    reject_outliers: bool = True
    leave_one_out: bool = True

    @property
    def cv_flags(self) -> int:
        f = 0
        if self.rational:
            f |= cv2.CALIB_RATIONAL_MODEL
        if self.fix_k3:
            f |= cv2.CALIB_FIX_K3
        if self.zero_tangent:
            f |= cv2.CALIB_ZERO_TANGENT_DIST
        return f

    def describe(self) -> str:
        names = [n for n in ("rational", "fix_k3", "zero_tangent", "release_object")
                 if getattr(self, n)]
        return ",".join(names) or "default"


@dataclass(frozen=True)
class ViewReport:
    name: str
    found: bool
    used: bool = False
    rms_px: float = float("nan")  # this view's RMS reprojection error in the final fit
    loo_rms_px: float = float("nan")  # RMS when predicted by a calibration without it
    dropped: str = ""  # why the view was not used
    unstable: bool = False
    subpix_shift_px: float = float("nan")
    window_px: int = 0


@dataclass(frozen=True)
class CalibrationResult:
    camera: CameraModel
    views: tuple[ViewReport, ...]
    rms_px: float
    std_intrinsics: dict[str, float]
    loo_rms_px: float  # RMS over all held-out points, px
    coverage: np.ndarray  # (rows, cols) corner counts over the coarse grid
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def used(self) -> list[ViewReport]:
        return [v for v in self.views if v.used]


class _Fit(NamedTuple):
    """One OpenCV calibration: RMS px, K, distortion, per-view poses, sd of the intrinsics,
    per-view RMS px and (calibrateCameraRO only) the refined board points."""

    rms: float
    k: np.ndarray
    d: np.ndarray
    rvecs: tuple
    tvecs: tuple
    std_i: np.ndarray
    per_view: np.ndarray
    new_obj: np.ndarray | None


def _calibrate(obj, img, size, flags, k0=None, d0=None, release_object=False,
               fixed_point=-1) -> _Fit:
    if k0 is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
        k0, d0 = k0.copy(), d0.copy()
    if release_object:
        out = cv2.calibrateCameraROExtended(
            obj, img, size, fixed_point, k0, d0, flags=flags, criteria=_CRITERIA
        )
        rms, k, d, rvecs, tvecs, new_obj, std_i, _std_e, _std_o, per_view = out
    else:
        out = cv2.calibrateCameraExtended(obj, img, size, k0, d0, flags=flags, criteria=_CRITERIA)
        rms, k, d, rvecs, tvecs, std_i, _std_e, per_view = out
        new_obj = None
    return _Fit(rms, k, d.ravel(), rvecs, tvecs, std_i.ravel(), np.ravel(per_view), new_obj)


def _view_rms(obj, img, k, d, rvec, tvec) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, d)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


def coverage_grid(corners: list[np.ndarray], image_size: tuple[int, int]) -> np.ndarray:
    """Corner counts over a COVERAGE_GRID of image cells, (rows, cols)."""
    gc, gr = COVERAGE_GRID
    w, h = image_size
    pts = np.concatenate([c.reshape(-1, 2) for c in corners]) if corners else np.zeros((0, 2))
    ci = np.clip((pts[:, 0] / w * gc).astype(int), 0, gc - 1)
    ri = np.clip((pts[:, 1] / h * gr).astype(int), 0, gr - 1)
    grid = np.zeros((gr, gc), dtype=int)
    np.add.at(grid, (ri, ci), 1)
    return grid


def calibrate_intrinsics(
    names: list[str],
    detections: list,
    pattern: tuple[int, int],
    square_mm: float,
    image_size: tuple[int, int],
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Calibrate from detections (one :class:`~dozervision.camera.chessboard.Detection` per image).

    Fits all views, drops outlier views (:func:`_fit_without_outliers`), predicts every used
    view from a calibration without it (:func:`leave_one_out_errors`) and collects the
    warnings a user needs (:func:`_warnings`). Raises UserError when fewer than 3 views are
    usable.
    """
    opts = options or CalibrationOptions()
    found = [i for i, det in enumerate(detections) if det.found]
    if len(found) < 3:
        raise UserError(
            f"only {len(found)} of {len(detections)} views have a usable board; "
            "calibration needs at least 3"
        )
    obj_one = board_points(pattern, square_mm).astype(np.float32)
    img_all = {i: detections[i].corners_px.astype(np.float32).reshape(-1, 1, 2) for i in found}
    fixed_point = pattern[0] - 1  # top-right inner corner, as OpenCV's sample does

    def fit(idx: list[int], k0=None, d0=None) -> _Fit:
        return _calibrate(
            [obj_one] * len(idx), [img_all[i] for i in idx], image_size, opts.cv_flags, k0, d0,
            opts.release_object, fixed_point,
        )

    res, used, dropped = _fit_without_outliers(fit, found, opts.reject_outliers)
    loo: dict[int, float] = {}
    if opts.leave_one_out and len(used) > 3:
        obj_pred = obj_one if res.new_obj is None else (
            np.asarray(res.new_obj, np.float32).reshape(-1, 3))
        loo_errors = leave_one_out_errors(
            obj_pred, [img_all[i] for i in used], res.k, res.d, res.rvecs, res.tvecs,
            _free_intrinsics(opts, res.d),
        )
        loo = dict(zip(used, loo_errors, strict=True))
    loo_rms = (
        float(np.sqrt(np.mean([v**2 for v in loo.values()]))) if loo else float("nan")
    )  # every view has the same number of points, so this is the RMS over all points

    names_i = INTRINSIC_NAMES[: 4 + res.d.size]
    std = {n: float(s) for n, s in zip(names_i, res.std_i[: len(names_i)], strict=False)}
    coverage = coverage_grid([img_all[i] for i in used], image_size)
    warnings = _warnings(res, std, loo_rms if loo else None, coverage, image_size, opts)
    warnings += _unstable_warning([names[i] for i in used if detections[i].unstable])

    views = _view_reports(names, detections, dict(zip(used, res.per_view, strict=True)), loo,
                          dropped)
    info = CalibrationInfo(
        date=_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        rms_px=float(res.rms), views_used=len(used), pattern=tuple(pattern),
        square_mm=float(square_mm), std_intrinsics=std,
        per_view_rms_px=tuple(float(v) for v in res.per_view), flags=opts.describe(),
    )
    camera = CameraModel(image_size, res.k, res.d, info=info)
    return CalibrationResult(camera, views, float(res.rms), std, loo_rms, coverage,
                             tuple(warnings))


def _fit_without_outliers(
    fit: Callable[..., _Fit], found: list[int], reject: bool
) -> tuple[_Fit, list[int], dict[int, str]]:
    """Fit the views ``found``, then (with ``reject``) drop the worst view while it is an outlier.

    A view is an outlier when its RMS exceeds both OUTLIER_FACTOR x the median view RMS and the
    median plus OUTLIER_MIN_EXCESS_PX; at most a quarter of the views are dropped and at least
    3 kept, each refit starting from the previous solution. Returns the last fit, the indices
    of the views it used and why each dropped view was dropped.
    """
    used = list(found)
    dropped: dict[int, str] = {}
    res = fit(used)
    max_drops = max(0, len(used) // 4)
    while reject and max_drops > 0 and len(used) > 3:
        med = float(np.median(res.per_view))
        worst = int(np.argmax(res.per_view))
        if res.per_view[worst] <= max(OUTLIER_FACTOR * med, med + OUTLIER_MIN_EXCESS_PX):
            break
        dropped[used[worst]] = (
            f"outlier: RMS {res.per_view[worst]:.3f} px vs median {med:.3f} px of the views"
        )
        used.pop(worst)
        max_drops -= 1
        res = fit(used, res.k, res.d)
    return res, used, dropped


def _warnings(
    res: _Fit, std: dict[str, float], loo_rms: float | None, coverage: np.ndarray,
    image_size: tuple[int, int], opts: CalibrationOptions,
) -> list[str]:
    """What makes the parameters of ``res`` untrustworthy: over-fitting (held-out RMS
    ``loo_rms`` px, None when not computed), poorly determined focal lengths, principal point
    or distortion terms (from their sd ``std``), and image corners the board never reached."""
    k, d, rms = res.k, res.d, res.rms
    warnings = []
    if loo_rms is not None and loo_rms > LOO_WARN_FACTOR * rms and loo_rms - rms > 0.05:
        warnings.append(
            f"held-out views are predicted with {loo_rms:.3f} px RMS against {rms:.3f} px for "
            "the fit: the parameters are over-fitted to these views; take more views, "
            "at more angles, reaching the image corners"
        )
    fx_rel = std["fx"] / k[0, 0]
    fy_rel = std["fy"] / k[1, 1]
    if max(fx_rel, fy_rel) > 0.005:
        warnings.append(
            f"focal length poorly determined: sd(fx) {std['fx']:.2f} px, sd(fy) "
            f"{std['fy']:.2f} px (> 0.5 %); tilt the board more between views"
        )
    if abs(k[0, 0] / k[1, 1] - 1.0) > 0.01:
        warnings.append(
            f"fx and fy differ by {100 * abs(k[0, 0] / k[1, 1] - 1):.1f} % (square pixels give"
            " < 1 %): the views do not constrain the focal lengths"
        )
    w, h = image_size
    if std["cx"] > 0.01 * w or std["cy"] > 0.01 * h:
        warnings.append(
            f"principal point poorly determined: sd(cx) {std['cx']:.1f} px, sd(cy) "
            f"{std['cy']:.1f} px"
        )
    for name in ("k1", "k2", "k3", "k4", "k5", "k6"):
        if name in std and std[name] > 0.5 and not (name == "k3" and opts.fix_k3):
            warnings.append(
                f"distortion {name} = {d[INTRINSIC_NAMES.index(name) - 4]:.3g} is "
                f"undetermined (sd {std[name]:.3g}); consider --fix-k3 or more views "
                "near the image corners"
            )
    corner_cells = [coverage[0, 0], coverage[0, -1], coverage[-1, 0], coverage[-1, -1]]
    if min(corner_cells) == 0:
        missing = [n for n, c in zip(("top-left", "top-right", "bottom-left", "bottom-right"),
                                     corner_cells, strict=True) if c == 0]
        warnings.append(
            "corners never reached the image corner(s) " + ", ".join(missing)
            + ", where distortion is largest: the distortion there is extrapolated"
        )
    return warnings


def _unstable_warning(unstable: list[str]) -> list[str]:
    """The warning about the used views whose corners moved between two sub-pixel windows."""
    if not unstable:
        return []
    return [
        f"corners moved > 1 px between two sub-pixel window sizes in {len(unstable)} "
        f"view(s) ({', '.join(unstable[:5])}{'...' if len(unstable) > 5 else ''}): "
        "blurred, or the board is small in the image"
    ]


def _view_reports(
    names: list[str], detections: list, per_view: dict[int, float], loo: dict[int, float],
    dropped: dict[int, str],
) -> tuple[ViewReport, ...]:
    """One report per input view; ``per_view`` and ``loo`` are RMS px by view index."""
    views = []
    for i, (name, det) in enumerate(zip(names, detections, strict=True)):
        views.append(ViewReport(
            name=name, found=det.found, used=i in per_view,
            rms_px=float(per_view.get(i, np.nan)), loo_rms_px=float(loo.get(i, np.nan)),
            dropped=dropped.get(i, "" if det.found else "board not found"),
            unstable=det.unstable if det.found else False,
            subpix_shift_px=det.subpix_shift_px, window_px=det.window_px,
        ))
    return tuple(views)


def _free_intrinsics(opts: CalibrationOptions, dist: np.ndarray) -> np.ndarray:
    """Mask over (fx, fy, cx, cy, dist...) of the parameters the calibration estimated."""
    free = np.ones(4 + dist.size, dtype=bool)
    if opts.zero_tangent:
        free[6:8] = False
    if opts.fix_k3 and dist.size >= 5:
        free[8] = False
    return free


def leave_one_out_errors(
    obj: np.ndarray,
    img: list[np.ndarray],
    k: np.ndarray,
    d: np.ndarray,
    rvecs,
    tvecs,
    free: np.ndarray,
) -> list[float]:
    """Held-out RMS error of each view, px, predicted by the calibration without it.

    The calibration without view i is one Gauss-Newton step from the full solution: the
    normal equations of the intrinsics (extrinsics eliminated view by view, a Schur
    complement) minus view i's share. From the full optimum this step lands on the
    leave-one-out optimum to second order, at the cost of one projection per view instead of
    one calibration per view. View i is then posed by solvePnP with those intrinsics and its
    RMS reprojection error is the prediction error.
    """
    shares = []
    for j, pts in enumerate(img):
        proj, jac = cv2.projectPoints(obj, rvecs[j], tvecs[j], k, d)
        r = (proj - pts).reshape(-1).astype(np.float64)
        j_e = jac[:, :6]
        j_i = jac[:, 6 : 6 + free.size][:, free]
        c_inv = np.linalg.pinv(j_e.T @ j_e)
        b = j_i.T @ j_e
        shares.append((j_i.T @ j_i - b @ c_inv @ b.T, j_i.T @ r - b @ c_inv @ (j_e.T @ r)))
    h_all = sum(s[0] for s in shares)
    g_all = sum(s[1] for s in shares)
    theta = np.concatenate([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], d])
    out = []
    for j, pts in enumerate(img):
        h = h_all - shares[j][0]
        g = g_all - shares[j][1]
        t = theta.copy()
        t[free] -= np.linalg.lstsq(h, g, rcond=None)[0]
        k_j = np.array([[t[0], 0.0, t[2]], [0.0, t[1], t[3]], [0.0, 0.0, 1.0]])
        d_j = t[4:]
        _ok, rv, tv = cv2.solvePnP(
            obj, pts, k_j, d_j, rvecs[j].copy(), tvecs[j].copy(), useExtrinsicGuess=True,
            flags=cv2.SOLVEPNP_ITERATIVE,
        )
        out.append(_view_rms(obj, pts, k_j, d_j, rv, tv))
    return out
