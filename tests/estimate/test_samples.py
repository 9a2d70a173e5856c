"""The sample pool (sunlit.estimate.samples): which pixels can be samples, kappa and the lit
class per sun, reading and accepting a frame's patches."""

import numpy as np
import pytest
from synthetic_view import SHADOW_COLS, H, W

from sunlit.estimate.samples import (
    Accepted,
    SampleMarks,
    SamplePool,
    SampleTable,
    patch_albedo,
    predict,
)

SATURATION = (0.02, 0.98)


def _pool(synthetic, **kw):
    pool = SamplePool(synthetic.view, synthetic.view.albedo, kw.pop("mask", None), synthetic.tone,
                      saturation=SATURATION, difference_deviation=0.1)
    pool.update_sun(synthetic.sun.camera, kw.pop("penumbra_px", 2))
    return pool


def test_a_sample_is_a_whole_patch_on_one_flat_diffuse_surface(synthetic):
    view = synthetic.view
    normal = view.normal.copy()
    normal[10:, 40:] = [1.0, 0.0, 0.0]                 # a wall: patches across its edge are not flat
    mask = np.ones((H, W), bool)
    mask[30, 10] = False                               # one pixel outside psi spoils its 3x3 neighbourhood
    mean, usable = patch_albedo(view.albedo, normal, mask)
    assert not usable[0].any() and not usable[:, -1].any()          # the border has no whole patch
    assert not usable[11, 39] and not usable[11, 40] and not usable[9, 45]   # patches across the edge
    assert usable[11, 41] and usable[20, 20] and usable[20, 50]              # on the ground, on the wall
    assert not usable[29:32, 9:12].any() and usable[33, 10]
    np.testing.assert_allclose(mean[20, 20], view.albedo[19:22, 19:22].reshape(9, 3).mean(axis=0), rtol=1e-6)


def test_kappa_takes_out_the_penumbra_and_lit_follows_the_sun(synthetic):
    pool = _pool(synthetic, penumbra_px=2)
    rows, cols = np.divmod(pool.pixel_index, W)
    assert len(pool) == (H - 2) * (W - 2)
    np.testing.assert_array_equal(pool.lit, cols >= SHADOW_COLS)
    near_edge = np.abs(cols - (SHADOW_COLS - 0.5)) < 2.5       # within 2 px of the shadow edge
    np.testing.assert_array_equal(pool.kappa, ~near_edge)
    assert set(pool.candidates) == set(np.flatnonzero(~near_edge))


def test_accept_reads_patch_means_and_rejects_saturated_codes(synthetic):
    pool = _pool(synthetic)
    codes = synthetic.frame()
    idx = pool.candidates[:50]
    got = pool.accept(codes.reshape(-1, 3), idx, 1.0)
    assert isinstance(got, Accepted) and got.ok.all() and got.linear.shape == (50, 3)
    r, c = np.divmod(pool.pixel_index[idx[7]], W)
    want = synthetic.tone.decode(codes[r - 1:r + 2, c - 1:c + 2]).reshape(9, 3).mean(axis=0)
    np.testing.assert_allclose(got.linear[7], want, rtol=1e-6)
    # the table path (8-bit codes) and the decode path (codes off the 8-bit grid) agree
    off_grid = pool.accept(codes.reshape(-1, 3) + 1e-5, idx, 1.0)
    np.testing.assert_allclose(off_grid.linear, got.linear, rtol=1e-3)
    # a saturated pixel in a patch rejects the sample; an exposure scale divides the light
    codes[r, c] = 1.0
    again = pool.accept(codes.reshape(-1, 3), idx, 2.0)
    assert not again.ok[7] and np.isnan(again.linear[7]).all() and again.counts["rejected_saturation"] >= 1
    rr, cc = np.divmod(pool.pixel_index[idx], W)
    clear = (np.abs(rr - r) > 1) | (np.abs(cc - c) > 1)             # patches without the saturated pixel
    assert clear.sum() > 30 and again.ok[clear].all()
    np.testing.assert_allclose(again.linear[clear], got.linear[clear] / 2.0)


def test_accept_with_a_reference_applies_delta(synthetic):
    pool = _pool(synthetic)
    codes = synthetic.frame()
    idx = pool.candidates
    right = pool.accept(codes.reshape(-1, 3), idx, 1.0, reference=(synthetic.pa, synthetic.pd))
    assert right.counts["rejected_difference"] == 0
    wrong = pool.accept(codes.reshape(-1, 3), idx, 1.0, reference=(synthetic.pa, synthetic.pd * [1.0, 1.0, 3.0]))
    lit = pool.lit[idx]
    assert wrong.counts["rejected_difference"] >= 0.9 * lit.sum()     # a blue sun explains no lit colour
    assert wrong.ok[~lit].all()                                        # the shadow does not see the sun


def test_accept_drawn_stops_once_it_has_enough(synthetic, rng):
    pool = _pool(synthetic)
    codes = synthetic.frame().reshape(-1, 3)
    idx = pool.draw(rng, 1000)
    got = pool.accept_drawn(codes, idx, 1.0, want=200)
    assert 200 <= len(got.ok) < 1000 and got.ok.sum() >= 200
    full = pool.accept(codes, idx[:len(got.ok)], 1.0)
    np.testing.assert_array_equal(got.ok, full.ok)
    assert pool.draw(rng, 0).shape == (0,)


def test_the_table_predicts_the_frame_it_was_made_from(synthetic):
    pool = _pool(synthetic)
    idx = pool.candidates[::7]
    linear = pool.accept(synthetic.frame().reshape(-1, 3), idx, 1.0).linear
    table = SampleTable(pool, idx, linear, np.zeros(len(idx), np.uint16))
    sel = np.arange(len(idx))
    pred = table.predict(sel, synthetic.pa, synthetic.pd)
    np.testing.assert_allclose(pred, linear, rtol=0.03)                  # 8-bit rounding of the codes
    np.testing.assert_allclose(pred, predict(*pool.rows(idx), synthetic.pa, synthetic.pd))
    y, valid, coef, bounce, design = table.solver_inputs(sel)
    assert y.shape == valid.shape == (3, len(idx)) and coef.shape == (2, 3, len(idx)) and bounce is None
    assert table.difference(sel, synthetic.pa, synthetic.pd).all()


def test_marks_report_only_the_examined_candidates():
    marks = SampleMarks(np.array([4, 5, 6, 7]))
    marks.rejected(np.array([0]))
    marks.used(np.array([2, 3]), np.array([True, False]))
    got = marks.result(np.array([10, 11, 12, 13, 14, 15, 16, 17]))
    np.testing.assert_array_equal(got.pixels, [14, 16, 17])
    np.testing.assert_array_equal(got.kind, [0, 1, 2])


@pytest.mark.parametrize("penumbra_px", [0, 3])
def test_penumbra_width_zero_keeps_everything(synthetic, penumbra_px):
    pool = _pool(synthetic, penumbra_px=penumbra_px)
    assert pool.kappa.all() == (penumbra_px == 0)


def test_draw_gives_a_small_class_half_the_draw_and_a_large_one_its_share(synthetic, rng):
    """Pa's error goes with the shadow class's count: a view that is 2 % shadow (the plaza's) would
    give it ~40 of 2000 uniform draws; stratified, it gets half where it has the pixels."""
    pool = _pool(synthetic, penumbra_px=2)
    n = 4000
    lit = pool.lit[pool.draw(rng, n)]
    share = np.mean(pool.lit[pool.candidates])               # the view's own share (a third is shadow)
    assert abs(lit.mean() - share) < 0.03                    # both classes large: drawn as the view is
    small = pool.candidates[~pool.lit[pool.candidates]][:60]  # a shadow class of 60 candidates, 3 %
    pool.candidates = np.concatenate([pool.candidates[pool.lit[pool.candidates]], small])
    pool._classes = (pool.candidates[pool.lit[pool.candidates]], small)
    assert round(400 * 60 / len(pool.candidates)) < 15        # its share of a 400 draw
    idx = pool.draw(rng, 400)
    assert np.count_nonzero(~pool.lit[idx]) == 60            # as many draws as it has pixels (under n/2)
    idx = pool.draw(rng, 100)
    assert np.count_nonzero(~pool.lit[idx]) == 50            # half the draw
    assert set(idx[~pool.lit[idx]]) <= set(small)
    assert not np.all(np.diff(np.flatnonzero(~pool.lit[idx])) == 1)   # in random order, not a block
    pool.update_sun(synthetic.sun.camera, 2)
    pool._classes = (pool._classes[0], pool._classes[0][:0])  # no shadow at all: every draw is lit
    pool.candidates = pool._classes[0]
    assert pool.lit[pool.draw(rng, 500)].all()
