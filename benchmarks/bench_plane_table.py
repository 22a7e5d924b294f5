"""Benchmark: setting up the tracker's plane look-up table (PlaneMapper) on big images.

The table (every 2 px, interpolated bilinearly) is filled lazily, in 64 px blocks, where
lookups fall. Measured at 640x480 (the reference rig), 1280x720 and 15 MP (4736x3160), each a
scaled copy of the reference tracking camera with its floor pose: the construction (what a run
pays before its first frame), a first lookup of two targets' edge points (the blocks it
fills), and the whole table filled (what the construction cost when the table was built
eagerly), medians of 5; the ratio eager / lazy set-up is per run.

    .venv/bin/python benchmarks/bench_plane_table.py
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from dozervision.camera.model import CameraModel
from dozervision.synth.rigs import tracking_camera
from dozervision.tracking.targets import PlaneMapper

SIZES = {"640x480": (640, 480), "1280x720": (1280, 720), "15 MP": (4736, 3160)}


def scaled(cam: CameraModel, size: tuple[int, int]) -> CameraModel:
    f = size[0] / cam.image_size[0]
    k = np.array(cam.camera_matrix, dtype=float)
    k[:2] *= f
    k[1, 2] += 0.5 * (size[1] - f * cam.image_size[1])
    return CameraModel(size, k, cam.dist_coeffs, cam.rotation, cam.translation_mm)


def one(cam: CameraModel) -> dict:
    w, h = cam.image_size
    t0 = time.perf_counter()
    mapper = PlaneMapper(cam, 190.0)
    t1 = time.perf_counter()
    phi = np.exp(1j * np.linspace(0, 2 * np.pi, 48, endpoint=False))
    rims = np.concatenate([0.45 * w + 0.5j * h + 0.02 * w * phi,
                           0.55 * w + 0.48j * h + 0.013 * w * phi])
    mapper.to_plane_complex(rims)
    t2 = time.perf_counter()
    share = mapper.blocks_filled
    # the eager table: every node at once, in one call (as the mapper was built before)
    uu, vv = np.meshgrid(mapper._tu, mapper._tv)
    t3 = time.perf_counter()
    mapper._exact(np.stack([uu.ravel(), vv.ravel()], axis=-1), mapper.z_mm)
    t4 = time.perf_counter()
    return {"setup_s": t1 - t0, "first_lookup_s": t2 - t1, "share": share,
            "eager_s": (t1 - t0) + (t4 - t3)}


def main() -> None:
    base = tracking_camera()
    for name, size in SIZES.items():
        cam = scaled(base, size)
        runs = [one(cam) for _ in range(5)]
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        ratio = statistics.median(r["eager_s"] / (r["setup_s"] + r["first_lookup_s"])
                                  for r in runs)
        print(f"{name}: set-up {med['setup_s'] * 1e3:.1f} ms, first lookup of two targets "
              f"{med['first_lookup_s'] * 1e3:.1f} ms ({100 * med['share']:.1f} % of the table), "
              f"whole table {med['eager_s'] * 1e3:.1f} ms; eager / lazy {ratio:.0f}x")


if __name__ == "__main__":
    main()
