import numpy as np

from sunlit.masks import chromaticity, difference_ok, penumbra_ok, saturation_ok


def test_penumbra_band_around_shadow_edges():
    shadow = np.zeros((20, 20), bool)
    shadow[:, 10:] = True
    kappa = penumbra_ok(shadow, 3)
    assert kappa.dtype == bool and kappa.shape == (20, 20)
    # the band between the dilated and the eroded shadow map is unusable, 1 = usable elsewhere
    assert not kappa[10, 7:13].any()
    assert kappa[10, :6].all() and kappa[10, 14:].all()
    assert penumbra_ok(shadow, 0).all()


def test_silhouettes_against_sky_are_no_shadow_edge():
    shadow = np.zeros((10, 10), bool)
    surface = np.ones((10, 10), bool)
    surface[:3] = False                       # sky on top, a lit surface below
    assert penumbra_ok(shadow, 2, surface).all()


def test_saturation_on_code_values():
    codes = np.array([[0.5, 0.5, 0.5], [0.99, 0.5, 0.5], [0.01, 0.3, 0.3]])
    np.testing.assert_array_equal(saturation_ok(codes, (0.02, 0.98)), [True, False, False])


def test_difference_rejects_a_red_car_not_a_darker_grey():
    albedo = np.full((3, 3), 0.4)
    predicted = np.array([[1.0, 1.0, 1.2]] * 3)
    pixels = albedo / np.pi * predicted
    pixels[1] *= 0.5                          # a shadow: same colour, darker -> passes Delta
    pixels[2] = [0.3, 0.04, 0.03]             # a red car
    np.testing.assert_array_equal(difference_ok(pixels, albedo, predicted, 0.1), [True, True, False])
    np.testing.assert_allclose(chromaticity([[1, 1, 2]]), [[0.25, 0.25, 0.5]])


def test_difference_matches_its_definition_on_random_and_degenerate_rows():
    # the inlined fast form against the definition written out with chromaticity()
    rng = np.random.default_rng(3)
    pixels = rng.uniform(0.0, 1.0, (500, 3))
    albedo = rng.uniform(0.05, 0.9, (500, 3))
    predicted = pixels / albedo * rng.uniform(0.85, 1.15, (500, 3))
    pixels[:5] = 0.0                          # black pixels: no chromaticity
    predicted[5:10, 1] = 0.0                  # a channel predicted dark
    pixels[10:12, 2] = np.nan
    q = chromaticity(pixels / albedo)
    q_hat = chromaticity(predicted)
    with np.errstate(divide="ignore", invalid="ignore"):
        dev = np.max(np.abs(q - q_hat) / q_hat, axis=-1)
    expected = np.isfinite(dev) & (dev <= 0.1)
    got = difference_ok(pixels, albedo, predicted, 0.1)
    np.testing.assert_array_equal(got, expected)
    assert 50 < got.sum() < 490 and not got[:12].any()
