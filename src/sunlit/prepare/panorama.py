"""The captured panorama cleaned up: the sun's disc replaced, and its radiance per sky bin."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..conventions import dilate_panorama, equirect_directions, equirect_solid_angle
from ..tolerances import tol
from ..transfer import SKY_BINS_COLS, SKY_BINS_ROWS, sky_bin_index, upper_bins


def replace_sun(radiance: NDArray[np.float32], sky: NDArray[np.bool_], sun_dir: NDArray, *,
                heading_deg: float = 0.0, disc_deg: float = 1.0,
                clip_fraction: float = 0.99) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.bool_]]:
    """Replace the sun's disc and clipped sky by sky radiance interpolated from the rim (SPEC §5.5).

    Parameters
    ----------
    radiance : (H, W, 3) float32
        The captured panorama.
    sky : (H, W) bool
        Pixels that see no geometry.
    sun_dir : (3,) float
        Unit vector to the sun at capture.

    Returns
    -------
    fixed : (H, W, 3) float32
        Radiance with the replaced pixels filled (the glow stays, the sun goes).
    replaced : (H, W) bool
        Sky pixels replaced.
    clipped : (H, W) bool
        Every clipped pixel, sky or surface (unusable as a measurement).
    """
    h, w = radiance.shape[:2]
    peak = float(radiance.max())
    clipped = radiance.max(axis=-1) >= clip_fraction * peak if peak > 0 else np.zeros((h, w), bool)
    dirs = equirect_directions(h, heading_deg)
    pixel_deg = 180.0 / h
    disc = dirs @ np.asarray(sun_dir) >= np.cos(np.radians(max(disc_deg, 1.5 * pixel_deg)))
    # the clipped blob around the sun, and whatever clipped sky there is
    region = sky & (disc | clipped)
    fixed = radiance.copy()
    if not region.any():
        return fixed, region, clipped
    rim = dilate_panorama(region, 2, round_kernel=True) & ~region & sky & ~clipped
    if not rim.any():
        rim = sky & ~region & ~clipped
    if not rim.any():
        return fixed, region, clipped
    rd = dirs[rim]
    rv = radiance[rim].astype(np.float64)
    targets = np.nonzero(region)
    td = dirs[targets]
    for s in range(0, len(td), 2048):
        cosang = np.clip(td[s:s + 2048] @ rd.T, -1.0, 1.0)
        wgt = 1.0 / np.maximum(np.arccos(cosang), tol.min_angle_rad) ** 2
        fixed[targets[0][s:s + 2048], targets[1][s:s + 2048]] = (wgt @ rv) / wgt.sum(axis=1, keepdims=True)
    return fixed, region, clipped


def sky_bin_radiance(radiance: NDArray[np.float32], sky: NDArray[np.bool_], *,
                     heading_deg: float = 0.0) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Mean panorama radiance per direction bin of the transfer cache.

    Upper bins average sky pixels only; bins the capture point cannot see
    (hidden behind buildings) are filled from the nearest seen bins of the
    same elevation in log space, then from the row above. Lower bins
    average whatever the panorama sees there (distant surroundings).

    Returns
    -------
    radiance : (bins, 3) float32
    seen : (bins,) bool
        Bins that hold measured radiance (the rest were filled in).
    """
    h = radiance.shape[0]
    dirs = equirect_directions(h, heading_deg).reshape(-1, 3)
    omega = np.repeat(equirect_solid_angle(h), 2 * h)
    bins = sky_bin_index(dirs)
    upper = upper_bins()
    use = np.where(upper[bins], sky.ravel(), True)
    n_bins = SKY_BINS_ROWS * SKY_BINS_COLS
    wsum = np.bincount(bins[use], weights=omega[use], minlength=n_bins)
    flat = radiance.reshape(-1, 3).astype(np.float64)
    out = np.stack([np.bincount(bins[use], weights=flat[use, k] * omega[use], minlength=n_bins)
                    for k in range(3)], axis=1)
    seen = wsum > 0
    measured = seen.copy()
    out[seen] /= wsum[seen, None]
    grid = out.reshape(SKY_BINS_ROWS, SKY_BINS_COLS, 3)
    seen = seen.reshape(SKY_BINS_ROWS, SKY_BINS_COLS)
    fallback = np.median(flat[sky.ravel()], axis=0) if sky.any() else np.full(3, 1e-3)
    for r in range(SKY_BINS_ROWS):
        row_seen = seen[r]
        if row_seen.all():
            continue
        if row_seen.any():
            cols = np.nonzero(row_seen)[0]
            miss = np.nonzero(~row_seen)[0]
            ext = np.concatenate([cols - SKY_BINS_COLS, cols, cols + SKY_BINS_COLS])
            logv = np.log(np.maximum(grid[r, cols], tol.log_floor))
            for k in range(3):
                grid[r, miss, k] = np.exp(np.interp(miss, ext, np.tile(logv[:, k], 3)))
        else:
            grid[r] = grid[r - 1] if r > 0 else fallback
        seen[r] = True
    return grid.reshape(-1, 3).astype(np.float32), measured
