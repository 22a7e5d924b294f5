"""A synthetic scan taken with a bumped scan camera: rendered from a moved and turned camera,
processed with the calibrated one (the camera was knocked between two scans).

:func:`bumped_scan_set` renders a scene of :func:`dozervision.synth.scan.make_scan_scene` with
the true scan camera displaced by ``shift_mm`` (world frame, mm) and turned by
``turn_deg`` (a rotation vector in the camera frame, degrees); its manifest is like those of
:func:`dozervision.synth.scan.scan_set`; ``truth/scan_camera.yaml`` is the calibrated
(unbumped) camera, the one a user still holds, ``truth/bumped_camera.yaml`` the camera that
took the images, and ``truth.json`` the scene and the bump. The scene's true heights are
those of the unbumped :func:`~dozervision.synth.scan.scan_set` of the same scene.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.files import save_camera
from dozervision.camera.model import CameraModel
from dozervision.config import default_rig
from dozervision.laser.scandir import frame_name, rig_metadata, scan_id_from_text, write_manifest
from dozervision.synth.rigs import scan_camera
from dozervision.synth.scan import ScanRenderer, make_scan_scene
from dozervision.synth.store import cached, write_png

#: the bump of the figure: 3 mm along X, -2 mm along Y, 2 mm up; 0.3 deg about the camera's
#: x axis and 0.2 deg about its y axis
BUMP_SHIFT_MM = (3.0, -2.0, 2.0)
BUMP_TURN_DEG = (0.3, 0.2, 0.0)


def bumped_camera(camera: CameraModel, shift_mm, turn_deg) -> CameraModel:
    """``camera`` with its centre moved by ``shift_mm`` (world, mm) and its orientation turned
    by the rotation vector ``turn_deg`` (camera frame, degrees)."""
    rd, _ = cv2.Rodrigues(np.radians(np.asarray(turn_deg, dtype=np.float64)))
    rot = rd @ camera.rotation
    centre = camera.centre_world_mm + np.asarray(shift_mm, dtype=np.float64)
    return camera.with_floor_pose(rot, -rot @ centre)


def bumped_scan_set(name: str = "floor", shift_mm=BUMP_SHIFT_MM, turn_deg=BUMP_TURN_DEG
                    ) -> Path:
    """The rig's full 275-frame scan of scene ``name`` taken with the bumped camera (cached
    under ``$DOZERVISION_CACHE``; the first call renders for about a minute)."""
    params = {"name": name, "shift_mm": [float(v) for v in shift_mm],
              "turn_deg": [float(v) for v in turn_deg], "v": 1}

    def build(out: Path) -> None:
        true_cam = scan_camera()
        cam = bumped_camera(true_cam, shift_mm, turn_deg)
        renderer = ScanRenderer(make_scan_scene(name, camera=cam))
        rows = []
        ms = renderer.scene.microsteps
        write_png(out / "laser_off.png", renderer.laser_off(), compression=1)
        for i, m in enumerate(ms):
            write_png(out / frame_name(i), renderer.frame(m, i), compression=1)
            rows.append({"file": frame_name(i), "microstep": int(m),
                         "t_s": round(0.25 + 0.1 * i, 6)})
        write_manifest(out, rows, scan_id=scan_id_from_text(f"bumped-{name}-{params}"),
                       start_time="2024-05-01T11:00:00.000+00:00", camera=None,
                       rig=rig_metadata(default_rig()), image_size=cam.image_size,
                       extra={"source": "synthetic, bumped scan camera (tests/bumped_scan.py)"})
        tdir = out / "truth"
        tdir.mkdir()
        save_camera(true_cam, tdir / "scan_camera.yaml")
        save_camera(cam, tdir / "bumped_camera.yaml")
        (out / "truth.json").write_text(json.dumps({"scene": name, "bump": params,
                                                    "n_frames": len(ms)}, indent=1))

    return cached("scan-bumped", params, build, producer=__name__)


if __name__ == "__main__":
    import time

    t = time.perf_counter()
    print(bumped_scan_set("floor"), f"{time.perf_counter() - t:.1f} s")
