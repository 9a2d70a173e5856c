"""The sky's radiance distribution, fitted to the capture and moved with the sun.

The captured sky (binned by :mod:`sunlit.transfer`) is fitted per channel
with the CIE general sky (Perez-form gradation and indicatrix, CIE S 011);
evaluating the fit for another sun position re-centres the circumsolar glow
on the sun, which a fixed capture-time distribution cannot do (SPEC §2).

References
----------
Perez, R., Seals, R., Michalsky, J. (1993). All-weather model for sky
luminance distribution. Solar Energy 50(3), 235-245.
CIE S 011/E:2003. Spatial distribution of daylight - CIE standard general sky.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .conventions import equirect_solid_angle
from .tolerances import tol
from .transfer import SKY_BINS_COLS, SKY_BINS_ROWS, sky_bin_directions, upper_bins

CLEAR_SKY = np.array([-1.0, -0.32, 10.0, -3.0, 0.45])   # CIE type 12 (a, b, c, d, e)
PARAM_LO = np.array([-5.0, -3.0, 0.0, -6.0, -1.0])
PARAM_HI = np.array([5.0, -0.05, 30.0, -0.1, 3.0])


def bin_solid_angles() -> NDArray[np.float64]:
    """Solid angle of each direction bin, (bins,) steradians."""
    return np.repeat(equirect_solid_angle(SKY_BINS_ROWS), SKY_BINS_COLS)


def open_ground_weights() -> NDArray[np.float64]:
    """``cos(theta) * omega`` of each upper bin: a radiance per bin times these, summed, is the
    irradiance on open horizontal ground, (upper bins,)."""
    up = upper_bins()
    return sky_bin_directions()[up, 2] * bin_solid_angles()[up]


def cie_relative(params: NDArray, cos_zenith: NDArray, gamma: NDArray, sun_zenith: float) -> NDArray:
    """CIE general-sky radiance relative to the zenith, for one parameter set (a, b, c, d, e)."""
    a, b, c, d, e = params

    def grad(cz):
        return 1.0 + a * np.exp(b / np.maximum(cz, 0.01))

    def ind(g):
        return 1.0 + c * (np.exp(d * g) - np.exp(d * np.pi / 2)) + e * np.cos(g) ** 2

    return grad(cos_zenith) * ind(gamma) / (grad(1.0) * ind(sun_zenith))


@dataclass
class SkyModel:
    """Per-channel CIE general-sky parameters fitted to the captured sky.

    Attributes
    ----------
    params : (3, 5) float64
        (a, b, c, d, e) per RGB channel.
    capture_sun : (3,) float64
        Sun direction at capture, world ENU.
    residual : (3,) float64
        RMS log residual of the fit per channel (0 = the CIE form fits exactly).
    capture_ratio : (upper bins, 3) float64 or None
        The captured sky over the fit at capture time, per bin: what the CIE
        form misses (a colour gradient, haze). Kept fixed in direction while the
        fit moves the glow with the sun; 1 where the capture saw no sky.
    """

    params: NDArray[np.float64]
    capture_sun: NDArray[np.float64]
    residual: NDArray[np.float64]
    capture_ratio: NDArray[np.float64] | None = None

    def radiance_shape(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """Unnormalised radiance per upper bin and channel, (upper bins, 3)."""
        d = sky_bin_directions()[upper_bins()]
        gamma = np.arccos(np.clip(d @ np.asarray(sun_dir), -1.0, 1.0))
        zs = float(np.arccos(np.clip(sun_dir[2], -1.0, 1.0)))
        zs = min(zs, np.pi / 2)
        return np.stack([cie_relative(p, d[:, 2], gamma, zs) for p in self.params], axis=1)

    def distribution(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """Sky radiance per unit of open-ground sky irradiance, (upper bins, 3).

        Normalised so that ``sum(l * cos(theta) * omega) = 1`` over the upper
        bins: ``pi * T_sky @ l`` is then the sky weight ``w`` (1 on open ground).
        """
        shape = np.maximum(self.radiance_shape(sun_dir), tol.min_scale)
        if self.capture_ratio is not None:
            shape = shape * self.capture_ratio
        return shape / (open_ground_weights() @ shape)


def uniform_distribution() -> NDArray[np.float64]:
    """A uniform sky (the thesis model's), (upper bins, 3), normalised like :meth:`SkyModel.distribution`."""
    weight = open_ground_weights()
    return np.full((len(weight), 3), 1.0 / weight.sum())


def fit_sky(bin_radiance: NDArray, seen: NDArray[np.bool_], sun_dir: NDArray, *,
            exclude_sun_deg: float = 6.0) -> SkyModel:
    """Fit the CIE general sky to the captured sky bins, per channel (log-space least squares).

    Parameters
    ----------
    bin_radiance : (bins, 3) float
        The capture's radiance per direction bin (:func:`sunlit.prepare.sky_bin_radiance`).
    seen : (bins,) bool
        Bins that hold measured sky (not filled in); only upper bins are used.
    sun_dir : (3,) float
        Sun at capture.
    exclude_sun_deg : float
        Bins this close to the sun are left out (their radiance was interpolated).
    """
    from scipy.optimize import least_squares   # heavy: imported where used (ARCHITECTURE.md)

    up = upper_bins()
    d = sky_bin_directions()
    use = seen & up & (d @ sun_dir < np.cos(np.radians(exclude_sun_deg))) & (d[:, 2] > 0.02)
    if use.sum() < 12:
        use = up & (d[:, 2] > 0.02)
    dd = d[use]
    gamma = np.arccos(np.clip(dd @ sun_dir, -1.0, 1.0))
    zs = min(float(np.arccos(np.clip(sun_dir[2], -1.0, 1.0))), np.pi / 2)
    w = np.sqrt(np.maximum(dd[:, 2], 0.05) * bin_solid_angles()[use])
    params, residual, scales = [], [], []
    for k in range(3):
        target = np.log(np.maximum(bin_radiance[use, k], tol.log_floor))

        def res(x):
            model = np.log(np.maximum(cie_relative(x[:5], dd[:, 2], gamma, zs), tol.log_floor)) + x[5]
            return w * (model - target)

        x0 = np.concatenate([CLEAR_SKY, [np.median(target)]])
        sol = least_squares(res, x0, bounds=(np.r_[PARAM_LO, -np.inf], np.r_[PARAM_HI, np.inf]))
        params.append(sol.x[:5])
        residual.append(float(np.sqrt(np.mean((sol.fun / w) ** 2))))
        scales.append(sol.x[5])
    model = SkyModel(np.asarray(params), np.asarray(sun_dir, dtype=np.float64), np.asarray(residual))
    # what the fit misses, per upper bin, from the bins the capture measured
    fitted = model.radiance_shape(sun_dir) * np.exp(np.asarray(scales))[None, :]
    measured = use[up]
    ratio = np.ones_like(fitted)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio[measured] = bin_radiance[up][measured] / fitted[measured]
    ratio = np.where(np.isfinite(ratio) & (ratio > 0), ratio, 1.0)
    rows = np.repeat(np.arange(SKY_BINS_ROWS // 2), SKY_BINS_COLS)
    for r in np.unique(rows):
        # unmeasured bins (hidden from the capture, or at the sun) take the median of their elevation row
        row = rows == r
        seen_row = row & measured
        fill = np.median(ratio[seen_row], axis=0) if seen_row.any() else np.ones(3)
        ratio[row & ~measured] = fill
    model.capture_ratio = ratio
    return model
