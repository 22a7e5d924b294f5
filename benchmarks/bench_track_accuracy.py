"""Tracker accuracy on the synthetic rig's scenes (the figures in docs/figures.md; tests assert
them).

Tracks every frame of each cached scene with the true camera (and the Table A.3 moves also
with `make demo`'s calibration of it, calib/tracking_camera.yaml) and prints the errors against
the ground truth.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dozervision.camera.files import load_camera
from dozervision.synth.evaluate import displacement_errors_pct, track_sequence, tracking_errors
from dozervision.synth.tracking import tracking_set
from dozervision.tracking.tracker import STATUSES

REPO = Path(__file__).resolve().parents[1]


def main() -> dict:
    out = {}
    print("tracker accuracy against the synthetic truth (640x480, ~2.9 mm/px, noise sd 2):")
    for name in ("path", "distractors", "leave"):
        results, truth = track_sequence(tracking_set(name))
        e = tracking_errors(results, truth).summary()
        counts = {s: sum(r.status == s for r in results) for s in STATUSES}
        print(f"  {name:<12} centre {e['centre_px_median']:.4f} px median, "
              f"{e['centre_px_p95']:.4f} px p95; world {e['world_mm_median']:.3f} mm median; "
              f"heading {e['heading_deg_median']:.4f} deg median; false poses "
              f"{e['false_poses']}; {counts}")
        out[name] = e | counts
    for label, cam in (("true camera", None),
                       ("calibrated", load_camera(REPO / "calib" / "tracking_camera.yaml"))):
        results, truth = track_sequence(tracking_set("moves"), cam)
        rel = np.array(list(displacement_errors_pct(results, truth).values()))
        print(f"  moves ({label}): {len(rel)} displacements 0.36-1.4 m, error mean "
              f"{rel.mean():+.4f} %, max |error| {np.abs(rel).max():.4f} %, "
              f"{(rel > 0).sum()} long / {(rel < 0).sum()} short")
        out[f"moves {label}"] = {"mean_pct": float(rel.mean()),
                                 "max_abs_pct": float(np.abs(rel).max())}
    results, truth = track_sequence(tracking_set("still"))
    xs = np.array([[r.pose.x_c_mm, r.pose.y_c_mm, r.pose.heading_deg] for r in results if r.pose])
    sd = xs.std(axis=0)
    print(f"  still: frame-to-frame sd x_c {sd[0]:.4f} mm, y_c {sd[1]:.4f} mm, heading "
          f"{sd[2]:.4f} deg ({len(xs)} frames)")
    out["still"] = {"sd_x_mm": float(sd[0]), "sd_y_mm": float(sd[1]),
                    "sd_heading_deg": float(sd[2])}
    assert math.isfinite(sd[0])
    return out


if __name__ == "__main__":
    main()
