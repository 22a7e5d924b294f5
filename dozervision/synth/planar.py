"""Planar scenes: a chessboard on a plane, seen through the rays of :mod:`.render`.

Board frame (OpenCV's convention for calibration targets): inner corner (i, j) sits at
(i * square, j * square, 0) mm, i along a row (columns of the pattern), j down the rows, Z
into the board. The square outside inner corner 0, diagonally, is black, and so is the square
between corners 0, 1, cols and cols + 1 - the canonical orientation that
:func:`dozervision.camera.chessboard.normalize_corner_order` restores.

Edges are box-filtered per sample from the sample's footprint on the board, so with 3 x 3
samples per pixel the rendered edge positions are exact to a few thousandths of a pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dozervision.camera.chessboard import board_points
from dozervision.synth.render import downsample, sample_rays


@dataclass(frozen=True)
class Chessboard:
    """A printed chessboard: ``cols x rows`` inner corners, squares of ``square_mm``."""

    cols: int
    rows: int
    square_mm: float
    margin_squares: float = 0.8  # white border around the squares
    black: float = 25.0  # grey level of a black square under full light
    white: float = 215.0

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame, (rows*cols, 3) mm, canonical order."""
        return board_points((self.cols, self.rows), self.square_mm)

    def outline_mm(self) -> np.ndarray:
        """The four outer corners of the printed board (incl. margin), board frame, mm."""
        lo = -(1.0 + self.margin_squares)
        hx, hy = self.cols + self.margin_squares, self.rows + self.margin_squares
        pts = np.array([[lo, lo], [hx, lo], [hx, hy], [lo, hy]]) * self.square_mm
        return np.hstack([pts, np.zeros((4, 1))])


def _box_step(t: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """Box-filtered unit step at t = 0: 0 -> 1 across [-w, w]."""
    return np.clip(0.5 + t / (2.0 * half_width), 0.0, 1.0)


def _box_square_wave(a: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """Box-filtered (-1)**floor(a), for filter half-widths below 0.5."""
    n = np.rint(a)
    sign = np.where(np.mod(n, 2) == 0, 1.0, -1.0)
    return sign * np.clip((a - n) / half_width, -1.0, 1.0)


def board_coordinates(
    xy: np.ndarray, rotation: np.ndarray, translation_mm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect camera rays (x', y', 1) with the plane Z_board = 0.

    ``rotation``/``translation_mm`` map board -> camera. Returns board X, Y (mm) and a mask
    of samples whose ray hits the front of the plane.
    """
    r = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation_mm, dtype=np.float64)
    n = r[:, 2]
    x, y = xy[..., 0], xy[..., 1]
    n_dot_d = n[0] * x + n[1] * y + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / n_dot_d  # ray parameter: camera point = s * (x', y', 1)
    hit = np.isfinite(s) & (s > 0)
    r0, r1 = r[:, 0], r[:, 1]
    bx = s * (r0[0] * x + r0[1] * y + r0[2]) - r0 @ t
    by = s * (r1[0] * x + r1[1] * y + r1[2]) - r1 @ t
    return bx, by, hit


def render_chessboard(
    camera,
    board: Chessboard,
    rotation: np.ndarray,
    translation_mm: np.ndarray,
    background: float | np.ndarray = 90.0,
    supersample: int = 3,
) -> np.ndarray:
    """Ideal radiance (H, W) of ``board`` at pose (board -> camera) over ``background``."""
    xy = sample_rays(camera, supersample)
    bx, by, hit = board_coordinates(xy, rotation, translation_mm)
    a = np.where(hit, bx / board.square_mm, 1e6)
    b = np.where(hit, by / board.square_mm, 1e6)
    # footprint of one sample on the board, in squares (half-width of its box filter)
    ga_v, ga_u = np.gradient(a)
    gb_v, gb_u = np.gradient(b)
    wa = np.maximum(0.5 * (np.abs(ga_u) + np.abs(ga_v)), 1e-6)
    wb = np.maximum(0.5 * (np.abs(gb_u) + np.abs(gb_v)), 1e-6)
    wa = np.minimum(wa, 0.49)
    wb = np.minimum(wb, 0.49)
    black_frac = 0.5 + 0.5 * _box_square_wave(a, wa) * _box_square_wave(b, wb)
    lo_sq, hi_a, hi_b = -1.0, float(board.cols), float(board.rows)
    in_sq = (
        _box_step(a - lo_sq, wa) * _box_step(hi_a - a, wa)
        * _box_step(b - lo_sq, wb) * _box_step(hi_b - b, wb)
    )
    m = board.margin_squares
    in_board = (
        _box_step(a - (lo_sq - m), wa) * _box_step(hi_a + m - a, wa)
        * _box_step(b - (lo_sq - m), wb) * _box_step(hi_b + m - b, wb)
    )
    printed = board.white + (board.black - board.white) * black_frac * in_sq
    board_part = downsample(printed * in_board, supersample)
    coverage = downsample(in_board, supersample)
    return board_part + (1.0 - coverage) * np.asarray(background, dtype=np.float64)
