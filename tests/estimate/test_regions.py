"""Image regions and their residual history (sunlit.estimate.regions): the consistency pass."""

import numpy as np
from synthetic_view import H, W

from sunlit.estimate.regions import HISTORY_RATE, RegionHistory
from sunlit.estimate.samples import SamplePool, SampleTable
from sunlit.estimate.solver import LightEstimate


def _setup(synthetic):
    pool = SamplePool(synthetic.view, synthetic.view.albedo, None, synthetic.tone, saturation=(0.02, 0.98),
                      difference_deviation=0.1)
    pool.update_sun(synthetic.sun.camera, 2)
    regions = RegionHistory(pool.pixel_index, (H, W))
    return pool, regions


def _check(synthetic, pool, regions, codes, frame):
    idx = pool.candidates
    linear = pool.accept(codes.reshape(-1, 3), idx, 1.0).linear
    table = SampleTable(pool, idx, linear, regions.of_pool[idx])
    fit = LightEstimate(synthetic.pa, synthetic.pd)
    return regions.inconsistent(linear, np.arange(len(idx)), fit, table, frame=frame, deviation=0.06), idx


def test_regions_are_square_blocks_of_the_image(synthetic):
    pool, regions = _setup(synthetic)
    block = max(4, round(min(H, W) / 15))                      # about 15 along the shorter side, >= 4 px
    rows, cols = np.divmod(pool.pixel_index, W)
    same = (rows // block == 10 // block) & (cols // block == 30 // block)
    assert len(np.unique(regions.of_pool[same])) == 1
    assert len(np.unique(regions.of_pool)) == (-(-H // block)) * (-(-W // block))


def test_a_region_a_car_darkens_is_dropped_and_the_rest_kept(synthetic):
    pool, regions = _setup(synthetic)
    codes = synthetic.frame()
    bad, _ = _check(synthetic, pool, regions, codes, 1)
    assert not bad.any()                                      # the fit explains every region
    dark = codes.copy()
    dark[12:24, 40:52] *= 0.75                                # a car's shade over a few regions
    bad, idx = _check(synthetic, pool, regions, dark, 2)
    rows, cols = np.divmod(pool.pixel_index[idx], W)
    inside = (rows >= 14) & (rows < 22) & (cols >= 42) & (cols < 50)
    assert bad[inside].all() and bad.mean() < 0.1


def test_history_takes_a_regions_lasting_error_and_flags_its_change(synthetic):
    pool, regions = _setup(synthetic)
    codes = synthetic.frame()
    _check(synthetic, pool, regions, codes, 1)
    r = int(regions.of_pool[pool.candidates[500]])
    first = regions.residual[r]
    assert abs(first) < 0.02 and regions.frame[r] == 1
    _check(synthetic, pool, regions, codes, 2)
    np.testing.assert_allclose(regions.residual[r], (1 - HISTORY_RATE) * first + HISTORY_RATE * first)
