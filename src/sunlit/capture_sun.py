"""The sun's irradiance at capture, measured from the panorama (SPEC §5.4, §12).

A real HDR capture clips the sun, so its strength is read off what it does to
the surfaces: the step in radiance between the lit and the shadowed parts of
one surface, ``L_lit / L_shadow = (E_sky,lit + n.l E_sun) / E_sky,shadow``
for a shared albedo; or, where the capture did not clip it, off the sun's
own disc. The measurements each report how much they used and their
spread, and the best supported one is taken:

- ``pairs``: a shadowed and a lit pixel straddling a computed shadow edge on
  one plane (the thesis's idea, SPEC §5.4);
- ``regions``: every surface region seen both lit and in shadow, its albedo
  shared within the region (a median over its shadowed pixels, robust to
  texture), one sun for the whole panorama (a weighted median over regions);
- ``sun-disc``: the disc's radiance above the sky around it, integrated over
  its solid angle, when the capture shows it unclipped.

Whether a pixel is lit is decided over its real footprint, not at its
centre: pixels near a change of the centre-sampled shadow map or of the
surface get ``sub x sub`` rays through the pixel, each with a shadow ray to
a point of the sun's disc. A pixel seen at a grazing angle metres away is a
clean sample as long as its footprint stays on one side of the edge; the
old gates on the viewing angle and on the pair's gap in metres rejected
every edge of a capture taken at eye height in the open.

When nothing measures the sun, :class:`SunNotMeasured` says what was
missing; ``prepare`` turns it into exit code 2 naming
``[envmap] sun_irradiance``. A zero is a measurement only when regions or
pairs exist and show no step (an overcast capture).

References
----------
Andersen, M., Jensen, T. (2005). Estimating and Applying Dynamic Light Changes
to Environment Maps in Real-time for use in Image Based Lighting. Master
thesis, Aalborg University (ch. 6: the sun's strength from shadow edges).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt

from .conventions import dilate_panorama, equirect_directions, equirect_solid_angle, vector_to_azimuth_elevation
from .geometry import RayCaster, tangent_frames
from .linalg import unique_rows, weighted_median
from .tolerances import tol

SUN_RADIUS_DEG = 0.2666          # the sun's apparent angular radius
MIN_PAIRS = 20                   # pairs needed for the pair measurement to count
MIN_REGIONS = 3                  # regions needed for the region measurement to count
MIN_REGION_PIXELS = 6            # pure pixels needed on each side of a region
REGION_TILES = 16                # regions: the panorama's height over this, in pixels, square ...
REGION_PLANE_M = 0.1             # ... on one plane (normal, and offset to this)
BOOTSTRAP_DRAWS = 200            # draws of a measurement's bootstrap standard error


class SunNotMeasured(ValueError):
    """Nothing in the capture measures the sun's irradiance; the message says what was missing."""


@dataclass
class SunMeasurement:
    """The sun's irradiance at capture and how it was measured.

    Attributes
    ----------
    irradiance : (3,) float64
        On a surface facing the sun, in the panorama's units.
    method : str
        ``"regions"``, ``"pairs"``, ``"sun-disc"``, ``"given"`` or ``"sun-below-horizon"``.
    spread : (3,) float64
        Median absolute deviation of the measurement's parts over its value
        (per channel); NaN when not measured.
    methods : dict
        Every measurement tried: its value, spread, count and relative
        standard error, or why it did not count.
    lit_used, shadow_used : (H, W) bool
        Panorama pixels the chosen measurement used (for the report).
    """

    irradiance: NDArray[np.float64]
    method: str
    spread: NDArray[np.float64]
    methods: dict[str, Any] = field(default_factory=dict)
    lit_used: NDArray[np.bool_] | None = None
    shadow_used: NDArray[np.bool_] | None = None

    def record(self) -> dict[str, Any]:
        """What ``prepare.json`` keeps of it."""
        return {"sun_irradiance": [float(x) for x in self.irradiance], "sun_irradiance_method": self.method,
                "sun_irradiance_spread": [float(x) for x in self.spread],
                "sun_irradiance_methods": self.methods}


# ---------------------------------------------------------------- lit over the footprint


def _disc_offsets(n: int, sun_dir: NDArray) -> NDArray[np.float64]:
    """``n`` unit directions spread over the sun's disc (a golden-angle spiral), (n, 3)."""
    t, b = tangent_frames(np.asarray(sun_dir, dtype=np.float64)[None, :])
    k = np.arange(n) + 0.5
    r = np.tan(np.radians(SUN_RADIUS_DEG)) * np.sqrt(k / n)
    a = k * np.pi * (3.0 - np.sqrt(5.0))
    d = sun_dir[None, :] + (r * np.cos(a))[:, None] * t + (r * np.sin(a))[:, None] * b
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def footprint_sun_fraction(caster: RayCaster, origin: NDArray, heading_deg: float, sun_visibility: NDArray,
                           normal: NDArray, sun_dir: NDArray, *, sub: int = 4, near_px: int = 2
                           ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Fraction of each panorama pixel's footprint that the sun's disc reaches.

    Pixels within ``near_px`` of a change of the centre-sampled shadow map
    or of the surface (a silhouette, a crease) are traced with ``sub x sub``
    stratified rays through the pixel, each with a shadow ray towards its
    own point of the sun's disc; the others keep their centre's visibility.

    Parameters
    ----------
    origin : (3,) float
        The capture point, ENU metres.
    sun_visibility : (H, W) float
        Centre-sampled ``s`` (1 lit, 0 shadowed or facing away), NaN on sky.
    normal : (H, W, 3) float
        Unit normals facing the capture point, NaN on sky.
    sun_dir : (3,) float, unit

    Returns
    -------
    fraction : (H, W) float32
        0..1, NaN on sky.
    one_surface : (H, W) bool
        The pixel's footprint lies on one plane (every sub-ray hits a surface
        with the centre's normal).
    """
    h, w = sun_visibility.shape
    surface = np.isfinite(sun_visibility)
    fraction = np.where(surface, sun_visibility, np.nan).astype(np.float32)
    one_surface = surface.copy()
    lit = np.nan_to_num(sun_visibility, nan=0.0) >= tol.sunlit
    # a change of class or of surface in a pixel's 3x3 neighbourhood
    change = ((dilate_panorama(lit & surface, 1) & dilate_panorama(~lit & surface, 1))
              | dilate_panorama(~surface, 1))
    n = np.nan_to_num(normal)
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        other = np.roll(np.roll(n, -dr, 0), -dc, 1)
        differs = np.einsum("ijk,ijk->ij", n, other) < 0.995
        differs[h - dr:, :] = False
        change |= differs | np.roll(np.roll(differs, dr, 0), dc, 1)
    cand = surface & dilate_panorama(change, near_px)
    rows, cols = np.nonzero(cand)
    if len(rows) == 0:
        return fraction, one_surface
    o = (np.arange(sub) + 0.5) / sub - 0.5
    dy, dx = (a.ravel() for a in np.meshgrid(o, o, indexing="ij"))
    theta = np.pi * (rows[:, None] + 0.5 + dy[None, :]) / h
    phi = 2.0 * np.pi * ((cols[:, None] + 0.5 + dx[None, :]) / w - 0.5) + np.radians(heading_deg)
    dirs = np.stack([np.sin(theta) * np.sin(phi), np.sin(theta) * np.cos(phi), np.cos(theta)], -1).reshape(-1, 3)
    org = np.broadcast_to(np.asarray(origin, dtype=np.float64), dirs.shape)
    hits = caster.cast(org, dirs)
    centre_n = n[rows, cols].astype(np.float64)
    hit_n = np.nan_to_num(hits.normal.reshape(len(rows), sub * sub, 3).astype(np.float64))
    same = hits.hit.reshape(len(rows), -1) & (np.einsum("ikj,ij->ik", hit_n, centre_n) > 0.995)
    points = org + dirs * np.where(hits.hit, hits.distance, 0.0)[:, None]
    sun = np.repeat(_disc_offsets(sub * sub, np.asarray(sun_dir, dtype=np.float64))[None], len(rows), 0)
    sun = sun.reshape(-1, 3)
    nn = hit_n.reshape(-1, 3)
    facing = hits.hit & (np.einsum("ij,ij->i", nn, sun) > 0)
    lit_sub = np.zeros(len(dirs), bool)
    idx = np.nonzero(facing)[0]
    if len(idx):
        lit_sub[idx] = ~caster.occluded(caster.offset(points[idx], nn[idx]), sun[idx].astype(np.float32))
    lit_sub = lit_sub.reshape(len(rows), -1)
    count = np.maximum(same.sum(axis=1), 1)
    fraction[rows, cols] = (lit_sub & same).sum(axis=1) / count
    one_surface[rows, cols] = same.all(axis=1)
    return fraction, one_surface


def pure_classes(fraction: NDArray, one_surface: NDArray[np.bool_], usable: NDArray[np.bool_], *,
                 blur_px: int = 1) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Pixels wholly lit and wholly shadowed, ``blur_px`` clear of any other pixel class.

    A capture's optics and stitching mix neighbouring pixels: a pixel counts
    only when every pixel within ``blur_px`` is usable and of its own class.
    """
    f = np.nan_to_num(fraction, nan=0.5)
    ok = usable & one_surface
    lit = ok & (f >= 1.0 - tol.pure_fraction)
    shadow = ok & (f <= tol.pure_fraction)
    if blur_px > 0:
        lit &= ~dilate_panorama(~lit, blur_px)
        shadow &= ~dilate_panorama(~shadow, blur_px)
    return lit, shadow


# ---------------------------------------------------------------- the measurements


def _tile(rows: NDArray, cols: NDArray, height: int) -> NDArray[np.int64]:
    """The region tile (``height / REGION_TILES`` pixels square) of panorama pixels, as one id."""
    size = max(4, height // REGION_TILES)
    return (rows // size) * (4 * height) + cols // size


def _summary(per_part: NDArray, weights: NDArray, count_name: str, *, clusters: NDArray | None = None
             ) -> dict[str, Any]:
    """Weighted median, spread (MAD over value) and the median's relative standard error.

    The standard error is a bootstrap's, over clusters: parts that share a cluster (pairs in one
    tile, on the same stones) are not independent and are drawn together. A normal sample's
    ``1.25 sigma / sqrt(n)`` from the MAD said 2.4 % for four regions whose values spread
    +-12 % (the weighted median of four is the heaviest one's value); the bootstrap says 7 %.
    """
    value = weighted_median(per_part, weights)
    mad = weighted_median(np.abs(per_part - value), weights)
    spread = mad / np.maximum(np.abs(value), tol.min_irradiance)
    std_error = _bootstrap_error(per_part, weights, value, clusters)
    return {"value": value.tolist(), "spread": spread.tolist(), count_name: int(len(per_part)),
            "relative_std_error": std_error}


def _bootstrap_error(per_part: NDArray, weights: NDArray, value: NDArray, clusters: NDArray | None) -> float:
    """The weighted median's relative standard error (mean over channels), by a bootstrap of
    :data:`BOOTSTRAP_DRAWS` draws of the clusters (each part its own cluster when None), seeded."""
    n = len(per_part)
    ids = np.arange(n) if clusters is None else np.unique(clusters, return_inverse=True)[1].ravel()
    k = int(ids.max()) + 1
    rng = np.random.default_rng(0)
    drawn = rng.multinomial(k, np.full(k, 1.0 / k), size=BOOTSTRAP_DRAWS)      # (B, clusters) counts
    w = drawn[:, ids] * weights[None, :]                                          # (B, parts)
    medians = np.empty((BOOTSTRAP_DRAWS, per_part.shape[1]))
    for c in range(per_part.shape[1]):
        order = np.argsort(per_part[:, c])
        cw = np.cumsum(w[:, order], axis=1)
        at = np.argmax(cw >= 0.5 * cw[:, -1:], axis=1)
        medians[:, c] = per_part[order[at], c]
    rel = medians.std(axis=0) / np.maximum(np.abs(value), tol.min_irradiance)
    return float(np.mean(rel))


def region_measurement(radiance: NDArray, lit: NDArray[np.bool_], shadow: NDArray[np.bool_], n_dot_l: NDArray,
                       sky_irr: NDArray, position: NDArray, normal: NDArray, depth: NDArray
                       ) -> tuple[dict[str, Any], NDArray[np.bool_], NDArray[np.bool_]]:
    """The sun from every surface region seen both lit and in shadow.

    Regions are square tiles of the panorama, ``H / REGION_TILES`` pixels a
    side, split by plane (a tile holds as many pixels on a grazing ground
    metres away as on a wall close by). In a region, ``rho/pi = median(L / E_sky)`` over its
    shadowed pixels and ``E_sun = median((L / (rho/pi) - E_sky) / n.l)`` over
    its lit ones; the panorama's value is the median over regions weighted
    by ``sqrt(min(lit, shadowed pixels))``.

    Returns
    -------
    summary : dict
        ``value``, ``spread``, ``regions``, ``relative_std_error``, or ``reason``.
    lit_used, shadow_used : (H, W) bool
    """
    use = lit | shadow
    rows, cols = np.nonzero(use)
    none = np.zeros(lit.shape, bool)
    if len(rows) == 0:
        return {"regions": 0, "reason": "no surface is seen both lit and in shadow"}, none, none.copy()
    p = position[rows, cols].astype(np.float64)
    nrm = normal[rows, cols].astype(np.float64)
    plane = np.rint(np.einsum("ij,ij->i", p, nrm) / REGION_PLANE_M).astype(np.int64)
    key = np.column_stack([_tile(rows, cols, lit.shape[0]), np.rint(nrm * 8).astype(np.int64), plane])
    _, region = unique_rows(key)
    is_lit = lit[rows, cols]
    L = radiance[rows, cols].astype(np.float64)
    e_sky = sky_irr[rows, cols].astype(np.float64)
    ndl = n_dot_l[rows, cols].astype(np.float64)
    order = np.argsort(region, kind="stable")
    bounds = np.searchsorted(region[order], np.arange(region.max() + 2))
    estimates, weights, used = [], [], []
    for g in range(region.max() + 1):
        members = order[bounds[g]:bounds[g + 1]]
        ml, ms = members[is_lit[members]], members[~is_lit[members]]
        if len(ml) < MIN_REGION_PIXELS or len(ms) < MIN_REGION_PIXELS:
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            reflect = np.median(L[ms] / e_sky[ms], axis=0)                 # rho / pi
            per_pixel = (L[ml] / reflect - e_sky[ml]) / ndl[ml, None]
        if not np.all(np.isfinite(reflect) & (reflect > 0)):
            continue
        estimates.append(np.median(per_pixel, axis=0))
        weights.append(np.sqrt(min(len(ml), len(ms))))
        used.append(members)
    if len(estimates) < MIN_REGIONS:
        return ({"regions": len(estimates),
                 "reason": f"{len(estimates)} surface regions seen both lit and in shadow (need {MIN_REGIONS})"},
                none, none.copy())
    summary = _summary(np.asarray(estimates), np.asarray(weights), "regions")
    summary["pixels"] = int(sum(len(u) for u in used))
    members = np.concatenate(used)
    lit_used, shadow_used = none.copy(), none.copy()
    lm = members[is_lit[members]]
    sm = members[~is_lit[members]]
    lit_used[rows[lm], cols[lm]] = True
    shadow_used[rows[sm], cols[sm]] = True
    return summary, lit_used, shadow_used


def pair_measurement(radiance: NDArray, fraction: NDArray, lit: NDArray[np.bool_], shadow: NDArray[np.bool_],
                     n_dot_l: NDArray,
                     sky_irr: NDArray, position: NDArray, normal: NDArray, depth: NDArray, view_cos: NDArray, *,
                     margin_px: int = 2, max_gap_m: float = 0.5
                     ) -> tuple[dict[str, Any], NDArray[np.bool_], NDArray[np.bool_]]:
    """The sun from pixel pairs straddling the computed shadow edges.

    For a shadowed pixel ``margin_px`` to ``margin_px + 3`` pixels off the
    nearest pixel the sun reaches at all (``fraction > 0``), its partner lies ``margin_px`` past that lit pixel;
    both must be wholly of their class over their footprints (see
    :func:`pure_classes`), on one plane, and no further apart than
    ``max_gap_m`` or three of their footprints (a pixel seen at a grazing
    angle is long along the view). With each pixel's own ``E_sky``:
    ``E_sun = (L_lit * E_sky,shadow / L_shadow - E_sky,lit) / n.l``, the
    radiance averaged over a 3x3 patch of the same class on each side.

    Returns
    -------
    summary : dict
        ``value``, ``spread``, ``pairs``, ``relative_std_error``, or ``reason``.
    lit_used, shadow_used : (H, W) bool
    """
    import cv2   # heavy: imported where used (ARCHITECTURE.md)

    h, w = lit.shape
    none = np.zeros(lit.shape, bool)
    d_lit, idx = distance_transform_edt(~(np.nan_to_num(fraction) > 0), return_indices=True)
    cand = shadow & (d_lit >= margin_px) & (d_lit <= margin_px + 3)
    rs, cs = np.nonzero(cand)
    qr, qc = idx[0][rs, cs], idx[1][rs, cs]
    vr, vc = (qr - rs).astype(np.float64), (qc - cs).astype(np.float64)
    norm = np.maximum(np.hypot(vr, vc), tol.min_scale)
    lr = np.rint(qr + vr / norm * margin_px).astype(np.int64)
    lc = np.rint(qc + vc / norm * margin_px).astype(np.int64)
    inside = (lr >= 0) & (lr < h) & (lc >= 0) & (lc < w)
    rs, cs, lr, lc = rs[inside], cs[inside], lr[inside], lc[inside]
    ok = lit[lr, lc]
    ns, nl = np.nan_to_num(normal[rs, cs]), np.nan_to_num(normal[lr, lc])
    ok &= np.einsum("ij,ij->i", ns, nl) > 0.995
    step = np.nan_to_num(position[lr, lc] - position[rs, cs])
    ok &= np.abs(np.einsum("ij,ij->i", ns, step)) < 0.01 * depth[rs, cs] + tol.visible_abs_m
    footprint = depth * (np.pi / h) / np.maximum(np.nan_to_num(view_cos), 0.05)
    gap = np.maximum(max_gap_m, 3.0 * (footprint[rs, cs] + footprint[lr, lc]))
    ok &= np.linalg.norm(step, axis=1) < gap
    rs, cs, lr, lc = rs[ok], cs[ok], lr[ok], lc[ok]
    if len(rs) < MIN_PAIRS:
        return {"pairs": int(len(rs)), "reason": f"{len(rs)} shadow-edge pairs (need {MIN_PAIRS})"}, none, none.copy()

    def patch_mean(mask):
        m = mask.astype(np.float32)
        num = cv2.boxFilter(np.nan_to_num(radiance).astype(np.float32) * m[..., None], -1, (3, 3),
                            normalize=False, borderType=cv2.BORDER_CONSTANT)
        den = cv2.boxFilter(m, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        return num / np.maximum(den, 1.0)[..., None]

    l_lit = patch_mean(lit)[lr, lc].astype(np.float64)
    l_sh = patch_mean(shadow)[rs, cs].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_pair = (l_lit * sky_irr[rs, cs] / l_sh - sky_irr[lr, lc]) / n_dot_l[lr, lc][:, None]
    good = np.all(np.isfinite(per_pair) & (l_sh > 0), axis=1)
    if good.sum() < MIN_PAIRS:
        return ({"pairs": int(good.sum()), "reason": f"{int(good.sum())} shadow-edge pairs (need {MIN_PAIRS})"},
                none, none.copy())
    summary = _summary(per_pair[good], np.ones(int(good.sum())), "pairs", clusters=_tile(rs[good], cs[good], h))
    summary["margin_px"] = margin_px
    lit_used, shadow_used = none.copy(), none.copy()
    lit_used[lr[good], lc[good]] = True
    shadow_used[rs[good], cs[good]] = True
    return summary, lit_used, shadow_used


def disc_measurement(radiance: NDArray, sky: NDArray[np.bool_], heading_deg: float, sun_dir: NDArray, *,
                     radius_deg: float = 2.0, contrast: float = 50.0, plateau: int = 3
                     ) -> tuple[dict[str, Any], NDArray[np.bool_]]:
    """The sun from its own disc, when the capture shows it unclipped (an HDR taken with a filter).

    ``E_sun = sum (L - L_sky) * solid angle`` over the sky pixels within
    ``radius_deg`` of the solar model's sun (at least two pixels), ``L_sky``
    the median of the ring just outside (the glow). It counts only when the
    brightest pixel is ``contrast`` times the ring and no more pixels lie
    within 0.1 % of it than the sun's own disc covers (plus ``plateau``): a
    clipped capture's sun is a flat blob larger than the sun.

    Returns
    -------
    summary : dict
        ``value``, ``spread``, ``pixels``, ``relative_std_error``, or ``reason``.
    used : (H, W) bool
    """
    h = radiance.shape[0]
    none = np.zeros(sky.shape, bool)
    dirs = equirect_directions(h, heading_deg)
    cos_to_sun = dirs @ np.asarray(sun_dir, dtype=np.float64)
    radius = np.radians(max(radius_deg, 2.0 * 180.0 / h))
    disc = sky & (cos_to_sun >= np.cos(radius))
    ring = sky & (cos_to_sun < np.cos(radius)) & (cos_to_sun >= np.cos(1.5 * radius))
    if disc.sum() == 0 or ring.sum() < 8:
        return {"pixels": 0, "reason": "the sun's disc is not in the panorama's sky"}, none
    value = radiance.max(axis=-1)
    peak = float(value[disc].max())
    pixel_sr = float(equirect_solid_angle(h).max())
    disc_px = np.pi * np.radians(SUN_RADIUS_DEG) ** 2 / pixel_sr
    if int(np.sum(value[disc] >= 0.999 * peak)) > plateau + 2.0 * disc_px:
        return {"pixels": int(disc.sum()), "reason": "the sun's disc is clipped"}, none
    background = np.median(radiance[ring].astype(np.float64), axis=0)
    if peak < contrast * max(float(background.max()), tol.min_irradiance):
        return {"pixels": int(disc.sum()), "reason": "no sun disc stands out of the sky (hidden or overcast)"}, none
    omega = np.repeat(equirect_solid_angle(h)[:, None], 2 * h, axis=1)[disc]
    e = np.maximum(radiance[disc].astype(np.float64) - background, 0.0).T @ omega
    # the background's uncertainty over the disc, from the ring's spread
    mad = np.median(np.abs(radiance[ring].astype(np.float64) - background), axis=0)
    std_error = float(np.mean(1.4826 * mad * omega.sum() / np.maximum(e, tol.min_irradiance)))
    return ({"value": e.tolist(), "spread": [0.0, 0.0, 0.0], "pixels": int(disc.sum()),
             "relative_std_error": std_error}, disc)


def measure_sun_irradiance(radiance: NDArray, fraction: NDArray, lit: NDArray[np.bool_],
                           shadow: NDArray[np.bool_], n_dot_l: NDArray, sky_irr: NDArray, position: NDArray, normal: NDArray,
                           depth: NDArray, view_cos: NDArray, *,
                           disc: tuple[dict[str, Any], NDArray[np.bool_]] | None = None) -> SunMeasurement:
    """Every measurement; the one with the smaller relative standard error is taken.

    Parameters
    ----------
    radiance : (H, W, 3) float
        The panorama with its sun replaced (SPEC §5.5).
    fraction : (H, W) float
        Lit fraction of each pixel's footprint (:func:`footprint_sun_fraction`).
    lit, shadow : (H, W) bool
        Usable pixels wholly lit and wholly shadowed (:func:`pure_classes`).
    n_dot_l, depth, view_cos : (H, W) float
    sky_irr : (H, W, 3) float
        Irradiance from everything but the sun (sky and surroundings).
    position, normal : (H, W, 3) float
    disc : optional
        :func:`disc_measurement` of the capture as it was (before its sun was replaced).

    Raises
    ------
    SunNotMeasured
        When neither measurement has the support it needs.
    """
    regions, r_lit, r_sh = region_measurement(radiance, lit, shadow, n_dot_l, sky_irr, position, normal, depth)
    pairs, p_lit, p_sh = pair_measurement(radiance, fraction, lit, shadow, n_dot_l, sky_irr, position, normal, depth,
                                          view_cos)
    methods = {"regions": regions, "pairs": pairs}
    used_by = {"regions": (r_lit, r_sh), "pairs": (p_lit, p_sh)}
    if disc is not None:
        methods["sun-disc"], disc_used = disc
        used_by["sun-disc"] = (disc_used, np.zeros_like(disc_used))
    measured = {k: v for k, v in methods.items() if "value" in v}
    if not measured:
        raise SunNotMeasured("nothing in the panorama measures the sun (" + "; ".join(
            v["reason"] for v in methods.values()) + ")")
    best = min(measured, key=lambda k: measured[k]["relative_std_error"])
    used = used_by[best]
    value = np.maximum(np.asarray(measured[best]["value"], dtype=np.float64), 0.0)
    return SunMeasurement(value, best, np.asarray(measured[best]["spread"]), methods, *used)


# ---------------------------------------------------------------- is it the stated time and place?


def sun_in_the_sky(radiance: NDArray, sky: NDArray[np.bool_], heading_deg: float, *, contrast: float = 20.0
                   ) -> NDArray[np.float64] | None:
    """Direction of the sun as the capture shows it: the centre of its brightest sky pixels.

    A sunny capture's sun (or the blob it clips to) is far brighter than
    the rest of the sky. Returns None when no sky pixel is ``contrast``
    times brighter than the sky's median (overcast, or the sun hidden).
    """
    if not sky.any():
        return None
    value = radiance.mean(axis=-1)
    peak, median = float(value[sky].max()), float(np.median(value[sky]))
    if peak < contrast * max(median, tol.min_irradiance):
        return None
    bright = sky & (value >= 0.9 * peak)
    h = radiance.shape[0]
    dirs = equirect_directions(h, heading_deg)[bright]
    weights = np.repeat(equirect_solid_angle(h)[:, None], 2 * h, axis=1)[bright]
    d = (dirs * weights[:, None]).sum(axis=0)
    return d / np.linalg.norm(d)


def capture_warnings(radiance: NDArray, sky: NDArray[np.bool_], heading_deg: float, sun_dir: NDArray,
                     sun: SunMeasurement, *, max_angle_deg: float = 5.0, max_spread: float = 0.3) -> list[str]:
    """Checks that the capture's light agrees with the sun at the stated time and site.

    - the sun the panorama shows lies within ``max_angle_deg`` of the solar
      model's (a wrong date, time zone, heading or swapped coordinates move it);
    - a measured sun's spread over its regions or pairs stays below
      ``max_spread`` (the model's shadows fall where the capture's are).
    """
    out = []
    seen = sun_in_the_sky(radiance, sky, heading_deg)
    fix = ("check [envmap] captured_at (and its UTC offset or [site] timezone), [envmap] heading_deg, and "
           "[site] latitude/longitude (degrees north, east)")
    if seen is not None:
        angle = float(np.degrees(np.arccos(np.clip(seen @ np.asarray(sun_dir), -1.0, 1.0))))
        if angle > max_angle_deg:
            az, el = vector_to_azimuth_elevation(seen)
            maz, mel = vector_to_azimuth_elevation(np.asarray(sun_dir))
            out.append(f"the panorama shows the sun at azimuth {float(az):.1f}, elevation {float(el):.1f} deg, "
                       f"but the solar model puts it at {float(maz):.1f}, {float(mel):.1f} deg at the capture time, "
                       f"{angle:.0f} deg apart: {fix}")
    if sun.method in ("regions", "pairs") and float(np.max(sun.spread)) > max_spread:
        out.append(f"the sun's strength was measured with a spread of {float(np.max(sun.spread)):.0%} over its "
                   f"{sun.method}: the capture's shadows do not fall where the model casts them at the capture "
                   f"time, or the capture is overcast; {fix}, or give [envmap] sun_irradiance")
    return out
