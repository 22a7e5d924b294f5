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
figure measured against it), ``report.md`` and ``pass.json`` (:func:`write_pass_json`: the
manifest that lets ``reprocess``, ``diff`` and ``aux`` take the pass as a unit). Lengths mm,
volumes cm^3, world frame of SPEC.md.

Nothing waits for what it does not need: the pre-pass scan camera's renderer is built while the
calibrations run (:func:`_warm_pile_renderer`), and the figures against the truth are measured
in a second process as soon as each step is done (:data:`TRUTH_JOBS`), while the next runs.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

__all__ = ["PASS_ENTRIES", "SCAN_FPS", "STEPPER_MOVE_S", "TRUTH_JOBS", "aux_truth", "run_rig",
           "volume_truth", "write_pass_json"]

#: the entries of a pass directory, in the order the run writes them (pass.json last:
#: :mod:`dozervision.passes`)
PASS_ENTRIES = ("pre", "poses.csv", "post", "diff", "aux.csv", "aux.png", "pc1.json",
                "truth.json", "report.md", "pass.json")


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


def volume_truth(pre_means: np.ndarray, post_means: np.ndarray, pre_map, post_map) -> dict:
    """The true volume removed and added (cm^3) over the cells of the two maps' grid known in
    both (the cells ``diff`` compares), from the true cell means of the two fields over that
    grid (:func:`dozervision.synth.evaluate.true_cell_means`)."""
    cells = pre_map.known & post_map.known
    d = post_means - pre_means
    a = pre_map.cell_mm ** 2 / 1000.0
    d = np.where(cells & np.isfinite(d), d, 0.0)
    return {"removed_cm3": float(-d[d < 0].sum() * a), "added_cm3": float(d[d > 0].sum() * a),
            "cells_compared": int(cells.sum())}


def aux_truth(t, x_b: np.ndarray, y_b: np.ndarray, width_mm: float,
              eps_mm: float) -> np.ndarray:
    """True mean height (mm) of a field (its :func:`_grid_truth` ``t``) over the blade strip at
    each (x_b, y_b) of a pass heading +X: |X - x_b| <= eps, |Y - y_b| <= width / 2 (h_b,
    A.31-A.34; z_b on the post-pass field), on a 1 mm sample grid."""
    u = np.arange(-eps_mm, eps_mm + 1e-9, 1.0)
    v = np.arange(-width_mm / 2, width_mm / 2 + 1e-9, 1.0)
    xx = x_b[:, None, None] + u[None, None, :]
    yy = y_b[:, None, None] + v[None, :, None]
    xx, yy = np.broadcast_arrays(xx, yy)
    return np.nanmean(t.height_at(xx, yy), axis=(1, 2))


#: how long the emulated stepper takes per STEP_REQ (sim-pc1 ``--move-time``), s: one or two
#: microsteps (0.06-0.11 deg) at a driver's few thousand microsteps/s take well under a
#: millisecond; the rest is the laser mount settling
STEPPER_MOVE_S = 0.005
#: the scan camera's frame rate in the demo's live scans, Hz (an XGA machine-vision camera's;
#: the reference rig's Dragonfly2 ran at 30)
SCAN_FPS = 60.0


def _run(step: str, argv: list[str], times: dict[str, float] | None = None) -> None:
    """Run ``dozervision ARGV`` in this process; a failing step stops the run (SystemExit).
    ``times``: the step's wall time (s) is added under ``step``."""
    from dozervision.cli import main

    print(f"\n== {step}: dozervision {' '.join(argv)}", flush=True)
    t0 = time.monotonic()
    rc = main(argv)
    if times is not None:
        times[step] = time.monotonic() - t0
    if rc:
        raise SystemExit(rc)


def calibrate_cameras(out: Path, *, seed: int, views: int,
                      times: dict[str, float] | None = None) -> dict:
    """Both cameras from their synthetic chessboard sets (intrinsics, then the floor pose);
    returns their errors against the true cameras (``times``: as :func:`_run`)."""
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
              str(calib / "view_*.png")], times)
        _run(f"the {name.replace('_', ' ')}'s floor pose",
             ["calibrate-floor", "--camera", str(cam_file), "--pattern", fpattern, "--square",
              fsquare or str(ft["square_mm"]), "-o", str(cam_file),
              *(str(floor / f) for f in ft["files"][:2])], times)
        e = camera_errors(load_camera(cam_file), true_cam)
        figures[name] = {
            "focal_error_px": max(abs(r - t) for _, t, r in e.intrinsics[:2]),
            "centre_error_mm": float(np.linalg.norm(e.centre_mm)),
            "world_error_mean_mm": float(np.mean([v.mean() for v in e.world_mm.values()])),
            "world_error_max_mm": float(max(v.max() for v in e.world_mm.values()))}
    return figures


def calibrate_laser(out: Path, times: dict[str, float] | None = None) -> dict:
    """``calibrate-laser`` on a rendered 60-frame bare-floor scan with the calibrated scan
    camera; its plane against the true one (``times``: as :func:`_run`)."""
    from dozervision.laser.laser_files import load_laser_geometry
    from dozervision.synth.scan import scan_set, true_laser_geometry

    floor60 = scan_set("floor", frames=60)
    laser = out / "laser.yaml"
    _run("calibrate the laser (a bare-floor scan)",
         ["calibrate-laser", str(floor60), "--camera", str(out / "scan_camera.yaml"),
          "-o", str(laser)], times)
    got, true = load_laser_geometry(laser), true_laser_geometry()
    a = np.asarray(true.axis_dir, dtype=np.float64)
    a /= np.linalg.norm(a)
    d = np.subtract(got.axis_point_mm, true.axis_point_mm)
    g = np.asarray(got.axis_dir, dtype=np.float64)
    return {"axis_offset_mm": float(np.linalg.norm(d - (d @ a) * a)),  # across the axis
            "axis_dir_error_deg": float(np.degrees(np.arccos(min(1.0, abs(g @ a)
                                                                  / np.linalg.norm(g))))),
            "angle0_error_deg": float(got.angle0_deg - true.angle0_deg)}


def _start_pc1(run_dir: Path, summary: Path, move_s: float = STEPPER_MOVE_S
               ) -> tuple[subprocess.Popen, Path, Path]:
    """``sim-pc1`` on a new pty (symlink ``run_dir/pc1``) with its motor's state file; its
    stepper takes ``move_s`` per move."""
    link, state = run_dir / "pc1", run_dir / "motor.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "dozervision", "sim-pc1", "--pty", str(link), "--motor-state",
         str(state), "--move-time", f"{move_s:g}", "--quiet", "--summary", str(summary)],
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


def live_pass(out: Path, pas: Path, *, fps: float, move_s: float = STEPPER_MOVE_S,
              times: dict[str, float] | None = None, pool=None,
              jobs: dict | None = None) -> None:
    """The pass over the emulator: live pre-pass scan, tracked pass with PROFILE, live
    post-pass scan; the emulator's counters in ``pas/pc1.json`` (``times``: as
    :func:`_run`). Each step's figures against the truth are queued on ``pool`` into ``jobs``
    as soon as it is done (:func:`submit_truth`)."""
    jobs = {} if jobs is None else jobs
    from dozervision.synth.tracking import scenario

    n_track = len(scenario("pass")[1])
    cam, laser = out / "scan_camera.yaml", out / "laser.yaml"
    with tempfile.TemporaryDirectory(prefix="dozervision-rig-") as tmp:
        proc, link, state = _start_pc1(Path(tmp), pas / "pc1.json", move_s)
        try:
            for scene, d in (("pile", "pre"), (None, None), ("pile-after", "post")):
                if scene is None:
                    _run("the tracked pass, POSE and PROFILE to PC1",
                         ["track", "--source", "synth:pass", "--camera",
                          str(out / "tracking_camera.yaml"), "--no-realtime", "--max-frames",
                          str(n_track), "--log", str(pas / "poses.csv"), "--serial", str(link),
                          "--heightmap", str(pas / "pre" / "heightmap.npz")], times)
                    submit_truth(pool, pas, ("tracking", "strips"), jobs)
                    continue
                _run(f"live {d}-pass scan", [
                    "scan", "--source", f"synth-scan:{scene}@{state}", "--serial", str(link),
                    "--out", str(pas / d), "--camera", str(cam), "--laser", str(laser),
                    "--fps", f"{fps:g}", "--quiet"], times)
                submit_truth(pool, pas, (d,), jobs)
        finally:
            _stop_pc1(proc)


def _warm_pile_renderer() -> threading.Thread:
    """Build the pre-pass scan camera's renderer (``synth-scan:pile``: every sample ray's
    surface point and laser terms, several seconds) in a thread while the calibrations run;
    ``scan`` finds it in :func:`dozervision.synth.scan.scan_renderer`'s memory. Join it before
    the scan: the scan forks its height-map worker at its start."""
    from dozervision.synth.scan import scan_renderer

    t = threading.Thread(target=scan_renderer, args=("pile",), kwargs={"supersample": 1},
                         name="warm-pile-renderer", daemon=True)
    t.start()
    return t


def _field(which: str):
    """The true height field of the pass's ``pre`` (the scan pile) or ``post`` scan (the pile
    as the pass left it)."""
    from dozervision.synth.live_camera import pass_cut
    from dozervision.synth.scan import make_pile

    return make_pile(0) if which == "pre" else pass_cut().field


def scan_figures(npz: Path, which: str) -> dict:
    """The ``pre`` or ``post`` scan's height map ``npz`` against its true field: its errors
    (:func:`dozervision.synth.evaluate.heightmap_errors`) and the true cell means over its
    grid (for :func:`volume_truth`); for ``post`` also the pass's parameters."""
    from dozervision.laser.heightmap_files import load_npz
    from dozervision.synth.evaluate import heightmap_errors, true_cell_means
    from dozervision.synth.live_camera import pass_cut

    hm, truth = load_npz(npz), _grid_truth(_field(which))
    out = {"errors": heightmap_errors(hm, truth).as_dict(),
           "cell_means": true_cell_means(truth, hm)}
    if which == "post":
        out["pass"] = pass_cut().params()
    return out


def tracking_figures(poses_csv: Path) -> dict:
    """The pose log's robot centre and heading against the scenario ``pass``'s truth."""
    from dozervision.synth.tracking import scenario
    from dozervision.tracking.poselog import read_pose_log

    truth = scenario("pass")[1]
    rows = read_pose_log(poses_csv)
    pos, head = [], []
    for r, t in zip(rows, truth, strict=False):
        if r.pose is not None:
            q = r.pose
            pos.append(math.hypot(q.x_c_mm - t.x_c_mm, q.y_c_mm - t.y_c_mm))
            head.append((q.heading_deg - t.heading_deg + 180.0) % 360.0 - 180.0)
    return {"frames": len(rows), "tracked": len(pos),
            "position_error_p50_mm": float(np.median(pos)),
            "position_error_p95_mm": float(np.percentile(pos, 95)),
            "heading_error_p95_deg": float(np.percentile(np.abs(head), 95))}


def strip_truth(poses_csv: Path) -> dict[str, np.ndarray]:
    """The true h_b (pre-pass field) and z_b (post-pass field) at every row of the pose log
    (:func:`aux_truth` at its logged blade point; NaN on a lost row); aux.csv has the same
    rows."""
    from dozervision.config import default_rig
    from dozervision.tracking.poselog import read_pose_log

    rows = read_pose_log(poses_csv)
    xb = np.array([r.pose.x_b_mm if r.pose is not None else math.nan for r in rows])
    yb = np.array([r.pose.y_b_mm if r.pose is not None else math.nan for r in rows])
    ok = np.isfinite(xb) & np.isfinite(yb)
    robot = default_rig().robot
    out = {}
    for name, which in (("h_b_mm", "pre"), ("z_b_mm", "post")):
        true = np.full(xb.shape, np.nan)
        true[ok] = aux_truth(_grid_truth(_field(which)), xb[ok], yb[ok], robot.blade_width_mm,
                             robot.epsilon_mm)
        out[name] = true
    return out


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run stops its worker itself


def truth_worker():
    """One worker process for the figures against the truth (:data:`TRUTH_JOBS`), so that they
    are measured while the rig runs, not after it: spawned (a fresh interpreter: nothing of
    this process's threads, locks or OpenCV pool is inherited), started at its first job."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_ignore_sigint)


#: the figures :func:`measure` takes, by name: the function, the pass's file it reads and its
#: other arguments; each is queued as soon as that file is there (:func:`submit_truth`)
TRUTH_JOBS = {"pre": (scan_figures, "pre/heightmap.npz", ("pre",)),
              "tracking": (tracking_figures, "poses.csv", ()),
              "strips": (strip_truth, "poses.csv", ()),
              "post": (scan_figures, "post/heightmap.npz", ("post",))}


def submit_truth(pool, pas: Path, names: tuple[str, ...], jobs: dict) -> None:
    """Queue the :data:`TRUTH_JOBS` ``names`` of the pass ``pas`` on ``pool`` (None: nothing;
    :func:`measure` computes them then) into ``jobs`` (name -> future)."""
    if pool is None:
        return
    for name in names:
        fn, rel, extra = TRUTH_JOBS[name]
        jobs[name] = pool.submit(fn, pas / rel, *extra)


def measure(pas: Path, times: dict[str, float] | None = None,
            jobs: dict | None = None) -> dict:
    """Every figure of the pass against its truth (``diff`` and ``aux`` run here; ``times``:
    as :func:`_run`). ``jobs``: the figures already queued (:func:`submit_truth`), by name;
    the others are computed here."""
    from dozervision.laser.heightmap import volume_change
    from dozervision.laser.heightmap_files import load_npz

    pre_npz, post_npz = pas / "pre" / "heightmap.npz", pas / "post" / "heightmap.npz"
    _run("the difference", ["diff", str(pre_npz), str(post_npz), "-o", str(pas / "diff")],
         times)
    _run("the profile variables along the pass",
         ["aux", "--heightmap", str(pre_npz), "--poses", str(pas / "poses.csv"), "--post",
          str(post_npz), "-o", str(pas / "aux.csv"), "--plot", str(pas / "aux.png")], times)
    t0 = time.monotonic()
    jobs = jobs or {}
    got = {}
    for name, (fn, rel, extra) in TRUTH_JOBS.items():
        got[name] = jobs[name].result() if name in jobs else fn(pas / rel, *extra)
    pre, post = load_npz(pre_npz), load_npz(post_npz)
    vc = volume_change(pre, post, 0.0, True)  # what `diff` printed (its defaults)
    vt = volume_truth(got["pre"]["cell_means"], got["post"]["cell_means"], pre, post)
    aux = _aux_figures(pas / "aux.csv", got["strips"])
    if times is not None:
        times["against the truth"] = time.monotonic() - t0
    return {"pass": got["post"]["pass"],
            "volume": {"measured": {"removed_cm3": vc.removed_cm3, "added_cm3": vc.added_cm3},
                       "truth_compared_cells": vt},
            "scans": {n: got[n]["errors"] for n in ("pre", "post")},
            "tracking": got["tracking"], "aux": aux,
            "pc1": json.loads((pas / "pc1.json").read_text())}


def _aux_figures(aux_csv: Path, strips: dict[str, np.ndarray]) -> dict:
    """h_b (pre-pass) and z_b (post-pass) of ``aux.csv`` against the true fields' strip means
    at the logged blade points (:func:`strip_truth`), over the rows where both are known."""
    import csv

    with aux_csv.open(newline="") as f:  # the pose log's leading "# ..." lines are not rows
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    out: dict = {"rows": len(rows)}
    for name, true in strips.items():
        got = np.array([float(r[name]) if r.get(name) not in (None, "") else math.nan
                        for r in rows])
        if got.shape != true.shape:
            raise RuntimeError(f"{aux_csv}: {got.size} rows, the pose log {true.size}")
        err = np.abs(got - true)[np.isfinite(got) & np.isfinite(true)]
        out[name] = {"known": int(err.size),
                     "error_p50_mm": float(np.median(err)) if err.size else math.nan,
                     "error_p95_mm": float(np.percentile(err, 95)) if err.size else math.nan,
                     "true_max_mm": (float(np.nanmax(true)) if np.isfinite(true).any()
                                     else math.nan)}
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


def run_rig(out: Path, *, seed: int = 1, views: int = 20, fps: float = SCAN_FPS,
            move_s: float = STEPPER_MOVE_S, name: str = "pass1") -> int:
    """The whole run (module docstring) into ``out``, the pass in ``out/NAME``; ``fps``: the
    scan camera's frame rate, Hz; ``move_s``: the emulated stepper's move time, s. 0, or the
    exit code of the first step that failed."""
    from dozervision.outputs import write_text
    from dozervision.synth.demo import prepare_out

    prepare_out(out)
    pas = out / name
    clear_pass(pas)
    times: dict[str, float] = {}
    steps: dict[str, float] = {}
    t0 = time.monotonic()
    pool, jobs = truth_worker(), {}
    try:
        warm = _warm_pile_renderer()
        cameras = calibrate_cameras(out, seed=seed, views=views, times=steps)
        laser = calibrate_laser(out, steps)
        warm.join()
        times["calibration"] = time.monotonic() - t0
        live_pass(out, pas, fps=fps, move_s=move_s, times=steps, pool=pool, jobs=jobs)
        times["live pass"] = time.monotonic() - t0 - times["calibration"]
        fig = {"cameras": cameras, "laser": laser, **measure(pas, steps, jobs)}
    except BaseException as exc:  # a failed step, Ctrl-C: the worker is stopped, not waited for
        from dozervision.laser.scan_pipeline import _stop

        _stop(pool)
        if isinstance(exc, SystemExit):
            return int(exc.code or 1)
        raise
    pool.shutdown()
    times["total"] = time.monotonic() - t0
    fig["times_s"] = times
    fig["step_times_s"] = steps
    fig["settings"] = {"scan_fps": fps, "stepper_move_s": move_s}
    write_text(pas / "truth.json", json.dumps(fig, indent=1, default=float) + "\n")
    text = report_text(fig, times)
    write_text(pas / "report.md", text)
    write_pass_json(out, pas, fps, move_s)
    print("\n" + text)
    return 0


def clear_pass(pas: Path) -> None:
    """Make ``pas`` an empty directory for the run's pass: a previous run's pass there (only
    :data:`PASS_ENTRIES`, and what an interrupted run left) is removed, since the live scans
    refuse a directory holding another scan; a directory holding anything else is refused in
    one line, before any work."""
    import shutil

    from dozervision.errors import UserError, os_reason

    if pas.exists() and not pas.is_dir():
        raise UserError(f"{pas}: not a directory (the demo's pass directory)")
    if pas.is_dir():
        other = sorted(p.name for p in pas.iterdir()
                       if p.name not in PASS_ENTRIES and not p.name.startswith("."))
        if other:
            raise UserError(f"{pas}: holds {other[0]}, which no demo run wrote; move it away "
                            "or choose another --out")
        try:
            shutil.rmtree(pas)
        except OSError as exc:
            raise UserError(f"{pas}: cannot remove the previous run's pass "
                            f"({os_reason(exc)})") from None
    try:
        pas.mkdir()
    except OSError as exc:
        raise UserError(f"{pas}: cannot create the directory ({os_reason(exc)})") from None


def write_pass_json(out: Path, pas: Path, fps: float, move_s: float) -> Path:
    """The pass's pass.json (:mod:`dozervision.passes`): its entries, the commands that wrote
    them, the calibration files, and the maps its diff and aux were computed from (with
    ``diff``'s and ``aux``'s default options, as :func:`measure` ran them)."""
    from dozervision import passes

    scan = ("dozervision scan --source synth-scan:{scene}@STATE --serial PC1 --out {d} "
            f"--camera ../scan_camera.yaml --laser ../laser.yaml --fps {fps:g} "
            f"(sim-pc1 --move-time {move_s:g})")
    produced = {
        "pre": scan.format(scene="pile", d="pre"),
        "poses": "dozervision track --source synth:pass --camera ../tracking_camera.yaml "
                 "--no-realtime --log poses.csv --serial PC1 --heightmap pre/heightmap.npz",
        "post": scan.format(scene="pile-after", d="post"),
        "diff": "dozervision diff pre/heightmap.npz post/heightmap.npz -o diff",
        "aux": "dozervision aux --heightmap pre/heightmap.npz --poses poses.csv --post "
               "post/heightmap.npz -o aux.csv --plot aux.png",
        "pc1": "dozervision sim-pc1 --summary pc1.json", "truth": "dozervision demo",
        "report": "dozervision demo"}
    produced["aux_plot"] = produced["aux"]
    doc = passes.pass_manifest(pas, produced_by=produced, inputs={
        "laser": out / "laser.yaml", "scan_camera": out / "scan_camera.yaml",
        "tracking_camera": out / "tracking_camera.yaml"})
    p = passes.PassDir(pas, doc, {k: pas / v for k, v in doc["entries"].items()})
    p = p.with_derived("diff", {"threshold_mm": 0.0, "measured_only": False, "align": False})
    p = p.with_derived("aux", {"regions": "rotated", "method": "auto", "rig": None})
    return p.save()
