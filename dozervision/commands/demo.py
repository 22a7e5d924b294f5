"""``dozervision demo``: the main job on the built-in synthetic rig, with the truth beside it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run the pipeline on the built-in synthetic rig",
        description="Render a synthetic calibration set and floor board for a camera like the "
                    "reference rig's tracking camera, calibrate it, compare with the truth, "
                    "then track the synthetic robot with that calibration; then calibrate the "
                    "scan laser from a bare-floor scan, reprocess a scan of a stone pile and "
                    "one of the bare floor, and diff them.",
    )
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--seed", type=int, default=1, help="seed of the synthetic rig")
    p.add_argument("--views", type=int, default=20, help="calibration views to render")
    p.add_argument("--track-frames", type=int, default=320,
                   help="frames of the synthetic tracking pass (it includes an occlusion)")
    p.add_argument("--no-scan", action="store_true",
                   help="skip the laser-scan part (calibrate-laser, reprocess, diff)")
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from dozervision.camera.files import load_camera
    from dozervision.cli import main
    from dozervision.synth.datasets import calibration_set, floor_set
    from dozervision.synth.rigs import tracking_camera

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    print(f"== rendering the synthetic rig (seed {args.seed}; cached after the first run)")
    calib_dir = calibration_set(seed=args.seed, n_views=args.views)
    floor_dir = floor_set(seed=args.seed)
    print(f"   calibration views: {calib_dir}\n   floor board:       {floor_dir}")
    cam_file = out / "tracking_camera.yaml"
    print("\n== dozervision calibrate --pattern 9x6 --square 30")
    rc = main(["calibrate", "--pattern", "9x6", "--square", "30", "-o", str(cam_file),
               "--report", str(out / "report"), str(calib_dir / "*.png")])
    if rc:
        return rc
    print("\n== dozervision calibrate-floor --pattern 7x5 --square 150")
    floor_truth = json.loads((floor_dir / "truth.json").read_text())
    rc = main(["calibrate-floor", "--camera", str(cam_file), "--pattern", "7x5",
               "--square", "150", "-o", str(cam_file), str(floor_dir / floor_truth["files"][0])])
    if rc:
        return rc

    est, true = load_camera(cam_file), tracking_camera()
    print("\n== recovered against true")
    print(f"{'parameter':<12} {'true':>12} {'recovered':>12} {'error':>10}")
    for name, t, e in (("fx (px)", true.fx, est.fx), ("fy (px)", true.fy, est.fy),
                       ("cx (px)", true.cx, est.cx), ("cy (px)", true.cy, est.cy)):
        print(f"{name:<12} {t:12.3f} {e:12.3f} {e - t:+10.3f}")
    for k, n in enumerate(("k1", "k2", "p1", "p2", "k3")):
        print(f"{n:<12} {true.dist_coeffs[k]:12.5f} {est.dist_coeffs[k]:12.5f} "
              f"{est.dist_coeffs[k] - true.dist_coeffs[k]:+10.5f}")
    dc = est.centre_world_mm - true.centre_world_mm
    print(f"camera centre error (world, mm): dX {dc[0]:+.2f} dY {dc[1]:+.2f} dZ {dc[2]:+.2f}")
    # what matters downstream: where a pixel lands on the floor and at the 190 mm target height
    u, v = np.meshgrid(np.linspace(20, 619, 12), np.linspace(20, 459, 9))
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    for z in (0.0, 190.0):
        err = np.linalg.norm(est.pixel_to_world(uv, z) - true.pixel_to_world(uv, z), axis=-1)
        print(f"pixel -> world at Z = {z:5.1f} mm over the image: mean error {err.mean():.3f} mm,"
              f" max {err.max():.3f} mm")
    print(f"\nreport figures in {out / 'report'}")

    print(f"\n== dozervision track --source synth:distractors (the robot on its path, pebbles, a "
          f"cable, a ring, an occlusion), {args.track_frames} frames, with the camera above")
    rc = main(["track", "--source", "synth:distractors", "--camera", str(cam_file),
               "--max-frames", str(args.track_frames), "--no-realtime",
               "--log", str(out / "poses.csv"), "--preview", str(out / "track.mp4")])
    if rc:
        return rc
    print(f"preview video: {out / 'track.mp4'}")
    return 0 if args.no_scan else scan_demo(out)


def scan_demo(out: Path) -> int:
    """The laser-scan half: calibrate the laser, reprocess a pile and a floor scan, diff."""
    from dozervision.cli import main
    from dozervision.laser.heightmap_files import load_npz
    from dozervision.synth.evaluate import heightmap_errors, true_volume_cm3
    from dozervision.synth.scan import read_scan_truth, scan_set

    print("\n== rendering synthetic laser scans (scan camera 1024x768; cached after the first "
          "run)")
    floor60 = scan_set("floor", frames=60)
    pile, floor = scan_set("pile"), scan_set("floor")
    print(f"   bare floor, 60 frames: {floor60}\n   stone pile, 275 frames: {pile}\n"
          f"   bare floor, 275 frames: {floor}")
    cam = str(floor60 / "truth" / "scan_camera.yaml")  # the scan camera's true calibration
    laser = out / "laser.yaml"
    print("\n== dozervision calibrate-laser (bare floor, from the rig's nominal geometry)")
    rc = main(["calibrate-laser", str(floor60), "--camera", cam, "-o", str(laser)])
    if rc:
        return rc
    print("\n== dozervision reprocess: the pile (before a pass) and the bare floor (after)")
    rc = main(["reprocess", str(pile), str(floor), "-o", str(out / "scans"), "--camera", cam,
               "--laser", str(laser), "--force"])
    if rc:
        return rc
    pre, post = (out / "scans" / d.name / "heightmap.npz" for d in (pile, floor))
    truth = read_scan_truth(pile)
    pre_map = load_npz(pre)
    e = heightmap_errors(pre_map, truth)
    print(f"pile against the true height field: {100 * e.measured:.1f} % of the scanned area "
          f"measured, {100 * e.known:.1f} % known; mean absolute error {e.mae_all_mm:.3f} mm "
          f"(smooth cells {e.mae_smooth_mm:.3f} mm, cells between stripes "
          f"{e.mae_filled_mm:.3f} mm)")
    print("\n== dozervision diff: the material 'removed' from pile to floor")
    rc = main(["diff", str(pre), str(post), "-o", str(out / "scans")])
    if rc:
        return rc
    true_cm3 = true_volume_cm3(truth, pre_map, pre_map.known & load_npz(post).known)
    print(f"true volume of the pile over the compared cells: {true_cm3:.1f} cm^3")
    return 0
