"""The height-map pictures drawn with OpenCV: layout, colours, scale bar, mean-height plot."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from dozervision.errors import UserError
from dozervision.laser import cvplot
from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import (
    _MAP_MARGINS,
    MEAN_HEIGHT_SIZE_PX,
    UNKNOWN_COLOUR,
    _map_size,
    _percentiles,
    height_colours,
    plot_mean_height_along_x,
    save_difference_png,
    save_png,
)

GREY = np.array([round(255 * c) for c in UNKNOWN_COLOUR[::-1]], np.uint8)  # BGR


def ramp_map(nx: int = 300, ny: int = 100, cell: float = 2.0) -> HeightMap:
    """Height = X / 30 mm (0..20 mm), the right third unknown."""
    x = (np.arange(nx) + 0.5) * cell
    y = -ny * cell + (np.arange(ny) + 0.5) * cell
    h = np.tile(x / 30.0, (ny, 1))
    h[:, 2 * nx // 3:] = np.nan
    count = np.where(np.isfinite(h), 1, 0)
    return HeightMap(h, x, y, count, np.zeros(h.shape, bool), cell, 0)


def map_area(img: np.ndarray, hm: HeightMap, title: bool) -> np.ndarray:
    left, top = _MAP_MARGINS[0], _MAP_MARGINS[1] + (22 if title else 0)
    pw, ph = _map_size(hm)
    return img[top:top + ph, left:left + pw]


def test_colour_maps_are_the_perceptual_ones():
    vir = cvplot.colour_lut("viridis")
    assert vir.shape == (256, 3) and vir.dtype == np.uint8
    assert tuple(vir[0]) == (68, 1, 84) and tuple(vir[-1]) == (253, 231, 37)
    lum = vir.astype(float) @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(lum) > -0.3) and lum[-1] > lum[0] + 150  # dark to light
    rdbu = cvplot.colour_lut("RdBu")
    assert rdbu[0, 0] > rdbu[0, 2] and rdbu[-1, 2] > rdbu[-1, 0]  # red low, blue high
    assert np.all(rdbu[127:129] > 235)  # near white at 0
    with pytest.raises(ValueError, match="unknown colour map"):
        cvplot.colour_lut("jet")


def test_height_colours_use_the_pictures_lut():
    z = np.linspace(0.0, 20.0, 1001)
    rgb = height_colours(z, 0.0, 20.0)
    lut = cvplot.colour_lut("viridis") / 255.0
    np.testing.assert_allclose(rgb[0], lut[0])
    np.testing.assert_allclose(rgb[-1], lut[-1])
    np.testing.assert_allclose(rgb[500], lut[128])
    assert height_colours(np.array([-5.0, 99.0]), 0.0, 20.0).tolist() == [
        lut[0].tolist(), lut[-1].tolist()]  # saturates


def test_percentiles_match_numpy():
    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 1000, 12345):
        v = rng.normal(size=n)
        np.testing.assert_allclose(_percentiles(v, (0.5, 99.5)), np.percentile(v, [0.5, 99.5]),
                                   rtol=0, atol=1e-12)


def test_height_map_picture(tmp_path):
    hm = ramp_map()
    img = cv2.imread(str(save_png(hm, tmp_path / "h.png", title="ramp")))
    pw, ph = _map_size(hm)
    assert (pw, ph) == (1200, 400)  # 4 px per cell, cells square
    left, top, right, bottom = _MAP_MARGINS
    assert img.shape == (top + 22 + ph + bottom, left + pw + right, 3)
    area = map_area(img, hm, True)
    known = cv2.resize(np.isfinite(hm.height_mm)[::-1].astype(np.uint8), (pw, ph),
                       interpolation=cv2.INTER_NEAREST).astype(bool)
    assert np.all(area[~known] == GREY)  # unknown cells grey, nothing drawn over them
    assert not np.any(np.all(area[known] == GREY, axis=-1))
    # known cells: the LUT colour of their height over the 0.5..99.5 percentile range
    lo, hi = np.percentile(hm.height_mm[np.isfinite(hm.height_mm)], [0.5, 99.5])
    lut = cvplot.colour_lut("viridis")[:, ::-1]
    for ix in (10, 100, 190):
        want = lut[cvplot.lut_index(hm.height_mm[0, ix], lo, hi)]
        assert np.array_equal(area[ph // 2, ix * 4 + 2], want), ix
    # the colour bar, a column right of the map: the LUT from its top entry down to entry 0
    bar = img[top + 22:top + 22 + ph, left + pw + 18 + 11]
    entries = [int(np.flatnonzero(np.all(lut == c, axis=1))[0]) for c in bar
               if np.all(lut == c, axis=1).any()]
    assert entries[0] == 255 and entries[-1] == 0 and len(set(entries)) > 200
    assert np.all(np.diff(entries) <= 0)
    # heights beyond the range on both ends: triangles above and below the bar
    tri_rows = img[top + 22:top + 22 + ph, left + pw + 18:left + pw + 40]
    assert np.any(np.all(tri_rows[:8] == lut[255], axis=-1))
    assert np.any(np.all(tri_rows[-8:] == lut[0], axis=-1))
    # tick labels and titles are dark text outside the map
    assert np.count_nonzero(img[:top + 22].min(axis=-1) < 80) > 200
    assert np.count_nonzero(img[top + 22 + ph + 4:].min(axis=-1) < 80) > 300


def test_map_orientation(tmp_path):
    hm = ramp_map(nx=60, ny=40)
    h = np.tile(hm.x_mm / 30.0, (40, 1))
    h[20:] = np.nan  # the cells of high Y unknown
    hm = HeightMap(h, hm.x_mm, hm.y_mm, np.isfinite(h).astype(int), hm.filled, hm.cell_mm, 0)
    area = map_area(cv2.imread(str(save_png(hm, tmp_path / "o.png"))), hm, False)
    ph = area.shape[0]
    assert np.all(area[: ph // 2 - 2] == GREY)  # top of the picture: high Y
    assert not np.any(np.all(area[ph // 2 + 2:] == GREY, axis=-1))
    left_colour, right_colour = area[-1, 2].astype(int), area[-1, -3].astype(int)
    assert right_colour[1] > left_colour[1] + 100  # X grows to the right: purple -> yellow


def test_difference_picture(tmp_path):
    pre = ramp_map()
    h = pre.height_mm - 2.0
    h[:, :50] += 4.0  # left part raised, the rest lowered
    post = HeightMap(h, pre.x_mm, pre.y_mm, pre.count, pre.filled, pre.cell_mm, 0)
    img = cv2.imread(str(save_difference_png(pre, post, tmp_path / "d.png", title="t")))
    area = map_area(img, pre, True)
    raised, lowered = area[50, 4 * 20 + 2].astype(int), area[50, 4 * 120 + 2].astype(int)
    assert raised[0] > raised[2] + 50 and lowered[2] > lowered[0] + 50  # BGR: blue / red
    assert np.all(area[:, -10:] == GREY)


def test_mean_height_plot(tmp_path):
    hm = ramp_map()
    img = cv2.imread(str(plot_mean_height_along_x([hm, hm], tmp_path / "p.png",
                                                  labels=["pre", "post"], title="t")))
    assert img.shape[1::-1] == MEAN_HEIGHT_SIZE_PX
    blue, orange = cvplot.LINE_COLOURS[:2]

    def near(im, c):  # pixels of a colour, anti-aliased edges included
        return np.count_nonzero(np.all(np.abs(im.astype(int) - c) < 40, axis=-1))

    assert near(img, orange) > 500  # the second curve drawn over the first, and in the legend
    assert 20 < near(img, blue) < 200  # the legend's sample of the first
    one = cv2.imread(str(plot_mean_height_along_x(hm, tmp_path / "q.png")))
    assert near(one, blue) > 500 and near(one, orange) == 0


def test_unwritable_picture_is_a_one_line_error(tmp_path):
    (tmp_path / "f").write_text("a file")
    with pytest.raises(UserError) as info:
        save_png(ramp_map(), tmp_path / "f" / "h.png")
    assert str(tmp_path / "f" / "h.png") in str(info.value) and "\n" not in str(info.value)


def test_pictures_need_no_matplotlib(tmp_path):
    code = ("import sys, numpy as np; "
            "from dozervision.laser.heightmap_files import save_png, plot_mean_height_along_x, "
            "height_colours; "
            "from dozervision.laser.heightmap import grid_points; "
            "rng = np.random.default_rng(0); p = rng.random((5000, 3)) * [100, 50, 5]; "
            "hm = grid_points(p, 2.0, (0, 100), (0, 50)); "
            f"save_png(hm, {str(tmp_path / 'a.png')!r}); "
            f"plot_mean_height_along_x(hm, {str(tmp_path / 'b.png')!r}); "
            "height_colours(p[:, 2]); "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
