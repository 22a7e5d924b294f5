"""The offline demo of ``dozervision demo --offline``: the main job on the built-in synthetic
rig, each step run as its command would run it, with the truth beside the results (the whole
rig's live run, the default, is :mod:`dozervision.synth.rig_run`).

Its output directory is created and every file it writes there checked
(:func:`dozervision.outputs.check_outputs`) before anything is rendered: a read-only or
missing place is one line, exit 2. The files (:data:`DEMO_FILES`): the tracking camera's
calibration, ``poses.csv``, ``track.mp4``, the synthetic scan camera's calibration (the true
one, copied from the rendered scans: ``scan_camera.yaml``), ``laser.yaml``, and the
directories ``report/`` and ``scans/``.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["DEMO_FILES", "prepare_out", "run_demo", "scan_demo"]

#: the files the demo writes into its output directory
DEMO_FILES = ("tracking_camera.yaml", "poses.csv", "track.mp4", "scan_camera.yaml",
              "laser.yaml")


def prepare_out(out: Path) -> None:
    """Create the demo's output directory and check that every file of :data:`DEMO_FILES`
    can be written there; a one-line UserError otherwise."""
    from dozervision.errors import UserError, os_reason
    from dozervision.outputs import check_outputs

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the output directory "
                        f"({os_reason(exc)})") from None
    check_outputs([out / name for name in DEMO_FILES])


def run_demo(out: Path, *, seed: int = 1, views: int = 20, track_frames: int = 320,
             scan: bool = True) -> int:
    """The demo: render the synthetic rig, run the commands on it (as ``dozervision.cli.main``
    would, printing as they do), print each result against the truth. Returns the exit code of
    the first command that fails, else 0. Outputs in ``out``."""
    from dozervision.camera.files import load_camera
    from dozervision.cli import main
    from dozervision.synth.datasets import calibration_set, floor_set
    from dozervision.synth.evaluate import camera_errors
    from dozervision.synth.rigs import tracking_camera

    prepare_out(out)
    print(f"== rendering the synthetic rig (seed {seed}; cached after the first run)")
    calib_dir = calibration_set(seed=seed, n_views=views)
    floor_dir = floor_set(seed=seed)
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

    errors = camera_errors(load_camera(cam_file), tracking_camera())
    print("\n== recovered against true")
    print(f"{'parameter':<12} {'true':>12} {'recovered':>12} {'error':>10}")
    for name, t, e in errors.intrinsics:
        print(f"{name:<12} {t:12.3f} {e:12.3f} {e - t:+10.3f}")
    for name, t, e in errors.distortion:
        print(f"{name:<12} {t:12.5f} {e:12.5f} {e - t:+10.5f}")
    dc = errors.centre_mm
    print(f"camera centre error (world, mm): dX {dc[0]:+.2f} dY {dc[1]:+.2f} dZ {dc[2]:+.2f}")
    for z, err in errors.world_mm.items():
        print(f"pixel -> world at Z = {z:5.1f} mm over the image: mean error {err.mean():.3f} mm,"
              f" max {err.max():.3f} mm")
    print(f"\nreport figures in {out / 'report'}")

    print(f"\n== dozervision track --source synth:distractors (the robot on its path, pebbles, a "
          f"cable, a ring, an occlusion), {track_frames} frames, with the camera above")
    rc = main(["track", "--source", "synth:distractors", "--camera", str(cam_file),
               "--max-frames", str(track_frames), "--no-realtime",
               "--log", str(out / "poses.csv"), "--preview", str(out / "track.mp4")])
    if rc:
        return rc
    print(f"preview video: {out / 'track.mp4'}")
    return scan_demo(out) if scan else 0


def scan_demo(out: Path) -> int:
    """The laser-scan half: calibrate the laser, reprocess a pile and a floor scan, diff."""
    from dozervision.cli import main
    from dozervision.laser.heightmap_files import load_npz
    from dozervision.outputs import write_bytes
    from dozervision.synth.evaluate import heightmap_errors, true_volume_cm3
    from dozervision.synth.scan import read_scan_truth, scan_set

    prepare_out(out)

    print("\n== rendering synthetic laser scans (scan camera 1024x768; cached after the first "
          "run)")
    floor60 = scan_set("floor", frames=60)
    pile, floor = scan_set("pile"), scan_set("floor")
    print(f"   bare floor, 60 frames: {floor60}\n   stone pile, 275 frames: {pile}\n"
          f"   bare floor, 275 frames: {floor}")
    # the scan camera's calibration: the synthetic one's truth (as calib/scan_camera.yaml)
    cam = str(write_bytes(out / "scan_camera.yaml",
                          (floor60 / "truth" / "scan_camera.yaml").read_bytes()))
    print(f"   scan camera (its true calibration): {cam}")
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
