"""The sun at the capture's time and what it reaches; the capture's sky and what measures albedo."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..capture_sun import footprint_sun_fraction
from ..geometry import RayCaster, sun_visibility
from ..masks import penumbra_ok
from ..scene import Envmap, Scene, Site
from ..solar import sun_direction
from ..tolerances import tol
from ..transfer import Nodes
from .checks import require_measured, require_sky
from .panorama import replace_sun, sky_bin_radiance
from .views import ViewHits, node_means, on_pixels


@dataclass
class SunAtCapture:
    """The sun when the panorama was captured, and where it reached.

    Attributes
    ----------
    direction : (3,) float64
        Unit vector to the sun, world ENU.
    envmap, camera : (H, W) float32
        ``s`` at each pixel's centre (1 lit, 0 shadowed or facing away); NaN on sky.
    nodes : (K,) float32
        ``s`` at each surface node.
    envmap_fraction : (H, W) float32
        Share of each panorama pixel's footprint that the sun's disc reaches, 0..1; NaN on sky.
    envmap_one_surface : (H, W) bool
        The panorama pixel's footprint lies on one plane.
    """

    direction: NDArray[np.float64]
    envmap: NDArray[np.float32]
    camera: NDArray[np.float32]
    nodes: NDArray[np.float32]
    envmap_fraction: NDArray[np.float32]
    envmap_one_surface: NDArray[np.bool_]


def sun_at_capture(caster: RayCaster, envmap: Envmap, site: Site, env: ViewHits, cam: ViewHits,
                   nodes: Nodes) -> SunAtCapture:
    """Sun visibility at the capture's time over both views and the nodes (lit over each panorama pixel's
    footprint and the sun's disc, not only at its centre)."""
    sun_dir = sun_direction([envmap.captured_at], site.latitude, site.longitude, site.elevation_m)[0]
    env_s = on_pixels(env.surface, sun_visibility(caster, env.points, env.normals, sun_dir))
    cam_s = on_pixels(cam.surface, sun_visibility(caster, cam.points, cam.normals, sun_dir))
    node_s = sun_visibility(caster, nodes.position, nodes.normal, sun_dir)
    fraction, one_surface = footprint_sun_fraction(caster, envmap.position, envmap.heading_deg, env_s,
                                                   env.normal, sun_dir)
    return SunAtCapture(sun_dir, env_s, cam_s, node_s, fraction, one_surface)


@dataclass
class CaptureSky:
    """The capture's light as the panorama measures it.

    Attributes
    ----------
    radiance : (H, W, 3) float32
        The panorama with the sun's disc and clipped sky replaced (:func:`replace_sun`).
    replaced, clipped : (H, W) bool
        Sky pixels replaced; every clipped pixel.
    sky_bins : (bins, 3) float32
        Radiance per direction bin (:func:`sky_bin_radiance`).
    sky_bins_seen : (bins,) bool
        Bins measured, not filled in.
    usable : (H, W) bool
        Surface pixels that are diffuse (the panorama's diffuse mask) and unclipped.
    off_edge : (H, W) bool
        Pixels clear of the capture's shadow edge (one whose sun visibility is that of its centre
        mixes sun and shade: its albedo is wrong, so it is no source for the camera's or the nodes').
    node_radiance : (K, 3) float64
        The panorama's mean usable radiance of each node (Lambertian: the same towards every viewer);
        NaN where none.
    node_measured : (K,) bool
        Nodes with usable panorama pixels.
    """

    radiance: NDArray[np.float32]
    replaced: NDArray[np.bool_]
    clipped: NDArray[np.bool_]
    sky_bins: NDArray[np.float32]
    sky_bins_seen: NDArray[np.bool_]
    usable: NDArray[np.bool_]
    off_edge: NDArray[np.bool_]
    node_radiance: NDArray[np.float64]
    node_measured: NDArray[np.bool_]


def capture_sky(scene: Scene, env: ViewHits, env_node: NDArray[np.int64], sun: SunAtCapture,
                n_nodes: int, diffuse: NDArray[np.bool_] | None) -> CaptureSky:
    """The panorama cleaned of the sun, binned by direction, and its radiance per node. ``diffuse``: the
    panorama's diffuse mask (H, W) (its PNG and the model's non-diffuse parts), None where all is diffuse.

    Raises
    ------
    InputError
        The panorama sees almost no sky, or no usable surface.
    """
    envmap = scene.envmap
    sky = ~env.surface
    require_sky(scene, sky)
    radiance, replaced, clipped = replace_sun(envmap.radiance, sky, sun.direction, heading_deg=envmap.heading_deg)
    bins, bins_seen = sky_bin_radiance(radiance, sky, heading_deg=envmap.heading_deg)
    usable = env.surface & ~clipped
    if diffuse is not None:
        usable &= diffuse
    off_edge = penumbra_ok(np.nan_to_num(sun.envmap, nan=1.0) < tol.sunlit, 1, env.surface)
    node_radiance, count = node_means(env_node, radiance, usable & (env_node >= 0), n_nodes)
    measured = count > 0
    require_measured(scene, measured)
    return CaptureSky(radiance, replaced, clipped, bins, bins_seen, usable, off_edge, node_radiance, measured)
