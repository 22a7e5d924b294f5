"""``aux --plot``: the height map with the robot's path and the regions at a few poses (the
thesis's Fig. A.18), and h_a, h_b, h_r (and z_b, z_c) along x_b below it. World frame, mm.

matplotlib is imported when a plot is made, never at import.
"""

from __future__ import annotations

import io

import numpy as np

from dozervision.laser.heightmap import HeightMap
from dozervision.profile.variables import (
    REGION_VARIABLES,
    PoseArrays,
    ProfileArrays,
    RobotGeometry,
    regions,
)

#: poses at which the regions are drawn
DRAWN_POSES = 6
_COLOURS = {"h_a_mm": "tab:orange", "h_b_mm": "tab:red", "h_c_mm": "tab:blue",
            "h_r_l_mm": "tab:green", "h_r_r_mm": "tab:green"}


def drawn_indices(poses: PoseArrays, n: int = DRAWN_POSES) -> list[int]:
    """Up to ``n`` pose indices, evenly spread over the poses that are not lost."""
    found = np.flatnonzero(~poses.lost)
    if found.size == 0:
        return []
    picks = np.unique(np.round(np.linspace(0, found.size - 1, min(n, found.size))).astype(int))
    return [int(found[i]) for i in picks]


def aux_plot_png(hm: HeightMap, poses: PoseArrays, prof: ProfileArrays,
                 geometry: RobotGeometry, form: str = "rotated",
                 post: tuple[np.ndarray, np.ndarray] | None = None) -> bytes:
    """The PNG of the plot: the map (colour = height, mm) with the blade point's and the
    robot centre's paths and the regions at :func:`drawn_indices`, and below it the variables
    against x_b (mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 8.5),
                                      gridspec_kw={"height_ratios": [1.1, 1]})
    x0, x1, y0, y1 = hm.extent
    im = top.imshow(hm.height_mm, origin="lower", extent=(x0, x1, y0, y1), cmap="viridis",
                    interpolation="nearest")
    fig.colorbar(im, ax=top, shrink=0.85, label="height (mm)")
    top.plot(poses.x_b_mm, poses.y_b_mm, color="white", lw=1.0, label="blade point x_b")
    top.plot(poses.x_c_mm, poses.y_c_mm, color="white", lw=0.8, ls="--", label="centre x_c")
    rects = regions(poses, geometry, form)
    for i in drawn_indices(poses):
        for name in REGION_VARIABLES:
            c = rects[name].corners()[i]
            top.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor=_COLOURS[name], lw=1.0)
    top.set_xlim(x0, x1)
    top.set_ylim(y0, y1)
    top.set_xlabel("world X (mm)")
    top.set_ylabel("world Y (mm)")
    top.set_title("height map, the robot's path and the regions (orange h_a, red h_b, "
                  "blue h_c, green h_r)", fontsize=9)
    top.legend(fontsize=7, loc="upper right")
    x = poses.x_b_mm
    order = np.argsort(np.where(np.isfinite(x), x, np.inf), kind="stable")
    series = [("h_a_mm", "h_a", "tab:orange"), ("h_b_mm", "h_b", "tab:red"),
              ("h_r_mm", "h_r", "tab:green")]
    for key, label, colour in series:
        bottom.plot(x[order], prof.values[key][order], color=colour, lw=1.0, label=label)
    if post is not None:
        bottom.plot(x[order], post[0][order], color="k", lw=0.8, ls="--", label="z_b (post)")
        bottom.plot(x[order], post[1][order], color="tab:gray", lw=0.8, ls=":",
                    label="z_c (post)")
    bottom.set_xlabel("x_b (mm)")
    bottom.set_ylabel("height (mm)")
    bottom.grid(alpha=0.3)
    bottom.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
