"""The whole rig in one run on the synthetic rig: both cameras calibrated, the laser calibrated,
a live pre-pass scan over a real pseudo-terminal to the PC1 emulator (``sim-pc1`` as a second
process, its motor's true state in a side-channel file), a tracked pass publishing POSE and
PROFILE to it, a live post-pass scan of the pile as the pass left it, the difference, the
profile variables along the pass, and a report of every step against the synthetic truth.

The pass (:func:`dozervision.synth.live_camera.pass_cut`): the robot of the tracking scenario
``pass`` drives along Y = -250 mm over the scan scene ``pile``; the blade of the rig's
``[robot] blade_width`` cuts along that line down to the floor and leaves ridges of
``[robot] ridge_width`` beside it; the camera ``synth-scan:pile-after`` renders the result.
Every step runs as its command runs (``dozervision.cli.main``), printing as it does.

One pass is one directory, ``PASS_DIR`` (:data:`PASS_ENTRIES`, docs/passes.md): ``pre/`` and
``post/`` (scan directories with their ``heightmap.npz``), ``poses.csv`` (the pose log of
``track --heightmap``), ``diff/`` (``diff.png``, ``diff_mean_height.png``), ``aux.csv`` and
``aux.png``, ``pc1.json`` (the emulator's counters), ``truth.json`` (the pass's truth and every
figure measured against it) and ``report.md``. Lengths mm, volumes cm^3, world frame of SPEC.md.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

__all__ = ["PASS_ENTRIES", "aux_truth", "run_rig", "volume_truth"]

#: the entries of a pass directory, in the order the run writes them
PASS_ENTRIES = ("pre", "poses.csv", "post", "diff", "aux.csv", "aux.png", "pc1.json",
                "truth.json", "report.md")


def _grid_truth(field) -> SimpleNamespace:
    """A height field as the evaluators want a scan's truth (``height_at``, the true camera,
    laser and schedule of the synthetic scan rig)."""
    from dozervision.config import default_rig
    from dozervision.synth.rigs import scan_camera
    from dozervision.synth.scan import _bilinear, true_laser_geometry

    xs, ys, h = field.truth_grid()
    cell = float(xs[1] - xs[0])
    ms = np.asarray(default_rig().laser.frame_microsteps(), dtype=np.int64)

    def height_at(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return _bilinear(h, float(xs[0]), float(ys[0]), cell, x, y, outside=np.nan)

    return SimpleNamespace(x_mm=xs, y_mm=ys, height_mm=h, height_at=height_at,
                           camera=scan_camera(), laser=true_laser_geometry(),
                           stripes=SimpleNamespace(microsteps=ms))


def volume_truth(pre_field, post_field, pre_map, post_map) -> dict:
    """The true volume removed and added (cm^3) over the cells of the two maps' grid known in
    both (the cells ``diff`` compares), from the true cell means of the two fields."""
    from dozervision.synth.evaluate import true_cell_means

    cells = pre_map.known & post_map.known
    d = (true_cell_means(_grid_truth(post_field), post_map)
         - true_cell_means(_grid_truth(pre_field), pre_map))
    a = pre_map.cell_mm ** 2 / 1000.0
    d = np.where(cells & np.isfinite(d), d, 0.0)
    return {"removed_cm3": float(-d[d < 0].sum() * a), "added_cm3": float(d[d > 0].sum() * a),
            "cells_compared": int(cells.sum())}


def aux_truth(field, x_b: np.ndarray, y_b: np.ndarray, width_mm: float,
              eps_mm: float) -> np.ndarray:
    """True mean height (mm) of ``field`` over the blade strip at each (x_b, y_b) of a pass
    heading +X: |X - x_b| <= eps, |Y - y_b| <= width / 2 (h_b, A.31-A.34; z_b on the post-pass
    field), on a 1 mm sample grid."""
    t = _grid_truth(field)
    u = np.arange(-eps_mm, eps_mm + 1e-9, 1.0)
    v = np.arange(-width_mm / 2, width_mm / 2 + 1e-9, 1.0)
    xx = x_b[:, None, None] + u[None, None, :]
    yy = y_b[:, None, None] + v[None, :, None]
    xx, yy = np.broadcast_arrays(xx, yy)
    return np.nanmean(t.height_at(xx, yy), axis=(1, 2))


def _run(step: str, argv: list[str]) -> None:
    """Run ``dozervision ARGV`` in this process; a failing step stops the run (SystemExit)."""
    from dozervision.cli import main

    print(f"\n== {step}: dozervision {' '.join(argv)}", flush=True)
    rc = main(argv)
    if rc:
        raise SystemExit(rc)


def calibrate_cameras(out: Path, *, seed: int, views: int) -> dict:
    """Both cameras from their synthetic chessboard sets (intrinsics, then the floor pose);
    returns their errors against the true cameras."""
    from dozervision.camera.files import load_camera
    from dozervision.synth.datasets import calibration_set, floor_set
    from dozervision.synth.evaluate import camera_errors
    from dozervision.synth.rigs import scan_camera, tracking_camera

    sets = {"tracking_camera": (calibration_set(seed=seed, n_views=views), floor_set(seed=seed),
                                tracking_camera(), "9x6", "30", "7x5", "150"),
            "scan_camera": (calibration_set(seed=3, n_views=20,
                                            camera=scan_camera(with_floor_pose=False),
                                            distance_mm=(1300.0, 2000.0)),
                            floor_set(seed=3, n_images=2, camera=scan_camera()), scan_camera(),
                            None, None, None, None)}
    figures = {}
    for name, (calib, floor, true_cam, pattern, square, fpattern, fsquare) in sets.items():
        ct = json.loads((calib / "truth.json").read_text())
        ft = json.loads((floor / "truth.json").read_text())
        pattern = pattern or "x".join(str(n) for n in ct["pattern"])
        fpattern = fpattern or "x".join(str(n) for n in ft["pattern"])
        cam_file = out / f"{name}.yaml"
        _run(f"calibrate the {name.replace('_', ' ')}",
             ["calibrate", "--pattern", pattern, "--square", square or str(ct["square_mm"]),
              "-o", str(cam_file), "--report", str(out / f"report_{name}"),
              str(calib / "view_*.png")])
        _run(f"the {name.replace('_', ' ')}'s floor pose",
             ["calibrate-floor", "--camera", str(cam_file), "--pattern", fpattern, "--square",
              fsquare or str(ft["square_mm"]), "-o", str(cam_file),
              *(str(floor / f) for f in ft["files"][:2])])
        e = camera_errors(load_camera(cam_file), true_cam)
        figures[name] = {
            "focal_error_px": max(abs(r - t) for _, t, r in e.intrinsics[:2]),
            "centre_error_mm": float(np.linalg.norm(e.centre_mm)),
            "world_error_mean_mm": float(np.mean([v.mean() for v in e.world_mm.values()])),
            "world_error_max_mm": float(max(v.max() for v in e.world_mm.values()))}
    return figures


def calibrate_laser(out: Path) -> dict:
    """``calibrate-laser`` on a rendered 60-frame bare-floor scan with the calibrated scan
    camera; its plane against the true one."""
    from dozervision.laser.laser_files import load_laser_geometry
    from dozervision.synth.scan import scan_set, true_laser_geometry

    floor60 = scan_set("floor", frames=60)
    laser = out / "laser.yaml"
    _run("calibrate the laser (a bare-floor scan)",
         ["calibrate-laser", str(floor60), "--camera", str(out / "scan_camera.yaml"),
          "-o", str(laser)])
    got, true = load_laser_geometry(laser), true_laser_geometry()
    a = np.asarray(true.axis_dir, dtype=np.float64)
    a /= np.linalg.norm(a)
    d = np.subtract(got.axis_point_mm, true.axis_point_mm)
    g = np.asarray(got.axis_dir, dtype=np.float64)
    return {"axis_offset_mm": float(np.linalg.norm(d - (d @ a) * a)),  # across the axis
            "axis_dir_error_deg": float(np.degrees(np.arccos(min(1.0, abs(g @ a)
                                                                  / np.linalg.norm(g))))),
            "angle0_error_deg": float(got.angle0_deg - true.angle0_deg)}


def _start_pc1(run_dir: Path, summary: Path) -> tuple[subprocess.Popen, Path, Path]:
    """``sim-pc1`` on a new pty (symlink ``run_dir/pc1``) with its motor's state file."""
    link, state = run_dir / "pc1", run_dir / "motor.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link), "--motor-state",
         str(state), "--quiet", "--summary", str(summary)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t_end = time.monotonic() + 30
    while not (link.exists() and state.exists()):
        if proc.poll() is not None or time.monotonic() > t_end:
            proc.kill()
            err = proc.stderr.read() if proc.stderr else ""
            raise RuntimeError(f"sim-pc1 did not start: {err}")
        time.sleep(0.05)
    return proc, link, state


def _stop_pc1(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def live_pass(out: Path, pas: Path, *, fps: float) -> None:
    """The pass over the emulator: live pre-pass scan, tracked pass with PROFILE, live
    post-pass scan; the emulator's counters in ``pas/pc1.json``."""
    from dozervision.synth.tracking import scenario

    n_track = len(scenario("pass")[1])
    cam, laser = out / "scan_camera.yaml", out / "laser.yaml"
    with tempfile.TemporaryDirectory(prefix="dozervision-rig-") as tmp:
        proc, link, state = _start_pc1(Path(tmp), pas / "pc1.json")
        try:
            for scene, d in (("pile", "pre"), (None, None), ("pile-after", "post")):
                if scene is None:
                    _run("the tracked pass, POSE and PROFILE to PC1",
                         ["track", "--source", "synth:pass", "--camera",
                          str(out / "tracking_camera.yaml"), "--no-realtime", "--max-frames",
                          str(n_track), "--log", str(pas / "poses.csv"), "--serial", str(link),
                          "--heightmap", str(pas / "pre" / "heightmap.npz")])
                    continue
                _run(f"live {d}-pass scan", [
                    "scan", "--source", f"synth-scan:{scene}@{state}", "--serial", str(link),
                    "--out", str(pas / d), "--camera", str(cam), "--laser", str(laser),
                    "--fps", f"{fps:g}", "--quiet"])
        finally:
            _stop_pc1(proc)


def measure(pas: Path) -> dict:
    """Every figure of the pass against its truth (``diff`` and ``aux`` run here)."""
    from dozervision.config import default_rig
    from dozervision.laser.height_diff import diff_height_maps
    from dozervision.laser.heightmap_files import load_npz
    from dozervision.synth.evaluate import heightmap_errors
    from dozervision.synth.live_camera import pass_cut
    from dozervision.synth.scan import make_pile
    from dozervision.synth.tracking import scenario
    from dozervision.tracking.poselog import read_pose_log

    pre_npz, post_npz = pas / "pre" / "heightmap.npz", pas / "post" / "heightmap.npz"
    _run("the difference", ["diff", str(pre_npz), str(post_npz), "-o", str(pas / "diff")])
    _run("the profile variables along the pass",
         ["aux", "--heightmap", str(pre_npz), "--poses", str(pas / "poses.csv"), "--post",
          str(post_npz), "-o", str(pas / "aux.csv"), "--plot", str(pas / "aux.png")])
    cut, pile = pass_cut(), make_pile(0)
    pre, post = load_npz(pre_npz), load_npz(post_npz)
    vc = diff_height_maps(pre_npz, post_npz, pictures=False).change
    vt = volume_truth(pile, cut.field, pre, post)
    scans = {name: heightmap_errors(m, _grid_truth(f)).as_dict()
             for name, m, f in (("pre", pre, pile), ("post", post, cut.field))}
    truth = scenario("pass")[1]
    rows = read_pose_log(pas / "poses.csv")
    pos, head = [], []
    for r, t in zip(rows, truth, strict=False):
        if r.pose is not None:
            q = r.pose
            pos.append(math.hypot(q.x_c_mm - t.x_c_mm, q.y_c_mm - t.y_c_mm))
            head.append((q.heading_deg - t.heading_deg + 180.0) % 360.0 - 180.0)
    tracking = {"frames": len(rows), "tracked": len(pos),
                "position_error_p50_mm": float(np.median(pos)),
                "position_error_p95_mm": float(np.percentile(pos, 95)),
                "heading_error_p95_deg": float(np.percentile(np.abs(head), 95))}
    aux = _aux_figures(pas / "aux.csv", pile, cut, default_rig())
    return {"pass": cut.params(), "volume": {"measured": {"removed_cm3": vc.removed_cm3,
                                                          "added_cm3": vc.added_cm3},
                                             "truth_compared_cells": vt},
            "scans": scans, "tracking": tracking, "aux": aux,
            "pc1": json.loads((pas / "pc1.json").read_text())}


def _aux_figures(aux_csv: Path, pile, cut, rig) -> dict:
    """h_b (pre-pass) and z_b (post-pass) of ``aux.csv`` against the true fields' strip means
    at the logged blade points, over the rows where both are known."""
    import csv

    with aux_csv.open(newline="") as f:
        rows = list(csv.DictReader(f))

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r.get(name) not in (None, "") else math.nan
                         for r in rows])

    xb, yb = col("x_b_mm"), col("y_b_mm")
    ok = np.isfinite(xb) & np.isfinite(yb)
    w, eps = rig.robot.blade_width_mm, rig.robot.epsilon_mm
    out = {"rows": len(rows)}
    for name, fld in (("h_b_mm", pile), ("z_b_mm", cut.field)):
        got = col(name)
        true = np.full_like(got, np.nan)
        true[ok] = aux_truth(fld, xb[ok], yb[ok], w, eps)
        err = np.abs(got - true)[np.isfinite(got) & np.isfinite(true)]
        out[name] = {"known": int(err.size),
                     "error_p50_mm": float(np.median(err)) if err.size else math.nan,
                     "error_p95_mm": float(np.percentile(err, 95)) if err.size else math.nan,
                     "true_max_mm": float(np.nanmax(true)) if ok.any() else math.nan}
    return out


def report_text(fig: dict, times: dict) -> str:
    """The pass's report (Markdown): each step's measurement against the truth."""
    v, vt = fig["volume"]["measured"], fig["volume"]["truth_compared_cells"]
    p = fig["pass"]
    lines = ["# The whole rig, one synthetic pass", "",
             f"Blade {p['blade_width_mm']:g} mm wide along Y = {p['y_b_mm']:g} mm from X = "
             f"{p['x_from_mm']:g} to {p['x_to_mm']:g} mm, ridges {p['ridge_width_mm']:g} mm; "
             f"truth over the whole grid: removed {p['removed_cm3']:.1f} cm^3, spilt into the "
             f"ridges {p['added_cm3']:.1f} cm^3.", "",
             "| step | measured | truth | error |", "|---|---|---|---|"]
    for name, c in fig["cameras"].items():
        lines.append(f"| calibrate {name} | world error over the image, mean "
                     f"{c['world_error_mean_mm']:.2f} mm (max {c['world_error_max_mm']:.2f}) | "
                     f"the synthetic camera | centre {c['centre_error_mm']:.2f} mm, focal "
                     f"{c['focal_error_px']:.2f} px |")
    las = fig["laser"]
    lines.append(f"| calibrate-laser | the laser's axis and angle | the true laser | axis "
                 f"{las['axis_offset_mm']:.2f} mm off, {las['axis_dir_error_deg']:.3f} deg out "
                 f"of line; start angle {las['angle0_error_deg']:+.4f} deg |")
    for name in ("pre", "post"):
        s = fig["scans"][name]
        lines.append(f"| live {name}-pass scan | {100 * s['known']:.1f} % known | true heights | "
                     f"mean abs {s['mae_all_mm']:.3f} mm, bias {s['bias_mm']:+.3f} mm, p99 "
                     f"{s['p99_mm']:.2f} mm |")
    t = fig["tracking"]
    lines.append(f"| track (POSE + PROFILE) | {t['tracked']}/{t['frames']} frames tracked | the "
                 f"scenario's poses | position p50 {t['position_error_p50_mm']:.2f} mm, p95 "
                 f"{t['position_error_p95_mm']:.2f} mm; heading p95 "
                 f"{t['heading_error_p95_deg']:.2f} deg |")
    for key in ("removed_cm3", "added_cm3"):
        err = 100 * (v[key] - vt[key]) / vt[key] if vt[key] else math.nan
        lines.append(f"| diff: {key.split('_')[0]} | {v[key]:.1f} cm^3 | {vt[key]:.1f} cm^3 | "
                     f"{err:+.1f} % |")
    for key, label in (("h_b_mm", "aux: h_b (pre)"), ("z_b_mm", "aux: z_b (post)")):
        a = fig["aux"][key]
        lines.append(f"| {label} | {a['known']} poses | strip means of the true field (max "
                     f"{a['true_max_mm']:.1f} mm) | p50 {a['error_p50_mm']:.2f} mm, p95 "
                     f"{a['error_p95_mm']:.2f} mm |")
    pc1 = fig["pc1"]
    lines += ["", f"PC1 emulator: {pc1['profile']['received']} PROFILE frames received "
              f"({pc1['profile']['with_known_values']} with known values), "
              f"{pc1['steps']['ok']} steps done, scans started {pc1['scans']['started']}, "
              f"ended {pc1['scans']['ended']}.", "",
              "Times (s): " + ", ".join(f"{k} {s:.1f}" for k, s in times.items()), "",
              "Pictures: [diff](diff/diff.png), [mean height](diff/diff_mean_height.png), "
              "[variables](aux.png), [pre-pass map](pre/heightmap.png), "
              "[post-pass map](post/heightmap.png).", ""]
    return "\n".join(lines)


def run_rig(out: Path, *, seed: int = 1, views: int = 20, fps: float = 30.0,
            name: str = "pass1") -> int:
    """The whole run (module docstring) into ``out``, the pass in ``out/NAME``; 0, or the exit
    code of the first step that failed."""
    from dozervision.outputs import write_text
    from dozervision.synth.demo import prepare_out

    prepare_out(out)
    pas = out / name
    pas.mkdir(exist_ok=True)
    times: dict[str, float] = {}
    t0 = time.monotonic()
    try:
        cameras = calibrate_cameras(out, seed=seed, views=views)
        laser = calibrate_laser(out)
        times["calibration"] = time.monotonic() - t0
        live_pass(out, pas, fps=fps)
        times["live pass"] = time.monotonic() - t0 - times["calibration"]
        fig = {"cameras": cameras, "laser": laser, **measure(pas)}
    except SystemExit as exc:
        return int(exc.code or 1)
    times["total"] = time.monotonic() - t0
    fig["times_s"] = times
    write_text(pas / "truth.json", json.dumps(fig, indent=1, default=float) + "\n")
    text = report_text(fig, times)
    write_text(pas / "report.md", text)
    print("\n" + text)
    return 0
