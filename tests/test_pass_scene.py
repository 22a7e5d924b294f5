"""The synthetic pass: what the blade cuts and where it goes, against sums on the grid."""

from __future__ import annotations

import numpy as np
import pytest

from dozervision.synth.pass_scene import cut_pass
from dozervision.synth.scan import make_pile


@pytest.fixture(scope="module")
def pile():
    return make_pile(0)


def _grid_ys(field):
    return field.y0 + field.cell * np.arange(field.heights.shape[0])


def test_the_swath_is_cut_to_the_floor_and_the_ridges_gain_the_spilt_share(pile) -> None:
    cut = cut_pass(pile, y_b_mm=-250, x_from_mm=50, x_to_mm=1000, blade_width_mm=200,
                   ridge_width_mm=50, spill_share=0.25)
    post = cut.field.heights.astype(np.float64)
    pre = pile.heights.astype(np.float64)
    assert np.all(post[cut.swath] == 0.0)
    assert cut.removed_cm3 > 1000  # the pile is 20 mm high over most of the swath
    c2 = pile.cell**2 / 1000.0
    assert cut.removed_cm3 == pytest.approx(pre[cut.swath].sum() * c2, rel=1e-9)
    assert cut.added_cm3 == pytest.approx(0.25 * cut.removed_cm3, rel=1e-6)
    # the whole change of volume is the part that left with the blade
    assert (post.sum() - pre.sum()) * c2 == pytest.approx(-0.75 * cut.removed_cm3, rel=1e-4)
    # the ridges lie only within ridge_width of the blade's edges, on both sides
    ys = _grid_ys(pile)
    rows = np.flatnonzero(cut.ridges.any(axis=1))
    d = np.abs(ys[rows] + 250.0) - 100.0
    assert d.min() >= 0.0 and d.max() <= 50.0
    assert (ys[rows] > -250).any() and (ys[rows] < -250).any()
    untouched = ~(cut.swath | cut.ridges)
    assert np.array_equal(post[untouched], pre[untouched])


def test_all_spilt_material_is_kept_with_a_share_of_one(pile) -> None:
    cut = cut_pass(pile, y_b_mm=-250, x_from_mm=50, x_to_mm=1000, blade_width_mm=200,
                   ridge_width_mm=50, spill_share=1.0)
    assert cut.added_cm3 == pytest.approx(cut.removed_cm3, rel=1e-6)


@pytest.mark.parametrize("kw", [dict(blade_width_mm=0), dict(ridge_width_mm=-1),
                                dict(x_to_mm=10), dict(y_b_mm=-480), dict(spill_share=1.5)])
def test_a_pass_that_cannot_be_cut_is_refused(pile, kw) -> None:
    args = dict(y_b_mm=-250, x_from_mm=50, x_to_mm=1000, blade_width_mm=200, ridge_width_mm=50)
    with pytest.raises(ValueError):
        cut_pass(pile, **{**args, **kw})
