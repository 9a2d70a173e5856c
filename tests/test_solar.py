from datetime import datetime, timezone

import numpy as np
import pytest

from sunlit.solar import parse_time, sun_direction, sun_position


def test_nrel_spa_reference_case():
    # Reda & Andreas (2004), table A4.1: 2003-10-17 12:30:30 UTC-7, 39.742476 N 105.1786 W,
    # 1830.14 m, 820 mbar, 11 degC, delta T 67 s -> zenith 50.11162 deg, azimuth 194.34024 deg
    az, el = sun_position(["2003-10-17T12:30:30-07:00"], 39.742476, -105.1786, 1830.14,
                          pressure_pa=82000.0, temperature_c=11.0, delta_t_s=67.0)
    assert 90.0 - el[0] == pytest.approx(50.11162, abs=1e-4)
    assert az[0] == pytest.approx(194.34024, abs=1e-4)


def test_shapes_types_and_unit_vectors():
    times = ["2005-05-27T12:00:00+02:00", datetime(2005, 5, 27, 10, 0, tzinfo=timezone.utc)]
    az, el = sun_position(times, 57.0, 10.0)
    assert az.shape == el.shape == (2,) and az.dtype == np.float64
    d = sun_direction(times, 57.0, 10.0)
    assert d.shape == (2, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    # the same instant in two notations gives the same sun
    np.testing.assert_allclose(d[0], d[1], atol=1e-12)


def test_noon_sun_is_south_in_the_northern_hemisphere():
    az, el = sun_position(["2005-06-21T13:20:00+02:00"], 57.0, 10.0)
    assert 170 < az[0] < 190
    assert el[0] == pytest.approx(90 - 57 + 23.44, abs=0.7)


def test_default_pressure_follows_elevation():
    t = ["2005-05-27T19:30:00+02:00"]  # low sun: refraction depends on pressure
    _, el_sea = sun_position(t, 57.0, 10.0, 0.0)
    _, el_high = sun_position(t, 57.0, 10.0, 3000.0)
    assert el_sea[0] != el_high[0]
    _, el_given = sun_position(t, 57.0, 10.0, 3000.0, pressure_pa=101325.0)
    assert el_given[0] == pytest.approx(el_sea[0], abs=1e-3)


def test_naive_time_is_an_error_never_a_guess():
    with pytest.raises(ValueError, match="no UTC offset"):
        sun_position(["2005-05-27T12:00:00"], 57.0, 10.0)
    assert parse_time("2005-05-27T12:00:00", timezone="Europe/Copenhagen").utcoffset().total_seconds() == 7200


def test_bad_latitude():
    with pytest.raises(ValueError, match="latitude"):
        sun_position(["2005-05-27T12:00:00+02:00"], 91.0, 10.0)
