"""The synthetic live scan camera (dozervision.synth.live_camera) and the emulator's motor side
channel (dozervision.link.pc1_emulator.MotorTruth, dozervision.link.pc1_model.Motion).

A fake clock drives the camera's driver buffer; the side channel is fed by the real PC1 model.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from dozervision.errors import UserError
from dozervision.link import protocol as p
from dozervision.link.pc1_emulator import MotorTruth
from dozervision.link.pc1_model import Motion, Pc1Model, Pc1Options
from dozervision.synth.live_camera import LiveScanCamera, noise_key, open_live_camera
from dozervision.synth.scan import scan_renderer
from dozervision.tracking.sources import CameraSettings, open_source


@pytest.fixture(scope="module")
def renderer():
    return scan_renderer("beams", supersample=1)


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class Truth:
    """A motor at ``pos`` from ``t_move`` on (``before`` earlier), laser on."""

    def __init__(self, before: int, pos: int, t_move: float) -> None:
        self.before, self.pos, self.t_move = before, pos, t_move

    def position_at(self, t: float) -> int:
        return self.pos if t >= self.t_move else self.before

    def laser_at(self, t: float) -> bool:
        return True


def test_driver_buffer_keeps_the_newest_frames_and_timestamps_exposures(renderer):
    clock = FakeClock()
    cam = LiveScanCamera(renderer, Truth(0, 0, 0.0), fps=10.0, exposure_s=0.01, buffer=3,
                         clock=clock, sleep=clock.sleep)
    t0 = cam.grab()  # the first exposure: waited for
    assert t0 == pytest.approx(100.0) and clock.t == pytest.approx(100.01)
    clock.t += 1.005  # ten frames exposed meanwhile; the buffer kept the newest three
    t = [cam.grab() for _ in range(3)]
    assert t == pytest.approx([100.8, 100.9, 101.0])
    assert cam.dropped == 7
    before = clock.t
    assert cam.grab() == pytest.approx(101.1)  # none buffered: waits for the next exposure
    assert clock.t == pytest.approx(101.11) and clock.t > before


def test_frames_show_the_true_position_at_exposure(renderer):
    clock = FakeClock()
    truth = Truth(10, 40, 100.25)  # the motor reaches 40 at t = 100.25
    cam = LiveScanCamera(renderer, truth, fps=10.0, exposure_s=0.01, clock=clock,
                         sleep=clock.sleep)
    ts = [cam.grab() for _ in range(2)]  # exposures at 100.0 and 100.1: still at 10
    assert cam.motor_usteps == 10
    img_old = cam.retrieve(3)
    while cam.grab() < 100.25:
        pass
    assert cam.motor_usteps == 40
    img_new = cam.retrieve(3)
    key = noise_key(40, 3)
    assert np.array_equal(img_new, renderer.sensor(renderer.ideal(40, key), key))
    assert not np.array_equal(img_old, img_new) and ts[1] > ts[0]


def test_noise_is_keyed_to_position_and_frame_index(renderer):
    clock = FakeClock()
    cam = LiveScanCamera(renderer, Truth(25, 25, 0.0), clock=clock, sleep=clock.sleep)
    cam.grab()
    a = cam.retrieve(7)
    clock.t += 5.0  # much later, another exposure at the same position: the same image
    cam.grab()
    assert np.array_equal(cam.retrieve(7), a)
    assert not np.array_equal(cam.retrieve(8), a)  # another frame index: other noise
    assert len({noise_key(m, i) for m in range(-5, 50) for i in range(-1, 300)}) == 55 * 301


def test_motion_interpolates_and_slips_show_only_in_the_truth():
    m = Motion(1.0, 2.0, 0, 10)
    assert [m.position_at(t) for t in (0.5, 1.0, 1.5, 2.0, 9.0)] == [0, 0, 5, 10, 10]
    model = Pc1Model(Pc1Options(move_time_s=0.1, slip=1.0, slip_usteps=2), 0.0)
    enc = p.Encoder()
    model.receive(enc.encode(p.StepReq(1, 0, 10)), 0.0)
    out = model.tick(0.1)
    done = [x.msg for x in out if hasattr(x, "msg") and isinstance(x.msg, p.StepDone)]
    assert done == [p.StepDone(1, 0, p.StepStatus.OK, 10)]  # PC1 counts the target
    assert model.motor == 8 and model.slips == 1
    assert list(model.motions) == [Motion(0.0, 0.1, 0, 8)]


def test_motor_truth_in_process_and_through_its_file(tmp_path):
    model = Pc1Model(Pc1Options(move_time_s=0.1), 0.0)
    enc = p.Encoder()
    model.receive(enc.encode(p.ScanCtrl(1, p.ScanCommand.LASER_ON)), 0.5)
    model.receive(enc.encode(p.StepReq(1, 0, 20)), 1.0)
    model.tick(1.1)
    path = tmp_path / "motor.json"
    here = MotorTruth(path)
    here.update(model)
    there = MotorTruth.follow(path)
    for truth in (here, there):
        assert truth.known
        assert [truth.position_at(t) for t in (0.9, 1.05, 1.2)] == [0, 10, 20]
        assert [truth.laser_at(t) for t in (0.4, 0.6)] == [False, True]
    assert json.loads(path.read_text())["motions"] == [[1.0, 1.1, 0, 20]]


def test_triggered_mode_renders_each_trigger(renderer):
    model = Pc1Model(Pc1Options(move_time_s=0.01), 0.0)
    enc = p.Encoder()
    start = p.ScanCtrl.hw_trigger_start(3, start_position_usteps=5, frames=3, coarse_frames=1,
                                        coarse_step_usteps=2, fine_step_usteps=1,
                                        frame_period_ms=20, exposure_us=1000)
    model.receive(enc.encode(start), 0.0)
    t = 0.0
    while model.hw is not None and model.hw.next_index < 4:
        t = model.next_event_s()
        model.tick(t)
    truth = MotorTruth()
    truth.update(model)
    cam = LiveScanCamera(renderer, truth, triggered=True, clock=lambda: 10.0)
    cam._t_last = -1.0
    seen = []
    for k in range(4):
        cam.grab()
        seen.append((cam.motor_usteps, cam._laser))
        cam.retrieve(k - 1)
    assert seen == [(5, False), (5, True), (7, True), (8, True)]
    with pytest.raises(TimeoutError):
        cam.grab(timeout_s=0.0)


def test_open_live_camera_specs(tmp_path):
    with pytest.raises(UserError, match="unknown scan scene 'moon'"):
        open_live_camera("synth-scan:moon@x.json")
    with pytest.raises(UserError, match="name the emulator's state file"):
        open_live_camera("synth-scan:beams")
    with pytest.raises(UserError, match="no motor state from sim-pc1"):
        open_live_camera(f"synth-scan:beams@{tmp_path / 'none.json'}", wait_s=0.1)
    with pytest.raises(UserError, match="dozervision scan"):
        open_source("synth-scan:beams@x.json")


def test_camera_settings_record():
    s = CameraSettings(exposure_us=2500.0, gain_db=3.0)
    assert s.to_json() == {"exposure_us": 2500.0, "gain_db": 3.0, "white_balance_k": None}
    with pytest.raises(AttributeError):
        s.gain_db = 1.0  # type: ignore[misc]
