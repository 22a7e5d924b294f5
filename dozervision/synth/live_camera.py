"""A synthetic laser-scan camera for live scans against the PC1 emulator (no hardware).

:class:`LiveScanCamera` is a free-running camera over :class:`~dozervision.synth.scan.
ScanRenderer`: it exposes a frame every ``1 / fps`` s (exposure ``exposure_s``) on the
``time.monotonic()`` clock and keeps, like a camera driver, the newest ``buffer`` frames not yet
read; :meth:`grab` dequeues the oldest of them (waiting for the next exposure when none is
there) and returns its exposure start time, :meth:`retrieve` renders it. Each frame shows the
stripe at the motor's TRUE position in the middle of its exposure and the laser's true state,
both read from the emulator's side channel (:class:`~dozervision.link.pc1_emulator.MotorTruth`,
in-process or following ``sim-pc1 --motor-state FILE``), never from the wire: a frame exposed
while the stepper moves shows an intermediate position, and a motor that slipped shows in the
image, not in PC1's report.

Noise (sensor noise and the speckle's per-frame change) is keyed to the exposure's motor
position and the scan's frame index (:func:`noise_key`), so a frame re-taken at the same
position after a resume renders bit-identically. With ``triggered=True`` the camera is in
external-trigger mode: each :meth:`grab` waits for the next HW_TRIGGER frame the emulator
triggered and renders it at that trigger's motor position.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from dozervision.errors import UserError
from dozervision.link.pc1_emulator import MotorTruth
from dozervision.synth.scan import SCENES, ScanRenderer, scan_renderer
from dozervision.tracking.sources import CameraSettings

__all__ = ["LIVE_SCENES", "LiveScanCamera", "noise_key", "open_live_camera", "pass_cut",
           "pile_after_renderer", "write_truth_files"]

#: the scenes of ``synth-scan:SCENE``: the scan scenes and ``pile-after``, the pile as the
#: synthetic pass left it (:func:`pass_cut`)
LIVE_SCENES = (*SCENES, "pile-after")

def noise_key(motor_usteps: int, frame_index: int) -> int:
    """The renderer's noise seed of a frame at ``motor_usteps`` with scan frame ``frame_index``
    (-1: the laser-off image); >= 0."""
    return ((int(motor_usteps) & 0xFFFFF) << 17) | ((int(frame_index) + 1) & 0x1FFFF)


class LiveScanCamera:
    """A free-running (or triggered) synthetic scan camera; see the module docstring.

    ``renderer``: the scene; ``truth``: the emulator's side channel; ``fps``: frame rate, Hz;
    ``exposure_s``: exposure, s; ``buffer``: frames the "driver" keeps; ``clock``/``sleep``:
    for tests. Times are ``time.monotonic()`` s.
    """

    def __init__(self, renderer: ScanRenderer, truth: MotorTruth, *, fps: float = 30.0,
                 exposure_s: float = 0.004, buffer: int = 3, triggered: bool = False,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, description: str = "") -> None:
        if fps <= 0 or exposure_s <= 0 or exposure_s >= 1 / fps or buffer < 1:
            raise ValueError("need fps > 0, 0 < exposure_s < 1/fps and buffer >= 1")
        self.renderer = renderer
        self.truth = truth
        self.period_s = 1.0 / fps
        self.exposure_s = exposure_s
        self.buffer = buffer
        self.triggered = triggered
        self.clock, self.sleep = clock, sleep
        self.size = renderer.size
        self.settings = CameraSettings(exposure_s * 1e6, 0.0, None)
        self.description = description or f"synthetic scan camera ({renderer.scene.name})"
        self.t_origin = clock()
        self.next_k = 0  # the next exposure not yet read
        self.dropped = 0  # frames the buffer overwrote before they were read
        self._t_last = self.t_origin  # exposure start of the last frame grabbed
        self._motor = 0
        self._laser = False

    def _exposure(self, k: int) -> float:
        return self.t_origin + k * self.period_s

    def grab(self, timeout_s: float = 5.0) -> float:
        """Dequeue the oldest buffered frame (waiting for one); its exposure start, s."""
        if self.triggered:
            return self._grab_triggered(timeout_s)
        now = self.clock()
        newest = int((now - self.exposure_s - self.t_origin) // self.period_s)  # last complete
        oldest = newest - self.buffer + 1
        if self.next_k < oldest:
            self.dropped += oldest - self.next_k
            self.next_k = oldest
        k = self.next_k
        ready = self._exposure(k) + self.exposure_s
        if ready > now:
            self.sleep(ready - now)
        self.next_k = k + 1
        t = self._exposure(k)
        self._t_last = t
        mid = t + 0.5 * self.exposure_s
        self._motor, self._laser = self.truth.position_at(mid), self.truth.laser_at(mid)
        return t

    def _grab_triggered(self, timeout_s: float) -> float:
        t_end = self.clock() + timeout_s
        while True:
            later = self.truth.triggers_after(self._t_last)
            if later:
                t, _, motor, laser = later[0]
                self._t_last, self._motor, self._laser = t, motor, laser
                return t
            if self.clock() >= t_end:
                raise TimeoutError(f"{self.description}: no trigger for {timeout_s:g} s")
            self.sleep(0.002)

    def retrieve(self, frame_index: int) -> np.ndarray:
        """The 8-bit image of the frame grabbed last; ``frame_index`` (the scan's, -1 for the
        laser-off image) keys its noise with the motor position."""
        r = self.renderer
        key = noise_key(self._motor, frame_index)
        ideal = r.ideal(self._motor if self._laser else None, key)
        return r.sensor(ideal, key)

    @property
    def motor_usteps(self) -> int:
        """The true motor position of the frame grabbed last (the truth a test checks)."""
        return self._motor

    def close(self) -> None:
        """Nothing to release."""


def write_truth_files(renderer: ScanRenderer, directory: Path) -> tuple[Path, Path]:
    """The scene's true camera (a camera file) and laser geometry (a laser file) in
    ``directory``: (camera path, laser path), for ``scan --camera/--laser``."""
    import json

    from dozervision.camera.files import save_camera
    from dozervision.outputs import write_text

    directory.mkdir(parents=True, exist_ok=True)
    cam, las = directory / "scan_camera.yaml", directory / "laser.json"
    save_camera(renderer.scene.camera, cam)
    write_text(las, json.dumps(renderer.scene.laser.to_json(), indent=1) + "\n")
    return cam, las


def pass_cut(seed: int = 0, rig=None):
    """The synthetic pass of the whole-rig run (a :class:`~dozervision.synth.pass_scene.
    PassCut`): the blade of the rig's ``[robot] blade_width`` along the tracking scenario
    ``pass``'s line (Y = ``PASS_LINE_Y_MM``), its edge at the small target, ``centre_to_blade``
    ahead of the robot centre, from where the robot starts to 1150 mm, over the scan pile of
    ``seed``; ridges of ``[robot] ridge_width``."""
    from dozervision.config import default_rig
    from dozervision.synth.pass_scene import cut_pass
    from dozervision.synth.scan import make_pile
    from dozervision.synth.tracking import PASS_LINE_Y_MM, PASS_X_MM

    rig = rig or default_rig()
    x_from = PASS_X_MM[0] + rig.targets.centre_to_blade_mm
    return cut_pass(make_pile(seed), y_b_mm=PASS_LINE_Y_MM, x_from_mm=x_from, x_to_mm=1150.0,
                    blade_width_mm=rig.robot.blade_width_mm,
                    ridge_width_mm=rig.robot.ridge_width_mm)


def pile_after_renderer(seed: int = 0, supersample: int = 1) -> ScanRenderer:
    """A renderer of the scan pile after :func:`pass_cut` (camera, laser, look and schedule
    of the ``pile`` scene; scene name ``pile-after``)."""
    from dataclasses import replace

    from dozervision.synth.scan import make_scan_scene

    scene = make_scan_scene("pile", seed=seed, supersample=supersample)
    return ScanRenderer(replace(scene, name="pile-after", field=pass_cut(seed).field))


def open_live_camera(spec: str, *, truth: MotorTruth | None = None, fps: float = 30.0,
                     exposure_s: float = 0.004, triggered: bool = False, supersample: int = 1,
                     wait_s: float = 5.0) -> LiveScanCamera:
    """The camera named ``synth-scan:SCENE[@STATE.json]`` (scene default ``beams``): in-process
    with ``truth``, else following the state file of ``sim-pc1 --motor-state`` (waited for up
    to ``wait_s``). A bad spec or an absent state file is a :class:`UserError`."""
    rest = spec.partition(":")[2]
    scene, _, state = rest.partition("@")
    scene = scene or "beams"
    if scene not in LIVE_SCENES:
        raise UserError(f"{spec}: unknown scan scene {scene!r}; known: {', '.join(LIVE_SCENES)}")
    if truth is None:
        if not state:
            raise UserError(f"{spec}: name the emulator's state file: synth-scan:{scene}@FILE "
                            "(sim-pc1 --motor-state FILE)")
        truth = MotorTruth.follow(Path(state))
        t_end = time.monotonic() + wait_s
        while not truth.known:
            if time.monotonic() > t_end:
                raise UserError(f"{state}: no motor state from sim-pc1 (start it with "
                                f"--motor-state {state})")
            time.sleep(0.05)
    renderer = (pile_after_renderer(supersample=supersample) if scene == "pile-after"
                else scan_renderer(scene, supersample=supersample))
    return LiveScanCamera(renderer, truth, fps=fps, exposure_s=exposure_s, triggered=triggered,
                          description=f"synthetic scan camera {spec}")
