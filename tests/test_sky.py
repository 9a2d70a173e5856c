import numpy as np

from sunlit.conventions import sun_vector
from sunlit.sky import bin_solid_angles, fit_sky, uniform_distribution
from sunlit.transfer import sky_bin_directions, upper_bins


def test_bin_solid_angles_cover_the_sphere():
    np.testing.assert_allclose(bin_solid_angles().sum(), 4 * np.pi)


def test_distributions_are_normalised_to_open_ground():
    up = upper_bins()
    weight = sky_bin_directions()[up, 2] * bin_solid_angles()[up]
    np.testing.assert_allclose(weight @ uniform_distribution(), 1.0)
    d = sky_bin_directions()
    sun = sun_vector(210.0, 40.0)
    gamma = np.arccos(np.clip(d @ sun, -1, 1))
    clear = (1 - np.exp(-0.32 / np.maximum(d[:, 2], 0.01))) * (1 + 10 * (np.exp(-3 * gamma) - np.exp(-3 * np.pi / 2))
                                                                + 0.45 * np.cos(gamma) ** 2)
    bins = np.repeat(clear[:, None], 3, 1) * [0.5, 0.7, 1.0]
    model = fit_sky(bins, up.copy(), sun)
    dist = model.distribution(sun)
    np.testing.assert_allclose(weight @ dist, 1.0)


def test_the_fitted_glow_follows_the_sun():
    # a CIE clear sky at one sun position, fitted, then moved: the brightest bin follows the sun
    d = sky_bin_directions()
    up = upper_bins()
    sun0, sun1 = sun_vector(180.0, 45.0), sun_vector(250.0, 30.0)

    def cie(sun):
        gamma = np.arccos(np.clip(d @ sun, -1, 1))
        return (1 - np.exp(-0.32 / np.maximum(d[:, 2], 0.01))) * (
            1 + 10 * (np.exp(-3 * gamma) - np.exp(-3 * np.pi / 2)) + 0.45 * np.cos(gamma) ** 2)

    model = fit_sky(np.repeat(cie(sun0)[:, None], 3, 1), up.copy(), sun0)
    assert np.all(model.residual < 0.05)
    moved = model.distribution(sun1)[:, 1]
    brightest = d[up][np.argmax(moved)]
    assert brightest @ sun1 > np.cos(np.radians(8))
    # and the shape matches the true sky at the new position within a few percent
    truth = cie(sun1)[up]
    truth = truth / (d[up, 2] * bin_solid_angles()[up] @ truth)
    far = d[up] @ sun1 < np.cos(np.radians(10))
    assert np.median(np.abs(moved[far] / truth[far] - 1)) < 0.05
