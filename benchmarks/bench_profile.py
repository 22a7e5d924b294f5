"""Benchmark: the material-profile variables by the exact area-weighted method.

On the default 600 x 250 cell map (2 mm cells, a pile-shaped surface with unknown cells), in one
run: poses/s over arrays of poses (the vectorised function) against a plain loop of the same
exact method one pose at a time, for |heading| <= 30 deg and for any heading; and what a live
``track --heightmap`` frame adds: one pose's variables and its PROFILE message (median, p99).

    python benchmarks/bench_profile.py            # 2,000 poses vectorised, 300 in the loop
    python benchmarks/bench_profile.py --poses 10000
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

try:
    from dozervision.profile import variables as pv
except ImportError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from dozervision.profile import variables as pv

from dozervision.config import default_rig
from dozervision.laser.heightmap import HeightMap


def pile_map(seed: int = 1) -> HeightMap:
    """A 600 x 250 map of 2 mm cells: a 20 mm pile with stone-sized noise, 5 % unknown."""
    rng = np.random.default_rng(seed)
    x = (np.arange(600) + 0.5) * 2.0
    y = -500 + (np.arange(250) + 0.5) * 2.0
    X, Y = np.meshgrid(x, y)
    h = 20 * np.exp(-((X - 600) ** 2 / 2e5 + (Y + 250) ** 2 / 3e4)) + rng.normal(0, 1, X.shape)
    h[rng.random(X.shape) < 0.05] = np.nan
    known = np.isfinite(h)
    return HeightMap(h, x, y, known.astype(int), np.zeros(h.shape, bool), 2.0)


def random_poses(n: int, max_heading: float, seed: int) -> pv.PoseArrays:
    rng = np.random.default_rng(seed)
    th = rng.uniform(-max_heading, max_heading, n)
    x_b = rng.uniform(250, 1000, n)
    y_b = rng.uniform(-400, -100, n)
    r = np.radians(th)
    return pv.PoseArrays(x_b, y_b, th, x_b - 120 * np.cos(r), y_b - 120 * np.sin(r))


def rate(hm: HeightMap, poses: pv.PoseArrays, geometry: pv.RobotGeometry,
         loop_n: int) -> tuple[float, float]:
    """(poses/s vectorised, poses/s in a plain loop over the first ``loop_n`` poses)."""
    t = time.perf_counter()
    pv.profile_variables(hm, poses, geometry)
    vec = len(poses) / (time.perf_counter() - t)
    t = time.perf_counter()
    for i in range(loop_n):
        one = pv.PoseArrays(*(getattr(poses, f)[i:i + 1] for f in
                              ("x_b_mm", "y_b_mm", "heading_deg", "x_c_mm", "y_c_mm")))
        pv.profile_variables(hm, one, geometry)
    return vec, loop_n / (time.perf_counter() - t)


def live_frame_ms(hm: HeightMap, poses: pv.PoseArrays, geometry: pv.RobotGeometry,
                  n: int) -> tuple[float, float]:
    """(median, p99) ms of one frame's variables and PROFILE message."""
    from dozervision.tracking.tracker import Pose

    times = []
    for i in range(n):
        pose = Pose(i / 16, i, float(poses.x_c_mm[i]), float(poses.y_c_mm[i]),
                    float(poses.x_b_mm[i]), float(poses.y_b_mm[i]),
                    float(poses.heading_deg[i]), 0.0, float(poses.x_b_mm[i]) + 150)
        t = time.perf_counter()
        pv.profile_message(pv.profile_at(hm, pose, geometry), 0, i, i * 62_500)
        times.append(time.perf_counter() - t)
    times.sort()
    return 1e3 * statistics.median(times), 1e3 * times[int(0.99 * (len(times) - 1))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=2000, help="poses for the vectorised run")
    ap.add_argument("--loop", type=int, default=300, help="poses for the plain loop")
    args = ap.parse_args()
    hm = pile_map()
    geometry = pv.RobotGeometry.from_rig(default_rig())
    print(f"profile variables, exact method, {hm.shape[1]} x {hm.shape[0]} cells of "
          f"{hm.cell_mm:g} mm")
    for max_heading in (30.0, 180.0):
        poses = random_poses(args.poses, max_heading, seed=2)
        vec, loop = rate(hm, poses, geometry, min(args.loop, args.poses))
        print(f"  |heading| <= {max_heading:g} deg: vectorised {vec:,.0f} poses/s "
              f"({args.poses} poses), plain loop {loop:,.0f} poses/s; ratio {vec / loop:.2f}")
    med, p99 = live_frame_ms(hm, random_poses(1000, 30.0, seed=3), geometry, 1000)
    print(f"  one live frame (variables + PROFILE message), |heading| <= 30 deg: median "
          f"{med:.2f} ms, p99 {p99:.2f} ms (1,000 frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
