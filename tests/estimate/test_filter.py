"""The temporal filter on log Pa and log Pd/Pa (sunlit.estimate.filter, SPEC §6.7)."""

import numpy as np
import pytest

from sunlit.estimate import FILTERS, TemporalFilter


def test_temporal_filters_smooth_log_ambient_and_ratio(rng):
    truth_pa, truth_pd = np.array([0.3, 0.3, 0.4]), np.array([3.0, 3.0, 2.5])
    for kind in ("ema", "kalman"):
        f = TemporalFilter(kind, 0.7)
        out = []
        for _ in range(200):
            noise = np.exp(0.1 * rng.normal(size=2))
            out.append(f(truth_pa * noise[0], truth_pd * noise[0] * noise[1]))
        pa = np.array([o[0] for o in out[50:]])
        raw_spread = 0.1
        assert np.std(np.log(pa[:, 0])) < 0.6 * raw_spread
        np.testing.assert_allclose(np.exp(np.mean(np.log(pa), axis=0)), truth_pa, rtol=0.05)
    off = TemporalFilter("off")
    assert off(truth_pa, truth_pd)[0] is truth_pa
    with pytest.raises(ValueError, match="filter"):
        TemporalFilter("median")


def test_ema_is_its_recurrence_in_log_space():
    """Reference by hand: m1 = x1; m2 = s*m1 + (1-s)*x2 on log Pa (and on log Pd/Pa)."""
    f = TemporalFilter("ema", 0.25)
    pa1 = np.array([1.0, 2.0, 4.0])
    pd1 = 10.0 * pa1
    pa2, pd2 = np.array([4.0, 2.0, 1.0]), np.array([40.0, 20.0, 10.0])
    np.testing.assert_allclose(f(pa1, pd1)[0], pa1)
    pa, pd = f(pa2, pd2)
    want_pa = np.exp(0.25 * np.log(pa1) + 0.75 * np.log(pa2))
    np.testing.assert_allclose(pa, want_pa, rtol=1e-12)
    np.testing.assert_allclose(pd / pa, 10.0, rtol=1e-12)          # the ratio was 10 both times


def test_constant_light_passes_through_every_filter():
    for kind in FILTERS:
        f = TemporalFilter(kind, 0.9)
        for _ in range(5):
            pa, pd = f(np.array([0.3, 0.3, 0.4]), np.array([3.0, 3.0, 2.0]))
        np.testing.assert_allclose(pa, [0.3, 0.3, 0.4], rtol=1e-12)
        np.testing.assert_allclose(pd, [3.0, 3.0, 2.0], rtol=1e-12)


def test_no_sun_stays_no_sun():
    f = TemporalFilter("kalman", 0.5)
    f(np.array([0.3, 0.3, 0.4]), np.array([3.0, 3.0, 2.0]))
    _, pd = f(np.array([0.3, 0.3, 0.4]), np.zeros(3))
    np.testing.assert_array_equal(pd, 0.0)


def test_kalman_moves_toward_a_step_and_gets_there():
    f = TemporalFilter("kalman", 0.5)
    f(np.full(3, 1.0), np.full(3, 1.0))
    first, _ = f(np.full(3, 2.0), np.full(3, 2.0))
    assert 1.0 < first[0] < 2.0
    for _ in range(60):
        last, _ = f(np.full(3, 2.0), np.full(3, 2.0))
    np.testing.assert_allclose(last, 2.0, rtol=1e-3)
