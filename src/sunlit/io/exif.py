"""What an image's EXIF says: when it was taken, where, with what lens and for how long.

Pillow reads it; an image with no EXIF (or one Pillow cannot open) says nothing, never raises.
"""

from __future__ import annotations

import math
from datetime import datetime
from pathlib import Path

from PIL import Image

EXIF_IFD, GPS_IFD = 0x8769, 0x8825
EXPOSURE_TIME, DATETIME_ORIGINAL, OFFSET_TIME_ORIGINAL, FOCAL_35MM = 33434, 36867, 36881, 41989


def _exif(path: Path) -> tuple[dict, dict, dict]:
    """(main IFD, Exif IFD, GPS IFD) of an image; empty where it has none."""
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            return dict(exif), dict(exif.get_ifd(EXIF_IFD)), dict(exif.get_ifd(GPS_IFD))
    except Exception:            # no EXIF, or an unreadable image: nothing to learn from it
        return {}, {}, {}


def exif_time(path: Path) -> str | None:
    """``DateTimeOriginal`` of an image as ISO 8601 (with ``OffsetTimeOriginal`` when recorded)."""
    _, ex, _ = _exif(path)
    raw = ex.get(DATETIME_ORIGINAL)
    if not raw:
        return None
    try:
        t = datetime.strptime(str(raw).strip(), "%Y:%m:%d %H:%M:%S")
    except ValueError:
        return None
    offset = str(ex.get(OFFSET_TIME_ORIGINAL) or "").strip()
    return t.isoformat() + (offset if offset[:1] in "+-" else "")


def exif_gps(path: Path) -> tuple[float, float, float | None] | None:
    """(latitude, longitude, altitude) in degrees and metres from an image's EXIF GPS."""
    _, _, gps = _exif(path)
    try:
        lat = sum(float(x) / 60 ** k for k, x in enumerate(gps[2])) * (-1 if gps.get(1) == "S" else 1)
        lon = sum(float(x) / 60 ** k for k, x in enumerate(gps[4])) * (-1 if gps.get(3) == "W" else 1)
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    alt = float(gps[6]) if 6 in gps else None
    return lat, lon, alt


def exif_fov(path: Path, width: int, height: int) -> float | None:
    """The horizontal field of view from EXIF ``FocalLengthIn35mmFilm`` (36 mm across the long side)."""
    _, ex, _ = _exif(path)
    f35 = ex.get(FOCAL_35MM)
    if not f35:
        return None
    across = 36.0 if width >= height else 36.0 * width / height
    return math.degrees(2.0 * math.atan(across / (2.0 * float(f35))))


def exif_exposure(path: Path) -> float | None:
    """``ExposureTime`` of an image in seconds (positive), else None."""
    _, ex, _ = _exif(path)
    try:
        t = float(ex[EXPOSURE_TIME])
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return None
    return t if math.isfinite(t) and t > 0 else None


__all__ = ["exif_time", "exif_gps", "exif_fov", "exif_exposure"]
