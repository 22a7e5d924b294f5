"""The extractor on synthetic scans rendered as real cameras see them (:class:`RealLook`):
a colour camera with a red laser, saturated cores wider than the beam with blooming, a
specular reflection brighter than the stripe, bright clutter. Accuracy against the
renderer's truth on its clean lines (``python tests/test_stripe_synth_real.py`` prints the
table of docs/laser.md)."""

from __future__ import annotations

import numpy as np
import pytest

from dozervision.laser.stripe import extract_stripe
from dozervision.synth.scan import RealLook

LOOKS: dict[str, RealLook] = {
    "colour, red laser": RealLook(colour=True),
    "saturated core, blooming": RealLook(laser_gain=8.0, bloom_px=2.0),
    "colour, white core in red halo": RealLook(colour=True, laser_gain=8.0, bloom_px=2.0),
    "reflection 1.6x brighter": RealLook(specular=1.6),
    "clutter": RealLook(clutter=0.5),
    "all of them": RealLook(colour=True, laser_gain=8.0, bloom_px=2.0, specular=1.6,
                            clutter=0.5),
}


def _renderer(scene: str):
    from dozervision.synth.scan import scan_renderer

    return scan_renderer(scene)


def measure(scene: str, look: RealLook, laser_off: bool = True, step: int = 40
            ) -> tuple[float, float, float, float]:
    """(found, outliers > 1 px, bias px, RMS px of the rest) on the truth's clean lines of
    every ``step``-th frame of the schedule."""
    r = _renderer(scene)
    ms = list(r.scene.microsteps[::step])
    truth = r.truth(ms)
    off = r.laser_off_like(look) if laser_off else None
    errs, n = [], 0
    for k, m in enumerate(ms):
        s = extract_stripe(r.frame_like(m, k, look), off, orientation=truth.orientation)
        keep = truth.clean[k]
        e = s.position_px[keep] - truth.pos_px[k][keep]
        n += int(keep.sum())
        errs.append(e[np.isfinite(e)])
    e = np.concatenate(errs)
    big = np.abs(e) > 1.0
    rest = e[~big]
    return e.size / n, float(big.mean()), float(rest.mean()), float(np.sqrt(np.mean(rest**2)))


@pytest.mark.slow
def test_plain_look_is_the_default_render():
    r = _renderer("floor")
    m = r.scene.microsteps[100]
    assert np.array_equal(r.frame_like(m, 3), r.frame(m, 3))
    assert np.array_equal(r.laser_off_like(), r.laser_off())
    colour = r.frame_like(m, 3, LOOKS["colour, red laser"])
    truth = r.truth([m])
    v = np.flatnonzero(np.isfinite(truth.pos_px[0]))[::50]
    u = np.round(truth.pos_px[0][v]).astype(int)
    assert colour.shape == (*r.frame(m).shape, 3)
    # the laser is red: on the stripe red is far above green and blue
    bgr = colour[v, u].astype(int)
    assert np.all(bgr[:, 2] > bgr[:, 1] + 40) and np.all(bgr[:, 1] >= bgr[:, 0] - 5)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["floor", "beams"])
@pytest.mark.parametrize("name", [n for n in LOOKS if n != "all of them"])
def test_accuracy_with_laser_off(scene, name):
    found, big, bias, rms = measure(scene, LOOKS[name])
    assert found >= 0.995 and big <= (0.02 if "reflection" in name else 0.002), (found, big)
    assert abs(bias) < 0.02 and rms <= 0.1, (bias, rms)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["floor", "beams"])
def test_accuracy_without_laser_off(scene):
    """Without a laser-off frame only the clutter hurts: bright spots as bright as the
    stripe, on every line, are taken on a few lines (the old line-by-line rule: 11 % of the
    clean floor lines more than 1 px off)."""
    for name in ("colour, red laser", "colour, white core in red halo"):
        found, big, bias, rms = measure(scene, LOOKS[name], laser_off=False)
        assert found >= 0.995 and big <= 0.002 and abs(bias) < 0.02 and rms <= 0.1, name
    found, big, bias, rms = measure(scene, LOOKS["clutter"], laser_off=False)
    assert found >= 0.95 and big <= 0.05 and rms <= 0.15, (found, big, rms)


@pytest.mark.slow
def test_everything_at_once_with_laser_off():
    found, big, bias, rms = measure("beams", LOOKS["all of them"])
    assert found >= 0.995 and big <= 0.04 and abs(bias) < 0.02 and rms <= 0.1


def table() -> str:
    """found % / outliers % / RMS px per look, scene and background."""
    lines = [f"{'look':32s}{'scene':7s}{'laser-off':>10s}{'found':>8s}{'>1 px':>8s}"
             f"{'RMS px':>8s}"]
    for name, look in LOOKS.items():
        for scene in ("floor", "beams"):
            for off in (True, False):
                found, big, _bias, rms = measure(scene, look, laser_off=off)
                lines.append(f"{name:32s}{scene:7s}{'yes' if off else 'no':>10s}"
                             f"{100 * found:8.1f}{100 * big:8.2f}{rms:8.3f}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table())
