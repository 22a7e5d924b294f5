"""Plain pictures drawn with OpenCV: colour look-up tables, ticks, axes, colour bars, line charts.

What the height-map pictures (:mod:`dozervision.laser.heightmap_files`) need, and no more:
drawing them
here instead of with matplotlib keeps ``dozervision reprocess`` and ``diff`` from importing it
(about 0.5-1 s of start-up). Colours are RGB in look-up tables, BGR in the images drawn.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import cv2
import numpy as np

# Colour maps as RGB anchors evenly spaced over 0..1, interpolated linearly into 256 entries.
# viridis (perceptually uniform, dark purple -> yellow), sampled at 17 points (within 6/255 of
# the full table); RdBu, ColorBrewer's 11-class diverging red -> white -> blue.
COLOUR_MAPS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "viridis": (
        (68, 1, 84), (72, 24, 106), (71, 45, 123), (66, 64, 134), (59, 82, 139), (51, 99, 141),
        (44, 114, 142), (38, 130, 142), (33, 145, 140), (31, 160, 136), (40, 174, 128),
        (63, 188, 115), (94, 201, 98), (132, 212, 75), (173, 220, 48), (216, 226, 25),
        (253, 231, 37),
    ),
    "RdBu": (
        (103, 0, 31), (177, 24, 43), (214, 96, 77), (243, 164, 129), (253, 219, 199),
        (246, 247, 247), (209, 229, 240), (144, 196, 221), (67, 147, 195), (32, 101, 171),
        (5, 48, 97),
    ),
}

WHITE = (255, 255, 255)
BLACK = (0, 0, 0)
GRID_GREY = (225, 225, 225)
FONT = cv2.FONT_HERSHEY_SIMPLEX
SMALL = 0.45  # tick labels, axis labels
LARGE = 0.55  # titles
#: line colours of successive curves (BGR): blue, orange, green, red, purple
LINE_COLOURS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148))


@functools.cache
def colour_lut(name: str) -> np.ndarray:
    """(256, 3) uint8 RGB of the colour map ``name`` (a key of :data:`COLOUR_MAPS`)."""
    try:
        anchors = np.asarray(COLOUR_MAPS[name], dtype=np.float64)
    except KeyError:
        raise ValueError(f"unknown colour map {name!r}; known: {', '.join(COLOUR_MAPS)}") \
            from None
    t = np.linspace(0.0, 1.0, len(anchors))
    u = np.linspace(0.0, 1.0, 256)
    lut = np.stack([np.interp(u, t, anchors[:, k]) for k in range(3)], axis=1)
    lut = np.rint(lut).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def lut_index(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Indices 0..255 into a LUT of ``values`` scaled from ``lo..hi`` (saturating; NaN -> 0)."""
    span = hi - lo if hi > lo else 1.0
    t = np.clip((np.asarray(values, dtype=np.float64) - lo) / span, 0.0, 1.0)
    return np.rint(np.nan_to_num(t) * 255.0).astype(np.intp)


# --------------------------------------------------------------------------------------------
# Ticks and text


def nice_ticks(lo: float, hi: float, max_ticks: int = 8) -> tuple[np.ndarray, float]:
    """Round tick values within ``lo..hi`` (steps of 1, 2, 2.5 or 5 x 10^k), and the step."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return np.array([lo]), 1.0
    raw = (hi - lo) / max(1, max_ticks - 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * mag >= raw * (1 - 1e-9))
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-9, step)
    ticks[np.abs(ticks) < step * 1e-9] = 0.0  # no "-0"
    return ticks, step


def tick_label(value: float, step: float) -> str:
    """``value`` with as many decimals as ``step`` needs."""
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    if step * 10**decimals % 1 > 1e-6:  # e.g. 2.5
        decimals += 1
    return f"{value:.{decimals}f}"


def text_size(s: str, scale: float = SMALL, thickness: int = 1) -> tuple[int, int]:
    """(width, height above the baseline) of ``s`` in pixels."""
    (w, h), _ = cv2.getTextSize(s, FONT, scale, thickness)
    return w, h


def put_text(img: np.ndarray, s: str, x: float, y: float, scale: float = SMALL,
             colour: tuple[int, int, int] = BLACK, thickness: int = 1, ha: str = "left",
             va: str = "baseline") -> None:
    """Text anchored at (x, y): ``ha`` left/centre/right, ``va`` baseline/centre/top."""
    w, h = text_size(s, scale, thickness)
    dx = {"left": 0.0, "centre": -w / 2, "right": -w}[ha]
    dy = {"baseline": 0.0, "centre": h / 2, "top": h}[va]
    cv2.putText(img, s, (round(x + dx), round(y + dy)), FONT, scale, colour, thickness,
                cv2.LINE_AA)


def put_vertical_text(img: np.ndarray, s: str, x: float, y: float, scale: float = SMALL) -> None:
    """Dark text reading bottom to top, centred on (x, y) (on a light background)."""
    w, h = text_size(s, scale)
    patch = np.full((h + 8, w + 4, 3), 255, np.uint8)
    put_text(patch, s, 2, h + 3, scale)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    ph, pw = patch.shape[:2]
    x0, y0 = round(x - pw / 2), round(y - ph / 2)
    x0, y0 = max(0, x0), max(0, y0)
    region = img[y0:y0 + ph, x0:x0 + pw]
    np.minimum(region, patch[:region.shape[0], :region.shape[1]], out=region)


# --------------------------------------------------------------------------------------------
# Axes


class Axes:
    """A plot rectangle of an image (pixels ``left, top, width, height``) showing data ranges
    ``x_range`` (left to right) and ``y_range`` (bottom to top)."""

    def __init__(self, img: np.ndarray, left: int, top: int, width: int, height: int,
                 x_range: tuple[float, float], y_range: tuple[float, float]) -> None:
        self.img = img
        self.left, self.top, self.width, self.height = left, top, width, height
        self.x_range, self.y_range = x_range, y_range

    @property
    def right(self) -> int:
        return self.left + self.width

    @property
    def bottom(self) -> int:
        return self.top + self.height

    def px(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (floats) of data points."""
        (x0, x1), (y0, y1) = self.x_range, self.y_range
        u = self.left + (np.asarray(x, dtype=np.float64) - x0) / (x1 - x0) * self.width
        v = self.bottom - (np.asarray(y, dtype=np.float64) - y0) / (y1 - y0) * self.height
        return u, v

    def frame(self) -> None:
        cv2.rectangle(self.img, (self.left - 1, self.top - 1), (self.right, self.bottom), BLACK, 1)

    def x_ticks(self, labels: bool = True, grid: bool = False, max_ticks: int = 10) -> None:
        ticks, step = nice_ticks(*self.x_range, max_ticks)
        for t in ticks:
            u = round(float(self.px(t, self.y_range[0])[0]))
            if grid:
                cv2.line(self.img, (u, self.top), (u, self.bottom - 1), GRID_GREY, 1)
            cv2.line(self.img, (u, self.bottom), (u, self.bottom + 5), BLACK, 1)
            if labels:
                put_text(self.img, tick_label(t, step), u, self.bottom + 9, ha="centre", va="top")

    def y_ticks(self, grid: bool = False, max_ticks: int = 8,
                ticks: Sequence[float] | None = None) -> None:
        if ticks is None:
            values, step = nice_ticks(*self.y_range, max_ticks)
        else:
            values = np.asarray(ticks, dtype=np.float64)
            step = float(np.min(np.diff(values))) if len(values) > 1 else 1.0
        for t in values:
            v = round(float(self.px(self.x_range[0], t)[1]))
            if grid:
                cv2.line(self.img, (self.left, v), (self.right - 1, v), GRID_GREY, 1)
            cv2.line(self.img, (self.left - 6, v), (self.left - 1, v), BLACK, 1)
            put_text(self.img, tick_label(t, step), self.left - 9, v, ha="right", va="centre")

    def x_label(self, s: str) -> None:
        put_text(self.img, s, self.left + self.width / 2, self.bottom + 42, ha="centre")

    def y_label(self, s: str, offset: int = 58) -> None:
        put_vertical_text(self.img, s, self.left - offset, self.top + self.height / 2)

    def line(self, x: np.ndarray, y: np.ndarray, colour: tuple[int, int, int],
             thickness: int = 1) -> None:
        """A curve through the points, broken where y is not finite (isolated points: dots)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        ok = np.isfinite(x) & np.isfinite(y)
        if not ok.any():
            return
        u, v = self.px(np.where(ok, x, 0.0), np.where(ok, y, 0.0))
        shift = 4  # sub-pixel vertices
        pts = np.rint(np.column_stack([u, v]) * (1 << shift)).astype(np.int32)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.view(np.int8), [0]])))
        runs = []
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a == 1:
                cv2.circle(self.img, (int(pts[a, 0]), int(pts[a, 1])), (1 << shift) * thickness,
                           colour, -1, cv2.LINE_AA, shift)
            else:
                runs.append(pts[a:b].reshape(-1, 1, 2))
        if runs:
            cv2.polylines(self.img, runs, False, colour, thickness, cv2.LINE_AA, shift)


def colour_bar(img: np.ndarray, left: int, top: int, width: int, height: int, lut: np.ndarray,
               lo: float, hi: float, label: str, below: bool = False,
               above: bool = False) -> None:
    """A vertical colour scale: ``lut`` from ``lo`` (bottom) to ``hi`` (top), mm tick labels on
    its right, ``label`` beside them; a triangle at an end shows values beyond it."""
    tri = min(14, height // 8)
    bar_top, bar_h = top + tri, height - 2 * tri
    idx = np.rint(np.linspace(255, 0, bar_h)).astype(np.intp)
    strip = lut[idx][:, ::-1]  # RGB -> BGR
    img[bar_top:bar_top + bar_h, left:left + width] = strip[:, None, :]
    cv2.rectangle(img, (left - 1, bar_top - 1), (left + width, bar_top + bar_h), BLACK, 1)
    for beyond, tip_y, base_y, entry in ((above, top, bar_top - 1, 255),
                                         (below, top + height, bar_top + bar_h, 0)):
        if beyond:
            poly = np.array([[left - 1, base_y], [left + width, base_y],
                             [left + width // 2, tip_y]], np.int32)
            c = tuple(int(k) for k in lut[entry][::-1])
            cv2.fillConvexPoly(img, poly, c, cv2.LINE_AA)
            cv2.polylines(img, [poly], True, BLACK, 1, cv2.LINE_AA)
    ax = Axes(img, left, bar_top, width, bar_h, (0.0, 1.0), (lo, hi))
    ticks, step = nice_ticks(lo, hi, max(2, min(8, bar_h // 40)))
    widest = 0
    for t in ticks:
        v = round(float(ax.px(0.0, t)[1]))
        cv2.line(img, (left + width, v), (left + width + 5, v), BLACK, 1)
        s = tick_label(t, step)
        widest = max(widest, text_size(s)[0])
        put_text(img, s, left + width + 8, v, va="centre")
    put_vertical_text(img, label, left + width + 8 + widest + 14, top + height / 2)


def legend(img: np.ndarray, right: int, top: int, labels: Sequence[str],
           colours: Sequence[tuple[int, int, int]]) -> None:
    """Line samples and labels in a framed box whose top right corner is (right, top)."""
    h = text_size("Ag")[1]
    w = max(text_size(s)[0] for s in labels)
    box_w, row = w + 50, h + 10
    x0, y0 = right - box_w, top
    cv2.rectangle(img, (x0, y0), (right, y0 + row * len(labels) + 6), WHITE, -1)
    cv2.rectangle(img, (x0, y0), (right, y0 + row * len(labels) + 6), (160, 160, 160), 1)
    for k, (s, c) in enumerate(zip(labels, colours, strict=True)):
        yc = y0 + 3 + row * k + row // 2
        cv2.line(img, (x0 + 8, yc), (x0 + 36, yc), c, 2, cv2.LINE_AA)
        put_text(img, s, x0 + 42, yc, va="centre")


def encode_png(img: np.ndarray) -> bytes | None:
    """``img`` as PNG bytes (fast compression: these are small, flat pictures); None if the
    encoder fails. Written by the caller through :mod:`dozervision.outputs`."""
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return buf.tobytes() if ok else None
