"""The scan renderer's ray march ends on a surface a hair above the floor.

The whole-rig pass spills material into raised-cosine ridges whose tails fall to a few um
above the floor. A ray going down stops at the max raster's bound; when that bound is a hair
above the floor, its step to the bound could fall below the resolution of the ray parameter,
and the march never moved again. The march runs in a subprocess with a time limit, so a
regression fails here instead of hanging the suite."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = r"""
import json
import cv2
import numpy as np
from dozervision.synth.pass_scene import cut_pass
from dozervision.synth.scan import _Accel, _march, make_pile, make_scan_scene

cut = cut_pass(make_pile(0), y_b_mm=-250.0, x_from_mm=277.0, x_to_mm=1150.0,
               blade_width_mm=200.0, ridge_width_mm=50.0)
field = cut.field
h = field.heights
tails = cut.ridges & (h > 0) & (h < 0.05)
# the floor right beside the tails: its max raster's bound is a few nm up, above h = 0
near = cv2.dilate(tails.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
jj, ii = np.nonzero(tails | (near & (h == 0)))
pick = np.linspace(0, len(ii) - 1, 4000).astype(int)
x = field.x0 + ii[pick] * field.cell
y = field.y0 + jj[pick] * field.cell
z = field.height(x, y)
cam = make_scan_scene("pile", seed=0).camera
o = cam.centre_world_mm.astype(float)
p = np.stack([x, y, z], axis=1)
d = p - o
t_true = np.linalg.norm(d, axis=1)
d /= t_true[:, None]
hit, lo, hi = _march(field, _Accel(field), o, d, np.zeros(len(d)), t_true + 50.0)
on_floor = int((h[jj[pick], ii[pick]] == 0).sum())
print(json.dumps({"n": len(d), "tails": int(tails.sum()), "floor": on_floor, "hit": int(hit.sum()),
                  "min_height": float(z.min()),
                  "lo_ok": bool(np.all(lo <= t_true + 1e-6)),
                  "hi_err": float(np.max(hi - t_true))}))
"""


def test_march_ends_over_ridge_tails_a_hair_above_the_floor():
    try:
        p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                           timeout=120)
    except subprocess.TimeoutExpired:
        pytest.fail("the ray march did not end within 120 s over the ridge tails")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["tails"] > 1000 and r["min_height"] < 0.01  # the case: tails a hair up
    assert r["floor"] > 100  # and the bare floor beside them
    assert r["hit"] == r["n"]  # every ray meets the surface it was aimed at ...
    assert r["lo_ok"] and r["hi_err"] < 0.5  # ... and its bracket holds that point
