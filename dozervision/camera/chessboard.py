"""Chessboard corner detection: detector, deterministic corner order, adaptive sub-pixel window.

``pattern`` is (columns, rows) of inner corners, as OpenCV counts them. Corners come back as
an (rows*cols, 2) float64 array of pixel positions in the *canonical order*: row-major from
inner corner 0, with (i, j) -> board point (i * square, j * square, 0) and a right-handed board
frame whose Z points into the board (OpenCV's convention), see
:func:`normalize_corner_order`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DETECTORS = ("classic", "sb")

# half-window of cornerSubPix as a fraction of the smallest corner spacing in the view: a
# window that reaches the neighbouring corners drags the estimate towards them
SUBPIX_WINDOW_FRACTION = 0.35
SUBPIX_CHECK_FRACTION = 0.2  # the second, smaller window used to flag unstable views
UNSTABLE_SHIFT_PX = 1.0
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


@dataclass(frozen=True)
class Detection:
    """The chessboard found (or not) in one image."""

    found: bool
    corners_px: np.ndarray | None = None  # (rows*cols, 2), canonical order
    spacing_px: float = float("nan")  # smallest distance between neighbouring corners
    window_px: int = 0  # cornerSubPix half-window used
    subpix_shift_px: float = float("nan")  # max corner move between the two window sizes
    order_rule: str = ""  # how the 180-degree ambiguity was resolved: "colour" or "image"

    @property
    def unstable(self) -> bool:
        """Corners moved more than ~1 px between two window sizes: a blurred or odd view."""
        return bool(self.subpix_shift_px > UNSTABLE_SHIFT_PX)


def board_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner corners in the board frame, canonical order: (rows*cols, 3) float64 mm.

    Corner (i, j), i along a row, sits at (i * square, j * square, 0), row-major (i fastest).
    """
    cols, rows = pattern
    j, i = np.mgrid[0:rows, 0:cols]
    return np.stack([i.ravel(), j.ravel(), np.zeros(i.size)], axis=-1) * float(square_mm)


def min_corner_spacing(corners_px: np.ndarray, pattern: tuple[int, int]) -> float:
    """Smallest distance between neighbouring inner corners along rows and columns, px."""
    cols, rows = pattern
    g = corners_px.reshape(rows, cols, 2)
    d_row = np.linalg.norm(np.diff(g, axis=1), axis=-1)
    d_col = np.linalg.norm(np.diff(g, axis=0), axis=-1)
    return float(min(d_row.min(), d_col.min()))


def _square_mean(gray: np.ndarray, g: np.ndarray, j: int, i: int) -> float:
    """Mean grey level near the centre of the square between corners (j,i) and (j+1,i+1)."""
    centre = g[j : j + 2, i : i + 2].reshape(-1, 2).mean(axis=0)
    half = max(1, int(0.15 * np.linalg.norm(g[j, i + 1] - g[j, i])))
    x, y = int(round(centre[0])), int(round(centre[1]))
    patch = gray[max(0, y - half) : y + half + 1, max(0, x - half) : x + half + 1]
    return float(patch.mean()) if patch.size else float("nan")


def normalize_corner_order(
    corners_px: np.ndarray, pattern: tuple[int, int], gray: np.ndarray
) -> tuple[np.ndarray, str]:
    """Put detected corners in the canonical order, whatever order the detector used.

    The two OpenCV detectors (and one detector on different views) return the grid starting
    from different corners, sometimes mirrored. The canonical order is:

    1. right-handed as seen from the front: the image cross product of the row direction and
       the column direction is positive (a mirrored grid has its rows reversed);
    2. if the pattern has an odd number of squares along one side only (cols + rows odd), the
       square between corners 0, 1, cols and cols + 1 is the black one: the order is tied to
       the printed board (``order_rule = "colour"``);
    3. otherwise (both counts odd or both even: the board is symmetric under a half turn)
       corner 0 is the one nearest the image's top-left corner (``order_rule = "image"``).
       For a board lying on the floor under a fixed camera this is deterministic, so the
       world origin and axes of a floor pose never flip between runs.

    Returns the reordered (N, 2) corners and the rule used.
    """
    cols, rows = pattern
    g = np.asarray(corners_px, dtype=np.float64).reshape(rows, cols, 2)

    def handed(grid: np.ndarray) -> float:
        e_i = grid[0, -1] - grid[0, 0]
        e_j = grid[-1, 0] - grid[0, 0]
        return float(e_i[0] * e_j[1] - e_i[1] * e_j[0])

    if handed(g) < 0:
        g = g[::-1]  # mirror: reverse the rows
    candidates = [g, g[::-1, ::-1]]
    if cols == rows:  # square grids can also come turned by a quarter
        q = np.transpose(g, (1, 0, 2))[:, ::-1]
        candidates += [q, q[::-1, ::-1]]
    if (cols + rows) % 2 == 1 and cols >= 3 and rows >= 2:
        # square (0,0) must be darker than its neighbour (0,1)
        def darkness(grid: np.ndarray) -> float:
            return _square_mean(gray, grid, 0, 1) - _square_mean(gray, grid, 0, 0)

        best = max(candidates, key=darkness)
        return best.reshape(-1, 2).copy(), "colour"
    best = min(candidates, key=lambda grid: float(grid[0, 0, 0] + grid[0, 0, 1]))
    return best.reshape(-1, 2).copy(), "image"


def refine_corners(gray: np.ndarray, corners_px: np.ndarray, half_window: int) -> np.ndarray:
    """cornerSubPix with a (2*half_window+1)^2 window; returns refined (N, 2) float64."""
    pts = np.ascontiguousarray(corners_px, dtype=np.float32).reshape(-1, 1, 2)
    w = max(1, int(half_window))
    cv2.cornerSubPix(gray, pts, (w, w), (-1, -1), _SUBPIX_CRITERIA)
    return pts.reshape(-1, 2).astype(np.float64)


def detect_chessboard(
    gray: np.ndarray,
    pattern: tuple[int, int],
    detector: str = "classic",
    window_fraction: float = SUBPIX_WINDOW_FRACTION,
) -> Detection:
    """Find the inner corners of a ``pattern`` (cols, rows) chessboard in a grey image.

    ``classic`` is findChessboardCorners followed by cornerSubPix with a half-window of
    ``window_fraction`` x the smallest corner spacing in this view (the board's size in the
    image, not a fixed pixel count); ``sb`` is findChessboardCornersSB, whose corners are
    already sub-pixel. Both are checked with a second, smaller window to flag unstable views.
    """
    if gray.ndim != 2:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    size = (int(pattern[0]), int(pattern[1]))
    if detector == "classic":
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        found, corners = cv2.findChessboardCorners(gray, size, flags=flags)
    elif detector == "sb":
        flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        found, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
    else:
        raise ValueError(f"unknown detector {detector!r}; choose one of {DETECTORS}")
    if not found or corners is None or len(corners) != size[0] * size[1]:
        return Detection(found=False)
    pts, rule = normalize_corner_order(corners.reshape(-1, 2), size, gray)
    spacing = min_corner_spacing(pts, size)
    window = max(2, int(round(window_fraction * spacing)))
    check_window = max(1, int(round(SUBPIX_CHECK_FRACTION * spacing)))
    if detector == "classic":
        refined = refine_corners(gray, pts, window)
        check = refine_corners(gray, pts, check_window)
    else:
        refined = pts
        check = refine_corners(gray, pts, check_window)
        window = 0
    shift = float(np.max(np.linalg.norm(refined - check, axis=-1)))
    return Detection(True, refined, spacing, window, shift, rule)
