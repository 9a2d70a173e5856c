"""Albedo by inverse global illumination (Yu et al. 1999), with the sun's strength measured on the way.

Each bounce lights the panorama's pixels by the sky bins, the sun and the
light the nodes pass on (measured radiance where the panorama sees a node,
``albedo * irradiance / pi`` elsewhere); the albedo is the measured radiance
over that irradiance, and the sun is measured again with each bounce's sky
light (SPEC §5.4).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from ..capture_sun import SunMeasurement, SunNotMeasured, disc_measurement, measure_sun_irradiance, pure_classes
from ..geometry import denoise_operator
from ..scene import Envmap
from ..tolerances import tol
from ..transfer import LightTransport, Nodes
from ..validate import InputError
from .capture import CaptureSky, SunAtCapture
from .views import ViewHits, node_means, on_pixels

MIN_SUN_COS = 0.3      # n.l below which a lit pixel says too little about the sun (SPEC §5.4)
UNSEEN_ALBEDO = 0.3    # a node's albedo before the first bounce, and where no pixel of it gives one


@dataclass
class Albedo:
    """What inverse global illumination gives.

    Attributes
    ----------
    nodes : (K, 3) float32
        Every node's albedo (a node the panorama does not see: its nearest measured neighbour's).
    envmap : (H, W, 3) float32
        Each panorama pixel's albedo; NaN on sky and where the pixel is unlit.
    sun : SunMeasurement
        The sun's irradiance at capture: given, measured with the last bounce's sky light, or zero
        below the horizon.
    smooth : (P, P) scipy.sparse.csr_matrix
        The panorama's denoise operator over its surface pixels (smooths Monte Carlo maps along
        each surface).
    """

    nodes: NDArray[np.float32]
    envmap: NDArray[np.float32]
    sun: SunMeasurement
    smooth: sp.csr_matrix


@dataclass
class _PanoramaSun:
    """The sun's part of the panorama's light, the same in every bounce.

    ``cos`` and ``view_cos`` (H, W) float32 (``n.l`` and the viewing cosine, NaN on sky); ``lit`` and
    ``shadow`` (H, W) bool, the usable pixels wholly lit and wholly in shadow; ``disc`` the sun's own
    disc measurement; ``fixed`` the sun when it is given or below the horizon, None when measured.
    """

    cos: NDArray[np.float32]
    view_cos: NDArray[np.float32]
    lit: NDArray[np.bool_]
    shadow: NDArray[np.bool_]
    disc: tuple[dict[str, Any], NDArray[np.bool_]] | None
    fixed: SunMeasurement | None


def _panorama_sun(envmap: Envmap, env: ViewHits, sun: SunAtCapture, capture: CaptureSky) -> _PanoramaSun:
    """The cosines, the pure pixel classes and the sun's own disc; the sun itself when not measured."""
    cos = on_pixels(env.surface, np.maximum(env.normals @ sun.direction, 0.0))
    view_cos = on_pixels(env.surface, -np.einsum("ij,ij->i", env.normals, env.directions[env.surface]))
    lit, shadow = pure_classes(sun.envmap_fraction, sun.envmap_one_surface,
                               capture.usable & (np.nan_to_num(cos) > MIN_SUN_COS))
    given = envmap.sun_irradiance
    measure = given is None and sun.direction[2] > 0
    fixed = None
    if given is not None:
        fixed = SunMeasurement(np.asarray(given, dtype=np.float64), "given", np.full(3, np.nan))
    elif not measure:
        fixed = SunMeasurement(np.zeros(3), "sun-below-horizon", np.zeros(3))
    disc = disc_measurement(envmap.radiance, ~env.surface, envmap.heading_deg, sun.direction) if measure else None
    return _PanoramaSun(cos, view_cos, lit, shadow, disc, fixed)


def _measure_sun(capture: CaptureSky, env: ViewHits, sun: SunAtCapture, light: _PanoramaSun,
                 sky_irradiance: NDArray, scene_file: Path) -> SunMeasurement:
    """The sun measured with ``sky_irradiance`` (P, 3), the light of everything else on the surface pixels."""
    sky_map = on_pixels(env.surface, sky_irradiance, dtype=np.float64)
    try:
        return measure_sun_irradiance(capture.radiance, sun.envmap_fraction, light.lit, light.shadow, light.cos,
                                      sky_map, env.position, env.normal, env.depth, light.view_cos, disc=light.disc)
    except SunNotMeasured as err:
        raise InputError(scene_file, "envmap.sun_irradiance", f"{err}; measure it and give [envmap] sun_irradiance "
                         "(RGB, the panorama's units)") from None


def _pixel_albedo(radiance: NDArray, irradiance: NDArray) -> NDArray[np.float64]:
    """``pi L / E`` per surface pixel (P, 3); NaN where the pixel is unlit."""
    with np.errstate(divide="ignore", invalid="ignore"):
        albedo = np.pi * radiance / irradiance
    albedo[irradiance <= tol.min_irradiance] = np.nan
    return albedo


def fill_node_albedo(nodes: Nodes, albedo: NDArray, measured: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Albedo for nodes the panorama does not see: the nearest measured node facing the same way
    (``capture_sky`` has checked that some node is measured)."""
    out = albedo.copy()
    missing = np.nonzero(~measured)[0]
    if len(missing) == 0:
        return out.astype(np.float32)
    src = np.nonzero(measured)[0]
    tree = cKDTree(nodes.position[src])
    k = min(16, len(src))
    _, nn = tree.query(nodes.position[missing], k=k, workers=-1)
    nn = nn.reshape(len(missing), k)
    agree = np.einsum("ikj,ij->ik", nodes.normal[src][nn], nodes.normal[missing]) > 0.7
    first = np.where(agree.any(axis=1), np.argmax(agree, axis=1), 0)
    out[missing] = albedo[src[nn[np.arange(len(missing)), first]]]
    return out.astype(np.float32)


def _node_albedo(nodes: Nodes, env: ViewHits, env_node: NDArray[np.int64], pixel_albedo: NDArray,
                 capture: CaptureSky) -> NDArray[np.float32]:
    """Each node's albedo: the mean over its usable, off-edge panorama pixels, else its neighbour's."""
    albedo_map = on_pixels(env.surface, pixel_albedo, dtype=np.float64)
    use = capture.usable & capture.off_edge & np.all(np.isfinite(albedo_map), -1) & (env_node >= 0)
    measured, _ = node_means(env_node, albedo_map, use, len(nodes))
    return fill_node_albedo(nodes, np.nan_to_num(measured, nan=UNSEEN_ALBEDO), capture.node_measured)


def inverse_gi(envmap: Envmap, env: ViewHits, env_node: NDArray[np.int64], nodes: Nodes,
               transfers: dict[str, LightTransport], sun: SunAtCapture, capture: CaptureSky, *,
               bounces: int, scene_file: Path) -> Albedo:
    """Albedo of the panorama's pixels and of the nodes, over ``max(2, bounces)`` bounces.

    Raises
    ------
    InputError
        The sun is to be measured (``[envmap] sun_irradiance`` not given, the sun above the horizon)
        and nothing in the capture measures it.
    """
    t_env, t_nodes = transfers["envmap"], transfers["nodes"]
    pixel_distant = np.pi * np.asarray(t_env.sky @ capture.sky_bins)       # (P, 3) irradiance from the sky bins
    node_distant = np.pi * np.asarray(t_nodes.sky @ capture.sky_bins)      # (K, 3)
    light = _panorama_sun(envmap, env, sun, capture)
    measurement = light.fixed
    sun_irradiance = measurement.irradiance if measurement is not None else np.zeros(3)
    node_sun = (sun.nodes * np.maximum(nodes.normal @ sun.direction, 0.0))[:, None]    # s n.l per node
    pixel_sun = (sun.envmap_fraction[env.surface] * light.cos[env.surface])[:, None]  # lit share times n.l
    node_albedo = np.full((len(nodes), 3), UNSEEN_ALBEDO, dtype=np.float32)
    node_irradiance = node_distant + sun_irradiance * node_sun
    footprint = np.where(env.surface, env.depth, 0.0) * (np.pi / envmap.height)
    smooth = denoise_operator(env.position, env.normal, footprint, wrap_columns=True)
    for _ in range(max(2, bounces)):
        # what each node passes on: measured where the panorama sees it, albedo * E / pi elsewhere
        node_radiance = np.where(capture.node_measured[:, None], np.nan_to_num(capture.node_radiance),
                                 node_albedo * node_irradiance / np.pi)
        pixel_sky = smooth @ (pixel_distant + np.pi * np.asarray(t_env.hits @ node_radiance))
        if light.fixed is None:
            measurement = _measure_sun(capture, env, sun, light, pixel_sky, scene_file)
            sun_irradiance = measurement.irradiance
        pixel_albedo = _pixel_albedo(capture.radiance[env.surface], pixel_sky + sun_irradiance * pixel_sun)
        node_albedo = _node_albedo(nodes, env, env_node, pixel_albedo, capture)
        node_irradiance = (node_distant + np.pi * np.asarray(t_nodes.hits @ node_radiance)
                           + sun_irradiance * node_sun)
    return Albedo(node_albedo, on_pixels(env.surface, pixel_albedo), measurement, smooth)
