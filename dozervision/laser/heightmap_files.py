"""Height-map files: ``.npz`` arrays, PNG pictures, PLY point clouds, the mean-height plot.

OpenCV (the pictures, :mod:`dozervision.laser.cvplot`) and open3d are imported inside the functions
that need them, so importing this module (and the tracker) stays fast. Every bad file is a
one-line :class:`UserError` naming it.

Every file is written through :mod:`dozervision.outputs` (a temporary file, fsynced, renamed:
on a full disk the old file stays). The ``*_bytes`` functions give a file's contents, for a
caller that commits several files together (:class:`dozervision.outputs.OutputSet`); the
``save_*`` functions write one file (creating its directory).

The ``.npz`` format (numpy ``savez_compressed``, read without pickle):

====================  ===========  =======  =====================================================
key                   shape        dtype    meaning
====================  ===========  =======  =====================================================
``height_mm``         (ny, nx)     float64  mean height of each cell, mm, world Z up; NaN unknown
``x_mm``              (nx,)        float64  cell centres along world X, mm, step ``cell_mm``
``y_mm``              (ny,)        float64  cell centres along world Y, mm, step ``cell_mm``
``count``             (ny, nx)     int64    points averaged in the cell (0: not measured)
``filled``            (ny, nx)     bool     value from the small-hole fill, not measured
``cell_mm``           ()           float64  side of a square cell, mm
``points_outside``    ()           int64    points outside the grid or not finite (optional)
``format``            ()           str      ``"dozervision.laser.heightmap"`` (optional)
``version``           ()           int64    1 (optional)
``placement_name``    ()           str      the floor board placement of the scan camera's floor
                                            pose (``calibrate-floor --placement``; optional)
``placement_pattern`` (2,)         int64    that board's inner corners, columns and rows
``placement_square``  ()           float64  that board's square, mm
====================  ===========  =======  =====================================================

A file without the ``placement_*`` keys (written before they existed, or from a camera file
without a placement) reads the same; :func:`load_placement` gives None for it.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dozervision.errors import UserError
from dozervision.laser.heightmap import HeightMap, height_difference, mean_height_along_x

if TYPE_CHECKING:
    from dozervision.camera.files import BoardPlacement

FORMAT = "dozervision.laser.heightmap"
VERSION = 1
REQUIRED_KEYS = ("height_mm", "x_mm", "y_mm", "count", "filled", "cell_mm")
#: colour of unknown cells in pictures
UNKNOWN_COLOUR = (0.6, 0.6, 0.6)
HEIGHT_CMAP = "viridis"
DIFF_CMAP = "RdBu"  # red: surface lowered (material removed), blue: raised (added)


# --------------------------------------------------------------------------------------------
# npz
# --------------------------------------------------------------------------------------------


def npz_bytes(hm: HeightMap, placement: BoardPlacement | None = None) -> bytes:
    """The ``.npz`` file of a height map (compressed; keys in the module docstring), with the
    scan camera's floor board ``placement`` when given."""
    buf = io.BytesIO()
    extra = {} if placement is None else {
        "placement_name": np.str_(placement.name),
        "placement_pattern": np.array(placement.pattern, dtype=np.int64),
        "placement_square": np.float64(placement.square_mm)}
    np.savez_compressed(
        buf, height_mm=hm.height_mm, x_mm=hm.x_mm, y_mm=hm.y_mm, count=hm.count,
        filled=hm.filled, cell_mm=np.float64(hm.cell_mm),
        points_outside=np.int64(hm.points_outside), format=np.str_(FORMAT),
        version=np.int64(VERSION), **extra,
    )
    return buf.getvalue()


def load_placement(path: str | os.PathLike[str]) -> BoardPlacement | None:
    """The floor board placement a height map file records (None if it records none or cannot
    be read: :func:`load_npz` reports a bad file)."""
    from dozervision.camera.files import BoardPlacement

    try:
        with np.load(path, allow_pickle=False) as data:
            if "placement_name" not in data.files:
                return None
            pattern = data["placement_pattern"].astype(int).tolist()
            return BoardPlacement(str(data["placement_name"]), (pattern[0], pattern[1]),
                                  float(data["placement_square"]))
    except (OSError, ValueError, KeyError, IndexError, TypeError, AttributeError,
            zipfile.BadZipFile, zlib.error, EOFError):
        return None


def _save(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` safely (:func:`dozervision.outputs.write_bytes`), creating
    its directory; a problem is a UserError naming the file."""
    from dozervision.outputs import write_bytes

    path = Path(path)
    if path.parent != Path():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"{path}: cannot create its directory ({exc.strerror or exc})") \
                from None
    return write_bytes(path, data)


def save_npz(hm: HeightMap, path: str | os.PathLike[str],
             placement: BoardPlacement | None = None) -> Path:
    """Write a height map to ``path`` (``.npz``, compressed; keys in the module docstring),
    with the scan camera's floor board ``placement`` when given."""
    return _save(path, npz_bytes(hm, placement))


#: how the files a height map could be mistaken for begin
_ZIP_MAGIC = b"PK\x03\x04"
_NPY_MAGIC = b"\x93NUMPY"


def _not_npz(head: bytes) -> str | None:
    """What a file that begins with ``head`` is, when it cannot be an ``.npz`` (a zip archive
    of ``.npy`` arrays): a message, or None when it may be one."""
    if head.startswith(_ZIP_MAGIC):
        return None
    if head.startswith(_NPY_MAGIC):
        return "not a height map (a bare .npy array, not an .npz)"
    if not head:
        return "not a height map (.npz): the file is empty"
    try:
        head.decode("utf-8")
        return ("not a height map (.npz, a zip archive of arrays): it is a text file; height "
                "maps are written by `dozervision reprocess` (heightmap.npz)")
    except UnicodeDecodeError:
        return "not a height map (.npz): not a zip archive of arrays"


def load_npz(path: str | os.PathLike[str]) -> HeightMap:
    """Read a height map written by :func:`save_npz`; any problem is a UserError naming it."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: height map not found")
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not a height map (.npz)")
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise UserError(f"{path}: cannot read height map ({exc.strerror or exc})") from None
    problem = _not_npz(head)
    if problem is not None:
        raise UserError(f"{path}: {problem}")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise UserError(f"{path}: not a height map (a bare .npy array, not an .npz)")
        with data:
            arrays = {k: data[k] for k in data.files}
    except UserError:
        raise
    except OSError as exc:
        raise UserError(f"{path}: cannot read height map ({exc.strerror or exc})") from None
    except (ValueError, zipfile.BadZipFile, zlib.error, EOFError) as exc:
        raise UserError(f"{path}: not a height map (.npz): {_npz_problem(exc)}") from None
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise UserError(f"{path}: not a height map (missing {', '.join(missing)})")
    fmt = arrays.get("format")
    if fmt is not None and str(fmt) != FORMAT:
        raise UserError(f"{path}: not a height map (format '{fmt}')")
    version = arrays.get("version")
    if version is not None and int(version) > VERSION:
        raise UserError(f"{path}: height map format version {int(version)} is newer than "
                        f"this dozervision reads ({VERSION})")
    try:
        cell = arrays["cell_mm"]
        if cell.shape != () or cell.dtype.kind not in "fiu":
            raise ValueError("cell_mm must be one number")
        for k in ("height_mm", "x_mm", "y_mm"):
            if arrays[k].dtype.kind not in "fiu":
                raise ValueError(f"{k} must hold numbers")
        outside = arrays.get("points_outside", np.int64(0))
        return HeightMap(arrays["height_mm"], arrays["x_mm"], arrays["y_mm"], arrays["count"],
                         arrays["filled"], float(cell), int(outside))
    except (ValueError, TypeError) as exc:
        raise UserError(f"{path}: not a valid height map: {_first_line(exc)}") from None


def _npz_problem(exc: BaseException) -> str:
    """numpy's reason a zip is not an npz, in our words (numpy suggests ``allow_pickle``, which
    would let a file run code: an array of Python objects is simply not a height map)."""
    text = _first_line(exc)
    if "allow_pickle" in text or "pickled" in text:
        return "it holds Python objects, not arrays of numbers"
    return text


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# --------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------

#: width of a map picture's plot area, pixels (the map is scaled to it, cells kept square)
MAP_WIDTH_PX = 1200
MAP_MAX_HEIGHT_PX = 800
_MAP_MARGINS = (80, 62, 150, 58)  # left, top, right (colour bar), bottom, pixels


def _robust_range(values: np.ndarray, symmetric: bool) -> tuple[float, float, str]:
    """Colour limits from the 0.5/99.5 percentiles, and which ends have values beyond them
    ('neither', 'min', 'max' or 'both')."""
    if values.size == 0:
        return (-1.0, 1.0, "neither") if symmetric else (0.0, 1.0, "neither")
    lo, hi = _percentiles(values, (0.5, 99.5))
    if symmetric:
        m = max(abs(lo), abs(hi), 1e-3)
        lo, hi = -m, m
    if hi - lo < 1e-3:
        lo, hi = lo - 0.5, hi + 0.5
    below, above = values.min() < lo, values.max() > hi
    extend = {(False, False): "neither", (True, False): "min", (False, True): "max",
              (True, True): "both"}[(bool(below), bool(above))]
    return float(lo), float(hi), extend


def _percentiles(values: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """``np.percentile(values, qs)`` (linear interpolation) from a partial sort: a fraction of
    its time, and without the numpy.ma import it costs on the first call (about 60 ms)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    pos = [q / 100.0 * (v.size - 1) for q in qs]
    ks = sorted({min(v.size - 1, k) for p in pos for k in (math.floor(p), math.floor(p) + 1)})
    part = np.partition(v, ks)
    out = []
    for p in pos:
        k = math.floor(p)
        a, b = part[k], part[min(v.size - 1, k + 1)]
        out.append(float(a + (b - a) * (p - k)))
    return out


def _map_size(hm: HeightMap) -> tuple[int, int]:
    """Plot area (width, height) in pixels: square cells, a whole number of pixels per cell
    where the grid is smaller than the area."""
    ny, nx = hm.shape
    scale = min(MAP_WIDTH_PX / nx, MAP_MAX_HEIGHT_PX / ny)
    if scale >= 1:
        scale = math.floor(scale)
    return max(1, round(nx * scale)), max(1, round(ny * scale))


def _draw_map(hm: HeightMap, values: np.ndarray, cmap_name: str, symmetric: bool,
              label: str, title: str | None, sub: str):
    """The picture (BGR) of ``values`` on ``hm``'s grid: top view (X right, Y up), unknown
    cells grey, mm axes, a colour bar; the colour range from :func:`_robust_range`."""
    import cv2

    from dozervision.laser import cvplot

    lut = cvplot.colour_lut(cmap_name)
    finite = np.isfinite(values)
    lo, hi, extend = _robust_range(values[finite], symmetric)
    cells = lut[:, ::-1][cvplot.lut_index(values, lo, hi)]  # BGR
    cells[~finite] = [round(255 * c) for c in UNKNOWN_COLOUR[::-1]]
    pw, ph = _map_size(hm)
    cells = cv2.resize(cells[::-1], (pw, ph), interpolation=cv2.INTER_NEAREST)  # row 0: max Y
    left, top, right, bottom = _MAP_MARGINS
    if title:
        top += 22
    img = np.full((top + ph + bottom, left + pw + right, 3), 255, np.uint8)
    img[top:top + ph, left:left + pw] = cells
    x0, x1, y0, y1 = hm.extent
    ax = cvplot.Axes(img, left, top, pw, ph, (x0, x1), (y0, y1))
    ax.frame()
    ax.x_ticks(max_ticks=max(3, pw // 90))
    ax.y_ticks(max_ticks=max(3, ph // 50))
    ax.x_label("X (mm)")
    ax.y_label("Y (mm)")
    cvplot.colour_bar(img, left + pw + 18, top, 22, ph, lut, lo, hi, label,
                      below=extend in ("min", "both"), above=extend in ("max", "both"))
    y = 26
    if title:
        cvplot.put_text(img, title, left + pw / 2, y, cvplot.LARGE, ha="centre")
        y += 24
    cvplot.put_text(img, sub, left + pw / 2, y, ha="centre")
    return img


def png_bytes(img: np.ndarray, what: str = "picture") -> bytes:
    """``img`` (BGR or grey, 8-bit) encoded as a PNG (fast compression: these are small, flat
    pictures); an encoder failure is a UserError."""
    from dozervision.laser import cvplot

    data = cvplot.encode_png(img)
    if data is None:
        raise UserError(f"the {what} could not be encoded as a PNG")
    return data


def height_map_png(hm: HeightMap, title: str | None = None) -> bytes:
    """The PNG of :func:`save_png`."""
    filled = int(np.count_nonzero(hm.filled))
    sub = (f"{100 * hm.coverage:.1f} % of cells measured"
           + (f", {filled} filled" if filled else "") + ", grey: unknown")
    return png_bytes(_draw_map(hm, hm.height_mm, HEIGHT_CMAP, False, "height Z (mm)", title,
                               sub), "height map picture")


def save_png(hm: HeightMap, path: str | os.PathLike[str], title: str | None = None) -> Path:
    """Picture of a height map: colour map of height (mm) with a colour scale bar, mm axes.

    Top view of the world frame (X right, Y up), viridis, unknown cells grey. The colour range
    is the 0.5..99.5 percentile of the known heights; a triangle at an end of the bar shows
    that there are heights beyond it.
    """
    return _save(path, height_map_png(hm, title))


def difference_png(pre: HeightMap, post: HeightMap, title: str | None = None,
                   use_filled: bool = False) -> bytes:
    """The PNG of :func:`save_difference_png`."""
    d = height_difference(pre, post, use_filled)
    sub = "red: lowered (removed), blue: raised (added), grey: not known in both"
    return png_bytes(_draw_map(pre, d, DIFF_CMAP, True, "height change post - pre (mm)", title,
                               sub), "difference picture")


def save_difference_png(
    pre: HeightMap, post: HeightMap, path: str | os.PathLike[str], title: str | None = None,
    use_filled: bool = False,
) -> Path:
    """Picture of post - pre (mm), diverging colours around 0, grey where either is unknown.

    Red: the surface went down (material removed); blue: it went up (added). The colour range is
    symmetric, from the 0.5..99.5 percentile of the absolute change.
    """
    return _save(path, difference_png(pre, post, title, use_filled))


MEAN_HEIGHT_SIZE_PX = (1100, 605)  # width, height


def plot_mean_height_along_x(
    maps: HeightMap | Sequence[HeightMap], path: str | os.PathLike[str],
    labels: Sequence[str] | None = None, title: str | None = None,
) -> Path:
    """Mean height across Y for each X (mm), unknown cells excluded, and the fraction known.

    The thesis's Fig. 5.1. Several maps (e.g. before and after a pass) share the axes. Upper
    panel: mean height of the known cells of each X column (gaps where none is known); lower
    panel: the percentage of each column's cells that are known.
    """
    return _save(path, mean_height_png(maps, labels, title))


def mean_height_png(maps: HeightMap | Sequence[HeightMap], labels: Sequence[str] | None = None,
                    title: str | None = None) -> bytes:
    """The PNG of :func:`plot_mean_height_along_x`."""
    from dozervision.laser import cvplot

    if isinstance(maps, HeightMap):
        maps = [maps]
    labels = list(labels) if labels is not None else [None] * len(maps)
    curves = [mean_height_along_x(hm) for hm in maps]
    w, h = MEAN_HEIGHT_SIZE_PX
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, gap, bottom = 90, 25, 42, 16, 58
    lower_h = 110
    upper_h = h - top - gap - lower_h - bottom
    x0 = min(hm.extent[0] for hm in maps)
    x1 = max(hm.extent[1] for hm in maps)
    means = np.concatenate([m for _, m, _ in curves])
    means = means[np.isfinite(means)]
    if means.size:
        lo, hi = float(means.min()), float(means.max())
        pad = max(0.05 * (hi - lo), 0.5)
        lo, hi = lo - pad, hi + pad
    else:
        lo, hi = 0.0, 1.0
    upper = cvplot.Axes(img, left, top, w - left - right, upper_h, (x0, x1), (lo, hi))
    lower = cvplot.Axes(img, left, top + upper_h + gap, w - left - right, lower_h, (x0, x1),
                        (0.0, 105.0))
    for ax in (upper, lower):
        ax.y_ticks(grid=True, ticks=[0, 25, 50, 75, 100] if ax is lower else None)
        ax.x_ticks(labels=ax is lower, grid=True)
    colours = [cvplot.LINE_COLOURS[k % len(cvplot.LINE_COLOURS)] for k in range(len(maps))]
    for (x, mean, frac), c in zip(curves, colours, strict=True):
        upper.line(x, mean, c)
        lower.line(x, 100 * frac, c)
    for ax in (upper, lower):
        ax.frame()
    upper.y_label("mean height across Y (mm)")
    lower.y_label("known (%)")
    lower.x_label("X (mm)")
    named = [(lb, c) for lb, c in zip(labels, colours, strict=True) if lb is not None]
    if named:
        cvplot.legend(img, upper.right - 8, upper.top + 8, [lb for lb, _ in named],
                      [c for _, c in named])
    cvplot.put_text(img, title or "mean height of the known cells across Y, per X",
                    left + upper.width / 2, 26, cvplot.LARGE, ha="centre")
    return png_bytes(img, "mean-height chart")


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------


def cloud_points(points_or_hm: np.ndarray | HeightMap) -> np.ndarray:
    """(N, 3) float64 world points (mm): the given points (non-finite rows dropped), or a height
    map's known cells at their centres."""
    if isinstance(points_or_hm, HeightMap):
        hm = points_or_hm
        xs, ys = hm.centres()
        k = hm.known
        return np.column_stack([xs[k], ys[k], hm.height_mm[k]])
    p = np.asarray(points_or_hm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be an (N, 3) array of X, Y, Z in mm, got {p.shape}")
    return p[np.all(np.isfinite(p), axis=1)]


def height_colours(z_mm: np.ndarray, vmin: float | None = None, vmax: float | None = None,
                   cmap: str = HEIGHT_CMAP) -> np.ndarray:
    """(N, 3) float64 RGB in 0..1 of heights through a colour map (the pictures' look-up table:
    :data:`HEIGHT_CMAP` unless ``cmap``, a name of :data:`dozervision.laser.cvplot.COLOUR_MAPS`).

    The default range is the 0.5..99.5 percentile of ``z_mm``; values beyond it saturate.
    """
    from dozervision.laser import cvplot

    if z_mm.size == 0:
        return np.zeros((0, 3))
    lo, hi, _ = _robust_range(z_mm, False)
    lo = lo if vmin is None else vmin
    hi = hi if vmax is None else vmax
    lut = cvplot.colour_lut(cmap).astype(np.float64) / 255.0
    return lut[cvplot.lut_index(z_mm, lo, hi)]


def save_ply(
    points_or_hm: np.ndarray | HeightMap, path: str | os.PathLike[str],
    vmin: float | None = None, vmax: float | None = None,
) -> Path:
    """Write a point cloud coloured by height (binary PLY, x y z in mm, 8-bit RGB).

    Points: (N, 3) world points in mm (rows with a non-finite value dropped). A height map: one
    point per known cell at its centre and height. Colours: viridis over ``vmin..vmax`` (mm;
    default the 0.5..99.5 percentile of the heights). Written with open3d, imported here only;
    if open3d cannot be imported, a plain numpy writer produces the same file layout.
    """
    from dozervision.outputs import write_with

    path = Path(path)
    pts = cloud_points(points_or_hm)
    rgb = height_colours(pts[:, 2], vmin, vmax)
    try:
        import open3d as o3d
    except Exception:  # ImportError, or OSError for a missing system library (libGL)
        return write_ply_numpy(pts, rgb, path)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    pcd.colors = o3d.utility.Vector3dVector(rgb)

    def write(tmp: Path) -> None:  # open3d reports a failed write only by its return value
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False, print_progress=False):
            raise UserError(f"{path}: cannot write point cloud")

    if path.parent != Path():
        path.parent.mkdir(parents=True, exist_ok=True)
    return write_with(path, write, check=_ply_complete(len(pts)))


def _ply_complete(n: int):
    """A check that a binary PLY of ``n`` vertices (x y z double, RGB uchar) is whole."""
    def check(tmp: Path) -> None:
        if tmp.stat().st_size < 27 * n:
            raise UserError(f"{tmp}: point cloud cut short")
    return check


def write_ply_numpy(points_mm: np.ndarray, rgb: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Binary little-endian PLY of (N, 3) points (float64) and (N, 3) RGB in 0..1 (uchar)."""
    return _save(path, ply_bytes(points_mm, rgb))


def ply_bytes(points_mm: np.ndarray, rgb: np.ndarray) -> bytes:
    """The binary PLY of :func:`write_ply_numpy` (the same layout as open3d's)."""
    n = points_mm.shape[0]
    rec = np.empty(n, dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                             ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = points_mm[:, 0], points_mm[:, 1], points_mm[:, 2]
    c = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment dozervision height cloud, mm\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    return header.encode("ascii") + rec.tobytes()
