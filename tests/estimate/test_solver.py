"""estimate_light on arrays and the robust solver (sunlit.estimate.solver)."""

import numpy as np
import pytest

from sunlit.conventions import sun_vector
from sunlit.estimate import estimate_light, solve_light
from sunlit.estimate.solver import row_median


def synthetic_samples(rng, m=600, pa=(0.3, 0.35, 0.45), pd=(3.0, 2.9, 2.6), shadow_fraction=0.3):
    """Samples of the thesis model with a known sun and sky (reference values by construction)."""
    sun = sun_vector(200.0, 45.0)
    normals = rng.normal(size=(m, 3))
    normals[:, 2] = np.abs(normals[:, 2]) + 0.5
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    albedo = rng.uniform(0.1, 0.8, (m, 3))
    c = rng.uniform(0.4, 1.0, m)
    s = (rng.random(m) > shadow_fraction).astype(float)
    irr = c[:, None] * np.asarray(pa) + (s * np.maximum(normals @ sun, 0))[:, None] * np.asarray(pd)
    pixels = albedo / np.pi * irr
    return pixels, albedo, c, s, normals, sun


def test_recovers_a_synthetic_sun_and_sky(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng)
    est = estimate_light(pixels, albedo, c, s, n, sun)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-6)
    np.testing.assert_allclose(est.direct, [3.0, 2.9, 2.6], rtol=1e-6)
    assert est.ambient.shape == (3,) and est.direct.dtype == np.float64


def test_per_channel_ambient_weight_and_bounce_terms(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng)
    b_a = rng.uniform(0, 0.2, (len(c), 3))
    b_d = rng.uniform(0, 0.1, (len(c), 3))
    w = np.stack([c * 1.1, c, c * 0.9], axis=1)
    irr = (w + b_a) * [0.3, 0.35, 0.45] + ((s * np.maximum(n @ sun, 0))[:, None] + b_d) * [3.0, 2.9, 2.6]
    pixels = albedo / np.pi * irr
    est = estimate_light(pixels, albedo, w, s, n, sun, ambient_bounce=b_a, direct_bounce=b_d)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-6)
    np.testing.assert_allclose(est.direct, [3.0, 2.9, 2.6], rtol=1e-6)
    # the same pixels read with the thesis model (no bounce) book the bounce as sky
    thesis = estimate_light(pixels, albedo, w, s, n, sun)
    assert np.all(thesis.ambient > est.ambient * 1.05)


def test_shadows_of_passing_cars_are_rejected_as_lit_class_outliers(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng, m=2000)
    lit = np.nonzero(s == 1)[0]
    car_shadow = lit[: len(lit) // 5]                    # a fifth of the sunlit samples lose the sun
    pixels = pixels.copy()
    pixels[car_shadow] = albedo[car_shadow] / np.pi * (c[car_shadow, None] * [0.3, 0.35, 0.45])
    est = estimate_light(pixels, albedo, c, s, n, sun)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=0.02)
    np.testing.assert_allclose(est.direct, [3.0, 2.9, 2.6], rtol=0.02)
    assert np.all(est.outliers >= 0.8 * len(car_shadow))
    plain = estimate_light(pixels, albedo, c, s, n, sun, robust=False)
    assert np.max(np.abs(plain.direct - [3.0, 2.9, 2.6]) / [3.0, 2.9, 2.6]) > 0.05   # what robustness buys


def test_zero_albedo_channel_is_skipped_never_divided_by(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng)
    albedo = albedo.copy()
    albedo[:300, 2] = 0.0
    pixels = pixels.copy()
    pixels[:300, 2] = 0.0
    with np.errstate(all="raise"):
        est = estimate_light(pixels, albedo, c, s, n, sun)
    assert est.used[2] == len(c) - 300 and est.used[0] == len(c)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-6)


def test_non_negative(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng, pd=(0.0, 0.0, 0.0))
    pixels = pixels * (1 + 0.02 * rng.normal(size=pixels.shape))
    est = estimate_light(pixels, albedo, c, s, n, sun)
    assert np.all(est.direct >= 0) and np.all(est.ambient > 0)


def test_sun_below_horizon_gives_no_direct(rng):
    pixels, albedo, c, s, n, _ = synthetic_samples(rng, pd=(0.0, 0.0, 0.0))
    est = estimate_light(pixels, albedo, c, np.zeros(len(c)), n, sun_vector(200.0, -5.0))
    np.testing.assert_array_equal(est.direct, 0.0)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-6)


def test_bad_input():
    good = np.ones((4, 3))
    with pytest.raises(ValueError, match="pixels: expected shape"):
        estimate_light(np.ones((4, 2)), good, np.ones(4), np.ones(4), good, [0, 0, 1.0])
    with pytest.raises(ValueError, match="ambient_weight"):
        estimate_light(good, good, np.ones(5), np.ones(4), good, [0, 0, 1.0])
    with pytest.raises(ValueError, match="unit vector"):
        estimate_light(good, good, np.ones(4), np.ones(4), good, [0, 0, 2.0])
    with pytest.raises(ValueError, match="mode"):
        solve_light(good, good, good, good, mode="guess")
    with pytest.raises(ValueError, match="ratio"):
        solve_light(good, good, good, good, mode="ratio_direct")


def test_ratio_modes_carry_the_missing_light(rng):
    pixels, albedo, c, s, n, sun = synthetic_samples(rng, shadow_fraction=1.0)   # all in shadow
    A = np.repeat(c[:, None], 3, 1)
    D = np.zeros_like(A)
    ratio = np.array([10.0, 8.0, 6.0])
    est = solve_light(pixels, albedo, A, D, mode="ratio_direct", ratio=ratio)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-6)
    np.testing.assert_allclose(est.direct, ratio * est.ambient)


def testrow_median_is_numpy_median_and_the_masked_lower_middle(rng):
    for m in (1, 2, 7, 8, 1001):
        v = rng.normal(size=(3, m))
        np.testing.assert_array_equal(row_median(v), np.median(v, axis=1))
    v = rng.normal(size=(3, 9))
    v[1, 4] = np.nan
    np.testing.assert_array_equal(np.isnan(row_median(v)), [False, True, False])
    v[1, 4] = 0.5
    valid = rng.random((3, 9)) > 0.4
    valid[2] = False
    got = row_median(v, valid)
    for c in range(2):
        s = np.sort(v[c][valid[c]])
        assert got[c] == s[(len(s) - 1) // 2]
    assert got[2] == 0.0


def test_two_unknowns_with_one_sample_class_missing_fall_on_an_axis(rng):
    """All samples in shadow (no direct coefficient): the non-negative solution has Pd = 0, Pa
    from the shadowed samples alone (a singular system, solved on its axis)."""
    pixels, albedo, c, s, n, sun = synthetic_samples(rng, shadow_fraction=1.0)
    a = np.repeat(c[:, None], 3, 1)
    est = solve_light(pixels, albedo, a, np.zeros_like(a), mode="both", robust=False)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-9)
    np.testing.assert_array_equal(est.direct, 0.0)


def test_solver_modes_are_checked():
    x = np.ones((4, 3))
    with pytest.raises(ValueError, match="mode"):
        solve_light(x, x, x, x, mode="sun_only")
    with pytest.raises(ValueError, match="ratio"):
        solve_light(x, x, x, x, mode="ratio_ambient")


def test_a_start_is_rescaled_to_the_frames_exposure(rng):
    """A prior from the last frame at half this frame's exposure: the robust fit still lands on
    this frame's light (the start is rescaled by the median ratio, then refined)."""
    pixels, albedo, c, s, n, sun = synthetic_samples(rng)
    a = np.repeat(c[:, None], 3, 1)
    d = np.repeat((s * np.maximum(n @ sun, 0))[:, None], 3, 1)
    prior = (np.array([0.15, 0.175, 0.225]), np.array([1.5, 1.45, 1.3]))
    est = solve_light(pixels, albedo, a, d, start=prior)
    np.testing.assert_allclose(est.ambient, [0.3, 0.35, 0.45], rtol=1e-4)
    np.testing.assert_allclose(est.direct, [3.0, 2.9, 2.6], rtol=1e-4)
