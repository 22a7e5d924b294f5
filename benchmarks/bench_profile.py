"""Benchmark: the material-profile variables, the fast method against the exact one.

On the default 600 x 250 cell map (2 mm cells, a pile-shaped surface with unknown cells), in one
run: poses/s over arrays of poses for the full set of variables by the fast method (prefix
tables along the regions' edges, the tables built once) and by the exact method (cell overlap
areas), against a plain loop of the exact method one pose at a time, for |heading| <= 30 deg
and for any heading (wall clock and this process's CPU time: the machine may be shared); the
fast method's largest error against the exact one over ``--error-poses`` poses on the
synthetic pile (:func:`dozervision.synth.scan.make_pile` on the default grid, 5 % unknown
cells); and what a live ``track --heightmap`` frame computes: one pose's variables on the tables
and its PROFILE message (median, p99).

    python benchmarks/bench_profile.py            # 20,000 poses fast, 2,000 exact, 300 loop
    python benchmarks/bench_profile.py --error-poses 10000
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


def _timed(fn) -> tuple[float, float]:
    """(wall s, CPU s) of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def rates(hm: HeightMap, poses: pv.PoseArrays, geometry: pv.RobotGeometry, exact_n: int,
          loop_n: int) -> dict[str, tuple[float, float]]:
    """poses/s (wall, CPU): ``fast`` over all ``poses`` (tables built once, outside), ``exact``
    over the first ``exact_n``, ``loop`` of the exact method over the first ``loop_n``."""
    tables = pv.prepare(hm)
    fields = ("x_b_mm", "y_b_mm", "heading_deg", "x_c_mm", "y_c_mm")

    def head(n: int) -> pv.PoseArrays:
        return pv.PoseArrays(*(getattr(poses, f)[:n] for f in fields))

    def loop() -> None:
        for i in range(loop_n):
            one = pv.PoseArrays(*(getattr(poses, f)[i:i + 1] for f in fields))
            pv.profile_variables(hm, one, geometry, method="exact")

    exact_poses = head(exact_n)
    out = {}
    for name, n, fn in (
            ("fast", len(poses), lambda: pv.profile_variables(tables, poses, geometry,
                                                              method="fast")),
            ("exact", exact_n, lambda: pv.profile_variables(hm, exact_poses, geometry,
                                                            method="exact")),
            ("loop", loop_n, loop)):
        wall, cpu = _timed(fn)
        out[name] = (n / wall, n / cpu)
    return out


def synthetic_pile_map(seed: int = 0) -> HeightMap:
    """The synthetic pile's true heights at the default grid's cell centres, 5 % unknown."""
    from dozervision.synth.scan import make_pile

    x = (np.arange(600) + 0.5) * 2.0
    y = -500 + (np.arange(250) + 0.5) * 2.0
    X, Y = np.meshgrid(x, y)
    h = make_pile(seed).height(X, Y).astype(np.float64)
    h[np.random.default_rng(seed).random(h.shape) < 0.05] = np.nan
    return HeightMap(h, x, y, np.isfinite(h).astype(int), np.zeros(h.shape, bool), 2.0)


def fast_error(hm: HeightMap, poses: pv.PoseArrays, geometry: pv.RobotGeometry) -> float:
    """Largest |fast - exact| (mm) over every variable known by both, and whether the flags
    agree."""
    fast = pv.profile_variables(hm, poses, geometry, method="fast")
    exact = pv.profile_variables(hm, poses, geometry, method="exact")
    if not np.array_equal(fast.flags, exact.flags):
        return float("inf")
    return max(float(np.nanmax(np.abs(fast.values[n] - exact.values[n]), initial=0.0))
               for n in pv.VARIABLES)


def live_frame_ms(hm: HeightMap, poses: pv.PoseArrays, geometry: pv.RobotGeometry,
                  n: int) -> tuple[float, float]:
    """(median, p99) ms of one frame's variables on the map's tables and its PROFILE."""
    from dozervision.tracking.tracker import Pose

    tables = pv.prepare(hm)
    times = []
    for i in range(n):
        pose = Pose(i / 16, i, float(poses.x_c_mm[i]), float(poses.y_c_mm[i]),
                    float(poses.x_b_mm[i]), float(poses.y_b_mm[i]),
                    float(poses.heading_deg[i]), 0.0, float(poses.x_b_mm[i]) + 150)
        t = time.perf_counter()
        pv.profile_message(pv.profile_at(tables, pose, geometry), 0, i, i * 62_500)
        times.append(time.perf_counter() - t)
    times.sort()
    return 1e3 * statistics.median(times), 1e3 * times[int(0.99 * (len(times) - 1))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=20000, help="poses for the fast method")
    ap.add_argument("--exact", type=int, default=2000, help="poses for the exact method")
    ap.add_argument("--loop", type=int, default=300, help="poses for the plain loop")
    ap.add_argument("--error-poses", type=int, default=10000,
                    help="poses for the fast method's error on the synthetic pile")
    args = ap.parse_args()
    hm = pile_map()
    geometry = pv.RobotGeometry.from_rig(default_rig())
    t = time.perf_counter()
    pv.prepare(hm)
    print(f"profile variables, {hm.shape[1]} x {hm.shape[0]} cells of {hm.cell_mm:g} mm "
          f"(the fast method's tables: {1e3 * (time.perf_counter() - t):.0f} ms once per map)")
    for max_heading in (30.0, 180.0):
        poses = random_poses(args.poses, max_heading, seed=2)
        r = rates(hm, poses, geometry, min(args.exact, args.poses), min(args.loop, args.poses))
        line = ", ".join(f"{name} {wall:,.0f} ({cpu:,.0f} CPU)" for name, (wall, cpu) in
                         r.items())
        print(f"  |heading| <= {max_heading:g} deg, poses/s wall (CPU): {line}; fast / loop "
              f"{r['fast'][0] / r['loop'][0]:.0f}x (required >= 20,000 poses/s)")
    pile = synthetic_pile_map()
    for max_heading in (30.0, 180.0):
        err = fast_error(pile, random_poses(args.error_poses, max_heading, seed=7), geometry)
        print(f"  fast - exact on the synthetic pile, |heading| <= {max_heading:g} deg, "
              f"{args.error_poses:,} poses: largest {err:.2e} mm (required <= 0.02 mm)")
    med, p99 = live_frame_ms(hm, random_poses(1000, 30.0, seed=3), geometry, 1000)
    print(f"  one live frame (variables on the tables + PROFILE message), |heading| <= 30 "
          f"deg: median {med:.3f} ms, p99 {p99:.3f} ms (1,000 frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
