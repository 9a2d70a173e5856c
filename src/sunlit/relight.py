"""The panorama re-lit for the current light (SPEC §7.1), in camera units.

Surface pixels with a known diffuse albedo follow thesis eq. 8.7 with the
GI terms of SPEC §2 (the panorama's own ``w + b_a`` and ``s n.l + b_d``):

    L(x) = rho/pi * ((w + b_a) * Pa + (s n.l + b_d) * Pd)

Other surface pixels (not Lambertian, no albedo) keep their captured radiance
scaled by how much their irradiance changed since the capture. Sky pixels are
the captured sky (its sun replaced) scaled per channel by ``Pa / E_sky,capture``
and re-shaped by the fitted sky model so that the glow follows the sun. The sun
itself is not drawn in: shading adds it analytically.

Per sun move the two coefficient maps are rebuilt; per frame the map is
``A * Pa + D * Pd``, done as one (pixels x 6) @ (6 x 3) matrix product
(BLAS, all cores: 1.7 ms at 1024x512 where numpy's element-wise
multiply-adds took 10 ms).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .conventions import equirect_directions
from .lighting import LightModel, LinearLight, SunState
from .prepare import Prepared
from .sky import cie_relative, open_ground_weights
from .tolerances import tol

MIN_SKY_Z = 1e-3        # sky directions are taken at least this far above the horizon (the model's zenith angle < 90 deg)


class Relighter:
    """Re-lights one scene's panorama.

    Parameters
    ----------
    light : LightModel
        The run's (its sky model and the panorama's terms per sun state).
    prep : Prepared
        The panorama's maps, and the sun's direction and irradiance at capture.
    radiance : (H, 2H, 3) float32
        The captured panorama with the sun's disc replaced (``prepare.replace_sun``).
    heading_deg : float
    """

    def __init__(self, light: LightModel, prep: Prepared, radiance: NDArray, *, heading_deg: float = 0.0):
        self.light = light
        view = prep.envmap
        self.shape = view.depth.shape
        self.surface = np.isfinite(view.depth)
        self.sky = ~self.surface
        self.radiance = np.asarray(radiance, dtype=np.float32)
        albedo = view.albedo[self.surface]
        self.known = np.all(np.isfinite(albedo), axis=1) & (albedo.max(axis=1) > 0)
        self.albedo = np.nan_to_num(albedo).astype(np.float32)
        self.directions = equirect_directions(self.shape[0], heading_deg)[self.sky]
        self.sky_capture = light.capture_sky_irradiance()            # panorama units
        cap = light.terms(prep.sun_dir_capture, views=("envmap",))["envmap"]
        pa0, pd0 = self.sky_capture, prep.sun_irradiance
        self._capture_irradiance = cap.at(pa0, pd0).astype(np.float32)
        self._sky_shape_capture = self._sky_shape(prep.sun_dir_capture)
        # (pixels, 6): A then D per pixel; the maps' two parts are (H, 2H, 3) views of it
        self._packed = np.zeros((self.shape[0] * self.shape[1], 6), np.float32)
        self.maps = LinearLight(self._packed[:, :3].reshape(self.shape + (3,)),
                                self._packed[:, 3:].reshape(self.shape + (3,)))
        self.sun_dir: NDArray | None = None

    def _sky_shape(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """The fitted sky's radiance shape at the sky pixels, normalised like the sky distribution."""
        model = self.light.sky
        d = self.directions
        gamma = np.arccos(np.clip(d @ np.asarray(sun_dir), -1.0, 1.0))
        zs = min(float(np.arccos(np.clip(sun_dir[2], -1.0, 1.0))), np.pi / 2)
        shape = np.stack([cie_relative(p, np.maximum(d[:, 2], MIN_SKY_Z), gamma, zs) for p in model.params], axis=1)
        bins = np.maximum(model.radiance_shape(sun_dir), tol.min_scale)
        if model.capture_ratio is not None:
            bins = bins * model.capture_ratio
        return np.maximum(shape, tol.min_scale) / (open_ground_weights() @ bins)

    def update_sun(self, sun: SunState) -> None:
        """Rebuild the coefficient maps for a sun state (its panorama terms added when missing)."""
        sun_dir = sun.sun_dir
        t = self.light.add_view(sun, "envmap")
        a = np.zeros((int(self.surface.sum()), 3), np.float32)
        d = np.zeros_like(a)
        k = self.known
        a[k] = self.albedo[k] / np.pi * t.ambient[k]
        d[k] = self.albedo[k] / np.pi * t.direct[k]
        # other surfaces: captured radiance per unit of the capture's irradiance
        with np.errstate(divide="ignore", invalid="ignore"):
            per_irr = np.where(self._capture_irradiance[~k] > tol.min_irradiance,
                               self.radiance[self.surface][~k] / self._capture_irradiance[~k], 0.0)
        a[~k] = per_irr * t.ambient[~k]
        d[~k] = per_irr * t.direct[~k]
        self.maps.ambient[self.surface] = a
        self.maps.direct[self.surface] = d
        if self.sky.any():
            glow = self._sky_shape(sun_dir) / self._sky_shape_capture
            sky = self.radiance[self.sky] / self.sky_capture[None, :].astype(np.float32) * glow
            self.maps.ambient[self.sky] = sky.astype(np.float32)
            self.maps.direct[self.sky] = 0.0
        self.sun_dir = sun_dir

    def relight(self, ambient: NDArray, direct: NDArray, out: NDArray | None = None) -> NDArray[np.float32]:
        """The re-lit panorama for ``Pa``, ``Pd`` (camera units), (H, 2H, 3) float32: ``maps.at(Pa, Pd)``
        as one (pixels, 6) @ (6, 3) product."""
        light = np.zeros((6, 3), np.float32)
        light[[0, 1, 2], [0, 1, 2]] = np.asarray(ambient, np.float32)
        light[[3, 4, 5], [0, 1, 2]] = np.asarray(direct, np.float32)
        if out is None:
            out = np.empty(self.shape + (3,), np.float32)
        np.matmul(self._packed, light, out=out.reshape(-1, 3))
        return out
