"""``[envmap] heading_deg = "auto"`` (SPEC §12): the panorama's heading found from the capture itself.

1. **A start from the sky.** The luminance-weighted direction of the
   brightest 0.5 % of the sky (the sun's disc when the panorama shows it, else
   the glow around the sun) is compared with the solar model's sun at
   ``captured_at``: the heading that puts one on the other.
2. **Shadows against the model.** Around that start (or all round, when the
   panorama shows too little sky), each candidate heading casts the panorama's
   view and its sun visibility, and is scored by how much brighter the pixels
   it predicts lit are than those it predicts shadowed, *within* small
   panorama tiles on one plane (so that albedo differences between surfaces
   do not count). A wrong heading mixes the classes inside tiles; the right
   one separates them. A coarse scan, then a fine one around its peak.

The uncertainty is half the span of headings whose score is within 1 % of the
peak's lead over the scan's median (at least a tenth of a degree).

When the panorama's skyline fixes its heading (:mod:`.panorama_check`), the
scan starts from there instead of from the sky, and where the shadows give no
contrast (an overcast capture, a sun hidden from every surface) the skyline's
heading is the answer; with neither, the heading is not found.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..conventions import equirect_directions, vector_to_azimuth_elevation
from ..geometry import RayCaster, sun_visibility
from ..scene import Envmap
from ..tolerances import tol
from .views import view_hits

BRIGHTEST_SKY = 0.995       # the sky's brightest 0.5 % point at the sun
MIN_SKY_FRACTION = 0.02     # a panorama with less sky than this starts from an all-round scan
COARSE_SPAN_DEG = 20.0      # the coarse scan covers the start +- this (all round without a start)
COARSE_STEP_DEG = 1.0
FINE_STEP_DEG = 0.1
TILE_ROWS = 16              # tiles of H/16 pixels, as the sun measurement's regions
MIN_CLASS_PIXELS = 4        # a tile counts when it holds this many predicted-lit and -shadowed pixels
PEAK_SHARE = 0.01           # the uncertainty: headings within 1 % of the peak's lead over the median
MIN_CONTRAST = 0.1          # a shadow scan whose peak steps less than this (log luminance) found nothing
SKYLINE_SPAN_DEG = 4.0      # the scan round the skyline's heading


class HeadingNotFound(ValueError):
    """Nothing in the panorama can fix its heading (no sunlit and shadowed surface in the same tile)."""


@dataclass
class Heading:
    """The panorama's heading and how it was found.

    Attributes
    ----------
    heading_deg : float
        Azimuth of the centre column, degrees clockwise from north (SPEC §3).
    uncertainty_deg : float
    start_deg : float or None
        The sky's start (None when the panorama shows too little sky).
    contrast : float
        The peak's score: the median log-luminance step from shadowed to lit inside tiles.
    found_by : str
        ``"shadows"`` (the scan) or ``"skyline"`` (the shadows gave no contrast).
    """

    heading_deg: float
    uncertainty_deg: float
    start_deg: float | None
    contrast: float
    found_by: str = "shadows"

    def record(self) -> dict[str, Any]:
        return {"heading_deg": self.heading_deg, "heading_uncertainty_deg": self.uncertainty_deg,
                "start_deg": self.start_deg, "contrast": self.contrast, "found_by": self.found_by}


def sky_start(envmap: Envmap, caster: RayCaster, sun_dir: NDArray) -> float | None:
    """The heading that puts the sky's brightest direction on the sun (None: too little sky)."""
    h = envmap.height
    dirs = equirect_directions(h, 0.0)
    sky = ~view_hits(caster, envmap.position, dirs).surface
    if sky.mean() < MIN_SKY_FRACTION:
        return None
    lum = envmap.radiance[sky] @ np.array([0.2126, 0.7152, 0.0722])
    top = lum >= np.quantile(lum, BRIGHTEST_SKY)
    centre = (dirs[sky][top] * lum[top, None]).sum(axis=0)
    az_seen, _ = vector_to_azimuth_elevation(centre / max(np.linalg.norm(centre), tol.tiny))
    az_sun, _ = vector_to_azimuth_elevation(sun_dir)
    return float((az_sun - az_seen + 180.0) % 360.0 - 180.0)


def shadow_contrast(envmap: Envmap, caster: RayCaster, sun_dir: NDArray, heading_deg: float,
                    shared: tuple[NDArray, NDArray] | None = None) -> float:
    """The score of a heading: the median step of log luminance from predicted-shadowed to
    predicted-lit pixels inside tiles on one plane, weighted by the smaller class's count.
    ``shared``: the panorama's log luminance and each pixel's tile (:func:`_tiled_log_luminance`),
    when a scan already has them."""
    log_lum, tile = shared if shared is not None else _tiled_log_luminance(envmap)
    v = view_hits(caster, envmap.position, equirect_directions(envmap.height, heading_deg))
    lit = sun_visibility(caster, v.points, v.normals, sun_dir) > tol.sunlit
    plane = np.round(v.normals * 2.0).astype(np.int64) + 2          # normals quantised: one key per plane
    keys = tile[v.surface] * 125 + plane[:, 0] * 25 + plane[:, 1] * 5 + plane[:, 2]
    order = np.argsort(keys, kind="stable")
    keys, values, classes = keys[order], log_lum[v.surface][order], lit[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
    total = weight = 0.0
    for a, b in zip(starts, np.r_[starts[1:], len(keys)]):
        lit_v, shade_v = values[a:b][classes[a:b]], values[a:b][~classes[a:b]]
        k = min(len(lit_v), len(shade_v))
        if k >= MIN_CLASS_PIXELS:
            total += k * (np.median(lit_v) - np.median(shade_v))
            weight += k
    return total / weight if weight else -np.inf


def _tiled_log_luminance(envmap: Envmap) -> tuple[NDArray, NDArray]:
    """The panorama's log luminance (H, W) and each pixel's tile index (H, W): what every candidate
    heading of a scan shares."""
    h, w = envmap.radiance.shape[:2]
    log_lum = np.log(np.maximum(envmap.radiance @ np.array([0.2126, 0.7152, 0.0722]), tol.tiny))
    size = max(2, h // TILE_ROWS)
    rows, cols = np.mgrid[0:h, 0:w]
    return log_lum, (rows // size) * (w // size + 1) + cols // size


def find_heading(envmap: Envmap, caster: RayCaster, sun_dir: NDArray, *,
                 skyline: tuple[float, float] | None = None) -> Heading:
    """The panorama's heading (see the module's text). ``sun_dir``: the solar model's at capture;
    ``skyline``: the heading the panorama's skyline fits best and its uncertainty, degrees, when it
    fixes one.

    Raises
    ------
    HeadingNotFound
        Neither the shadows nor the skyline fix the heading.
    """
    start = skyline[0] if skyline is not None else sky_start(envmap, caster, sun_dir)
    span = SKYLINE_SPAN_DEG if skyline is not None else COARSE_SPAN_DEG
    if start is None:
        coarse = np.arange(-180.0, 180.0, COARSE_STEP_DEG)
    else:
        coarse = start + np.arange(-span, span + 1e-9, COARSE_STEP_DEG)
    shared = _tiled_log_luminance(envmap)
    scores = np.array([shadow_contrast(envmap, caster, sun_dir, h, shared) for h in coarse])
    best = float(coarse[int(np.argmax(scores))])
    fine = best + np.arange(-1.5 * COARSE_STEP_DEG, 1.5 * COARSE_STEP_DEG + 1e-9, FINE_STEP_DEG)
    fine_scores = np.array([shadow_contrast(envmap, caster, sun_dir, h, shared) for h in fine])
    k = int(np.argmax(fine_scores))
    if not np.isfinite(fine_scores[k]) or fine_scores[k] < MIN_CONTRAST:
        if skyline is not None:
            contrast = float(fine_scores[k]) if np.isfinite(fine_scores[k]) else 0.0
            heading = float((skyline[0] + 180.0) % 360.0 - 180.0)
            return Heading(heading, skyline[1], start, contrast, "skyline")
        seen = f"a step of {fine_scores[k]:.3f}" if np.isfinite(fine_scores[k]) else "no surface"
        raise HeadingNotFound(f"the panorama shows {seen} between the surfaces the model puts in sun and in "
                              f"shadow at its best heading (a clear capture shows {MIN_CONTRAST} or more), "
                              "and its skyline fixes no heading either")
    peak, floor = float(fine_scores[k]), float(np.median(scores[np.isfinite(scores)]))
    near = fine[fine_scores >= peak - PEAK_SHARE * (peak - floor)]
    uncertainty = max(FINE_STEP_DEG, 0.5 * float(near.max() - near.min()))
    heading = float((fine[k] + 180.0) % 360.0 - 180.0)
    return Heading(heading, uncertainty, start, peak)
