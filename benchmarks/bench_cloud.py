"""Benchmark: what open3d costs ``reprocess`` and ``diff --align``, in fresh processes.

(a) ``cloud.ply`` of the 275-frame pile scan's points (210 090, from ``reprocess``) written by
open3d (:func:`dozervision.laser.cloud.stage_cloud`, the import included) against the numpy
writer of the same layout (:func:`dozervision.laser.heightmap_files.ply_bytes`) that it
replaced; (b) statistical outlier removal of the same points in chunks of 40 frames, as
``reprocess --remove-outliers`` does in its workers; (c) the floor alignment of ``diff
--align`` (pile -> floor maps). Each in its own subprocess (so the import counts), runs
alternating, medians of 5.
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

RUNS = 5

SETUP = """
import sys, time
import numpy as np
pts = np.load(sys.argv[1])
frame = np.load(sys.argv[2])
out = sys.argv[3]
"""

CASES = {
    "open3d cloud.ply": """
t = time.perf_counter()
from dozervision.laser.cloud import stage_cloud
from dozervision.laser.heightmap_files import height_colours
from dozervision.outputs import OutputSet
with OutputSet(out) as files:
    stage_cloud(files, "cloud.ply", pts, height_colours(pts[:, 2]))
print(time.perf_counter() - t)
""",
    "numpy cloud.ply": """
t = time.perf_counter()
from dozervision.laser.heightmap_files import height_colours, ply_bytes
from dozervision.outputs import OutputSet
with OutputSet(out) as files:
    files.write_bytes("cloud.ply", ply_bytes(pts, height_colours(pts[:, 2])))
print(time.perf_counter() - t)
""",
    "outlier removal, 40-frame chunks": """
t = time.perf_counter()
from dozervision.laser.cloud import inlier_mask
for lo in range(0, int(frame.max()) + 1, 40):
    inlier_mask(pts[(frame >= lo) & (frame < lo + 40)])
print(time.perf_counter() - t)
""",
    "floor alignment (diff --align)": """
from dozervision.laser.heightmap_files import load_npz
pre, post = load_npz(sys.argv[4]), load_npz(sys.argv[5])
t = time.perf_counter()
from dozervision.laser.cloud import align_on_floor
align_on_floor(pre, post)
print(time.perf_counter() - t)
""",
}


def _points(tmp: Path) -> list[str]:
    """The pile's triangulated points and their frames (.npy), and the pile and floor maps."""
    import numpy as np

    from dozervision.camera.files import load_camera
    from dozervision.config import default_rig
    from dozervision.laser import scan_pipeline as sp
    from dozervision.laser.scandir import read_scan
    from dozervision.synth.scan import read_scan_truth, scan_set

    pile = scan_set("pile")
    truth = read_scan_truth(pile)
    rig = default_rig()
    scan = read_scan(pile)
    cam = load_camera(pile / "truth" / "scan_camera.yaml")
    kw = {"threshold_fraction": rig.laser.threshold_fraction,
          "max_beam_width_px": rig.laser.max_beam_width_px}
    from dozervision.laser.triangulation import extract_scan

    st = extract_scan(scan, cam, truth.laser, estimator="centroid",
                      orientation=truth.orientation, **kw)
    p = st.triangulate(cam, truth.laser)
    ok = np.all(np.isfinite(p), axis=1)
    np.save(tmp / "pts.npy", p[ok])
    np.save(tmp / "frame.npy", st.frame[ok])
    maps = []
    truth_dir = pile / "truth"
    for d in (pile, scan_set("floor")):
        opts = sp.ReprocessOptions(output=tmp / "maps", camera=truth_dir / "scan_camera.yaml",
                                   laser=truth_dir / "laser.json", jobs=2, ply=False,
                                   force=True)
        for _ in sp.reprocess_scans([d], opts):
            pass
        maps.append(str(tmp / "maps" / d.name / "heightmap.npz"))
    return [str(tmp / "pts.npy"), str(tmp / "frame.npy"), str(tmp / "out"), *maps]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        args = _points(Path(tmp))
        Path(args[2]).mkdir()
        times: dict[str, list[float]] = {k: [] for k in CASES}
        for _ in range(RUNS):
            for name, code in CASES.items():
                proc = subprocess.run([sys.executable, "-c", SETUP + code, *args],
                                      capture_output=True, text=True, check=True)
                times[name].append(float(proc.stdout.split()[-1]))
    med = {k: statistics.median(v) for k, v in times.items()}
    for name, t in med.items():
        print(f"  {name}: {1000 * t:.0f} ms (median of {RUNS}; "
              f"{1000 * min(times[name]):.0f}-{1000 * max(times[name]):.0f})")
    print(f"  open3d / numpy cloud.ply: {med['open3d cloud.ply'] / med['numpy cloud.ply']:.2f}")


if __name__ == "__main__":
    main()
