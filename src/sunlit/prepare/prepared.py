"""What the offline stage hands on: the per-pixel maps of both views and :class:`Prepared`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..transfer import LightTransport, Nodes


@dataclass
class ViewMaps:
    """Per-pixel maps of one view (the panorama or the camera).

    Attributes
    ----------
    position : (H, W, 3) float32
        Hit position, world ENU metres; NaN where the pixel sees sky.
    normal : (H, W, 3) float32
        Unit normal facing the viewer, world ENU; NaN where sky.
    depth : (H, W) float32
        Distance from the viewpoint, metres; inf where sky.
    sky_visibility : (H, W) float32
        ``c`` (SPEC §2); NaN where sky.
    sun_visibility : (H, W) float32
        ``s`` at capture time (1 lit, 0 shadowed or facing away); NaN where sky.
    albedo : (H, W, 3) float32
        Diffuse albedo; NaN where sky or unknown.
    node : (H, W) int64
        Surface node of the pixel, -1 where sky.
    """

    position: NDArray[np.float32]
    normal: NDArray[np.float32]
    depth: NDArray[np.float32]
    sky_visibility: NDArray[np.float32]
    sun_visibility: NDArray[np.float32]
    albedo: NDArray[np.float32]
    node: NDArray[np.int64]

    @property
    def surface(self) -> NDArray[np.bool_]:
        return np.isfinite(self.depth)


@dataclass
class Prepared:
    """Everything ``prepare`` computes (the online stages read this)."""

    envmap: ViewMaps
    camera: ViewMaps
    nodes: Nodes
    node_albedo: NDArray[np.float32]          # (K, 3)
    node_measured: NDArray[np.bool_]          # (K,) albedo measured by the panorama
    node_sun_visibility: NDArray[np.float32]  # (K,) at capture time
    transfer: dict[str, LightTransport]             # "envmap", "camera", "nodes"
    sky_bins: NDArray[np.float32]             # (bins, 3) capture radiance per direction bin
    sky_bins_seen: NDArray[np.bool_]          # (bins,) measured (not filled in)
    sun_dir_capture: NDArray[np.float64]      # (3,)
    sun_irradiance: NDArray[np.float64]       # (3,) panorama units
    sun_irradiance_source: str                # how: "given", "regions", "pairs" or "sun-below-horizon"
    info: dict[str, Any] = field(default_factory=dict)
    # the camera's rotation the maps were made with (refined by [camera] refine_pose), (3, 3)
    camera_rotation: NDArray[np.float64] | None = None
    # panorama pixels the sun's measurement used, lit and shadowed (for the report; not cached)
    sun_pixels: tuple[NDArray[np.bool_], NDArray[np.bool_]] | None = None
    # the diffuse masks prepare used, (H, W) bool each: the view's PNG AND off the model's non-diffuse parts
    # ([geometry] non_diffuse, non_diffuse_boxes); None where neither is given
    envmap_diffuse: NDArray[np.bool_] | None = None
    camera_diffuse: NDArray[np.bool_] | None = None
