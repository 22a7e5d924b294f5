"""A synthetic bulldozing pass: the pile as a straight pass of the blade leaves it.

The blade (width ``blade_width_mm``, perpendicular to the heading) travels along +X at
Y = ``y_b_mm`` from ``x_from_mm`` to ``x_to_mm`` and cuts the material in its swath down to the
floor. Of what it cuts in each cross-section (area A(x), mm^2) the share ``spill_share`` spills
to the sides, half into a ridge of width ``ridge_width_mm`` beside each blade edge (the windrows
whose height the thesis calls h_r,l and h_r,r, A.35-A.38), with a raised-cosine cross-section
smoothed along X; the rest stays on the blade and leaves the task space over the removal edge.
Both volumes are exact on the grid (the ridges gain ``spill_share`` of what the swath lost), so
a height-map difference of the pre- and post-pass scans has a known answer for each.

Pure functions on the pile's :class:`~dozervision.synth.scan.GridField`; lengths in mm, world
frame of SPEC.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dozervision.synth.scan import GridField

__all__ = ["PassCut", "cut_pass"]

RIDGE_ALBEDO = 0.35  # spilt stones over bare floor: a darker grey than the painted board


@dataclass(frozen=True, eq=False)
class PassCut:
    """The post-pass field and the truth of the pass.

    ``removed_cm3``: the volume cut from the swath; ``added_cm3``: what the ridges gained
    (``spill_share`` of it within float precision); ``swath`` and ``ridges``: (ny, nx) bool
    masks of the nodes of the field's grid that were cut and that were raised.
    """

    field: GridField
    removed_cm3: float
    added_cm3: float
    swath: np.ndarray
    ridges: np.ndarray
    y_b_mm: float
    x_from_mm: float
    x_to_mm: float
    blade_width_mm: float
    ridge_width_mm: float
    spill_share: float

    def params(self) -> dict:
        """JSON description of the pass (for caching keys and truth files)."""
        return {"y_b_mm": self.y_b_mm, "x_from_mm": self.x_from_mm, "x_to_mm": self.x_to_mm,
                "blade_width_mm": self.blade_width_mm, "ridge_width_mm": self.ridge_width_mm,
                "spill_share": self.spill_share, "removed_cm3": self.removed_cm3,
                "added_cm3": self.added_cm3}


def _ridge_profile(s_mm: np.ndarray, width_mm: float) -> np.ndarray:
    """Raised-cosine cross-section of unit area (1/mm) over 0 <= s <= width, 0 elsewhere."""
    inside = (s_mm >= 0) & (s_mm <= width_mm)
    return np.where(inside, (1.0 - np.cos(2.0 * np.pi * s_mm / width_mm)) / width_mm, 0.0)


def _smooth_along_x(a: np.ndarray, cell_mm: float, sigma_mm: float) -> np.ndarray:
    """``a`` (nx,) convolved with a unit-sum Gaussian of ``sigma_mm`` (its sum is kept)."""
    r = max(1, int(round(3 * sigma_mm / cell_mm)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) * cell_mm / sigma_mm) ** 2)
    return np.convolve(a, k / k.sum(), mode="same")


def cut_pass(pre: GridField, *, y_b_mm: float, x_from_mm: float, x_to_mm: float,
             blade_width_mm: float, ridge_width_mm: float, spill_share: float = 0.25,
             spill_sigma_mm: float = 15.0) -> PassCut:
    """The field ``pre`` after one straight pass of the blade (see the module's description).

    Raises ValueError when the ridges would leave the field's grid (its border must stay at
    height 0) or a width is not positive.
    """
    if blade_width_mm <= 0 or ridge_width_mm <= 0 or x_to_mm <= x_from_mm:
        raise ValueError("the blade and ridge widths must be > 0 and x_to_mm > x_from_mm")
    if not 0.0 <= spill_share <= 1.0:
        raise ValueError("spill_share must be within 0..1")
    h = np.asarray(pre.heights, dtype=np.float64)
    ny, nx = h.shape
    c = pre.cell
    xs = pre.x0 + c * np.arange(nx)
    ys = pre.y0 + c * np.arange(ny)
    half = blade_width_mm / 2
    outer = half + ridge_width_mm
    if (y_b_mm - outer <= ys[0] + c or y_b_mm + outer >= ys[-1] - c
            or x_from_mm <= xs[0] or x_to_mm >= xs[-1]):
        raise ValueError("the pass and its ridges must lie inside the field's grid")
    in_x = (xs >= x_from_mm) & (xs <= x_to_mm)
    dy = np.abs(ys - y_b_mm)
    swath = (dy[:, None] <= half) & in_x[None, :]
    cut = np.where(swath, h, 0.0)
    area = cut.sum(axis=0) * c  # A(x), mm^2, per node column
    spill = _smooth_along_x(area, c, spill_sigma_mm) * spill_share / 2  # each side's share, mm^2
    s = dy - half  # distance beyond the blade's edge, mm
    profile = _ridge_profile(s, ridge_width_mm)  # (ny,), 1/mm, both sides
    # normalise on the grid so that sum(profile on one side) * c == 1 exactly
    side_sum = profile[ys > y_b_mm].sum() * c
    gain = profile[:, None] * spill[None, :] / side_sum
    post = h - cut + gain
    albedos = np.asarray(pre.albedos, dtype=np.float32).copy()
    ridges = gain > 0
    albedos[swath] = -1.0  # the cut shows the floor
    albedos[ridges & (albedos < 0)] = RIDGE_ALBEDO
    removed = float(cut.sum() * c * c / 1000.0)
    added = float(gain.sum() * c * c / 1000.0)
    desc = {**pre.description, "pass": {"y_b_mm": y_b_mm, "x_from_mm": x_from_mm,
                                        "x_to_mm": x_to_mm, "blade_width_mm": blade_width_mm,
                                        "ridge_width_mm": ridge_width_mm,
                                        "spill_share": spill_share,
                                        "spill_sigma_mm": spill_sigma_mm}}
    field = replace(pre, heights=post.astype(np.float32), albedos=albedos,
                    name=f"{pre.name}-after", description=desc)
    return PassCut(field=field, removed_cm3=removed, added_cm3=added, swath=swath, ridges=ridges,
                   y_b_mm=y_b_mm, x_from_mm=x_from_mm, x_to_mm=x_to_mm,
                   blade_width_mm=blade_width_mm, ridge_width_mm=ridge_width_mm,
                   spill_share=spill_share)
