"""Solar position on top of pvlib's NREL SPA (Reda & Andreas 2004).

Degrees and pandas stop here: downstream code sees ENU unit vectors.

References
----------
Reda, I., Andreas, A. (2004). Solar position algorithm for solar radiation
applications. Solar Energy 76(5), 577-589.
"""

from __future__ import annotations

from datetime import datetime
from typing import Iterable, Sequence
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from .conventions import sun_vector


def parse_time(value: str | datetime, *, timezone: str | None = None,
               what: str = "time") -> datetime:
    """An aware datetime from an ISO 8601 string or a datetime.

    A naive value is localised with the IANA ``timezone``; a naive value with
    no timezone raises ``ValueError`` (never a guess).
    """
    if isinstance(value, datetime):
        t = value
    elif isinstance(value, str):
        try:
            t = datetime.fromisoformat(value.strip().replace("Z", "+00:00"))
        except ValueError as exc:
            raise ValueError(f"{what}: not an ISO 8601 time: {value!r}") from exc
    else:
        raise ValueError(f"{what}: expected an ISO 8601 string, got {value!r}")
    if t.tzinfo is None or t.utcoffset() is None:
        if timezone is None:
            raise ValueError(f"{what}: {value!r} has no UTC offset and no [site] timezone is given")
        t = t.replace(tzinfo=ZoneInfo(timezone))
    return t


def _times_index(times: Iterable[str | datetime] | str | datetime):
    import pandas as pd

    if isinstance(times, (str, datetime)):
        times = [times]
    aware = [parse_time(t) for t in times]
    return pd.DatetimeIndex([pd.Timestamp(t).tz_convert("UTC") for t in aware])


def sun_position(times: Sequence[str | datetime] | str | datetime, latitude: float,
                 longitude: float, elevation_m: float = 0.0, *,
                 pressure_pa: float | None = None, temperature_c: float = 12.0,
                 delta_t_s: float | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Sun azimuth and apparent elevation by NREL SPA.

    Parameters
    ----------
    times : sequence of aware datetimes or ISO 8601 strings with offsets
    latitude, longitude : float
        Degrees north and east.
    elevation_m : float
        Site elevation above sea level, metres.
    pressure_pa : float, optional
        Air pressure in Pa; ``None`` means the standard atmosphere at
        ``elevation_m``.
    temperature_c : float
        Air temperature (refraction), degrees Celsius.
    delta_t_s : float, optional
        TT - UT1 in seconds; ``None`` lets pvlib estimate it from the date.

    Returns
    -------
    azimuth_deg, elevation_deg : (N,) float64
        Degrees clockwise from true north; apparent (refracted) elevation.
    """
    import pvlib

    if not -90.0 <= latitude <= 90.0:
        raise ValueError(f"latitude must be within [-90, 90], got {latitude!r}")
    if not -180.0 <= longitude <= 360.0:
        raise ValueError(f"longitude must be within [-180, 180], got {longitude!r}")
    index = _times_index(times)
    if pressure_pa is None:
        pressure_pa = float(pvlib.atmosphere.alt2pres(elevation_m))
    kwargs = {}
    if delta_t_s is not None:
        kwargs["delta_t"] = float(delta_t_s)
    frame = pvlib.solarposition.get_solarposition(
        index, latitude, longitude, altitude=elevation_m, pressure=pressure_pa,
        method="nrel_numpy", temperature=temperature_c, **kwargs)
    return (frame["azimuth"].to_numpy(dtype=np.float64),
            frame["apparent_elevation"].to_numpy(dtype=np.float64))


def sun_direction(times: Sequence[str | datetime] | str | datetime, latitude: float,
                  longitude: float, elevation_m: float = 0.0, *,
                  pressure_pa: float | None = None, temperature_c: float = 12.0,
                  delta_t_s: float | None = None) -> NDArray[np.float64]:
    """Unit vectors towards the sun, (N, 3) world ENU; arguments as :func:`sun_position`."""
    az, el = sun_position(times, latitude, longitude, elevation_m, pressure_pa=pressure_pa,
                          temperature_c=temperature_c, delta_t_s=delta_t_s)
    return sun_vector(az, el)
