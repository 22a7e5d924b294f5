"""The point clouds (``reprocess``'s ``cloud.ply``) read back with a PLY reader written here
from the format's definition, so that nothing is skipped when open3d cannot be imported; in CI
(``$CI`` set) open3d must import, since ``save_ply`` writes with it there."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from dozervision.laser.heightmap import HeightMap
from dozervision.laser.heightmap_files import save_ply, write_ply_numpy


def read_binary_ply(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float64, colours (N, 3) uint8) of a binary little-endian PLY whose one
    element is ``vertex`` with double x y z and uchar red green blue, in any property order."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0", header[:2]
    n, props = None, []
    for line in header[2:]:
        words = line.split()
        if words[0] == "element":
            assert words[1] == "vertex" and n is None, line
            n = int(words[2])
        elif words[0] == "property":
            props.append((words[2], {"double": "<f8", "float": "<f4", "uchar": "u1"}[words[1]]))
    dtype = np.dtype(props)
    assert n is not None and len(data) == end + n * dtype.itemsize  # whole, nothing after
    rec = np.frombuffer(data, dtype, count=n, offset=end)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=-1).astype(np.float64)
    rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=-1)
    return pts, rgb


def _map() -> HeightMap:
    x, y = np.arange(0.0, 40.0, 2.0), np.arange(-20.0, 0.0, 2.0)
    h = np.add.outer(0.1 * y, 0.05 * x)
    count = np.ones(h.shape, np.int64)
    h[2, 3] = np.nan
    count[2, 3] = 0
    return HeightMap(h, x, y, count, np.zeros(h.shape, bool), 2.0, 0)


def test_the_ply_of_a_height_map_holds_every_known_cell_coloured_by_height(tmp_path):
    hm = _map()
    pts, rgb = read_binary_ply(save_ply(hm, tmp_path / "cloud.ply").read_bytes())
    assert len(pts) == np.count_nonzero(hm.known) == hm.height_mm.size - 1
    xx, yy = np.meshgrid(hm.x_mm, hm.y_mm)
    want = np.stack([xx[hm.known], yy[hm.known], hm.height_mm[hm.known]], -1)
    order = np.lexsort(pts.T[::-1])
    np.testing.assert_allclose(pts[order], want[np.lexsort(want.T[::-1])], atol=1e-9)
    # viridis: the highest point yellow (green high), the lowest purple (green low)
    assert rgb[np.argmax(pts[:, 2]), 1] > 200 and rgb[np.argmin(pts[:, 2]), 1] < 50


def test_the_numpy_writer_gives_the_same_layout(tmp_path):
    pts = np.array([[0.0, -1.0, 2.0], [3.5, -4.0, 5.25]])
    rgb = np.array([[1.0, 0.0, 0.0], [0.0, 0.5, 1.0]])
    got, col = read_binary_ply(write_ply_numpy(pts, rgb, tmp_path / "n.ply").read_bytes())
    np.testing.assert_array_equal(got, pts)
    np.testing.assert_array_equal(col, [[255, 0, 0], [0, 128, 255]])


def test_open3d_imports_in_ci():
    """The PLY tests of test_heightmap.py read the files with open3d and are skipped when it
    does not import: in CI that must not happen silently."""
    proc = subprocess.run([sys.executable, "-c", "import open3d"], capture_output=True,
                          text=True, timeout=120)
    if proc.returncode != 0 and not os.environ.get("CI"):
        pytest.skip(f"open3d does not import here: {proc.stderr.strip().splitlines()[-1:]}")
    assert proc.returncode == 0, proc.stderr
