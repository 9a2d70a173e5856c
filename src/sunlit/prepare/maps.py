"""The per-pixel maps of both views (:class:`ViewMaps`): the panorama's from inverse GI, the camera's albedo
looked up in the panorama where it sees the same point."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..conventions import Camera, direction_to_equirect
from ..geometry import RayCaster, denoise_operator, visible_from
from ..scene import Envmap
from ..tolerances import tol
from ..transfer import LightTransport
from .albedo import Albedo
from .capture import CaptureSky, SunAtCapture
from .prepared import ViewMaps
from .views import ViewHits, on_pixels


def smoothed_sky_visibility(smooth: sp.csr_matrix, transfer: LightTransport,
                            surface: NDArray[np.bool_]) -> NDArray[np.float32]:
    """``c`` (H, W) float32: the hemisphere rays' sky fraction smoothed along each surface, NaN on sky."""
    return on_pixels(surface, np.clip(smooth @ transfer.sky_visibility(), 0.0, 1.0))   # clipped: rounding stays in 0..1


def panorama_maps(env: ViewHits, env_node: NDArray[np.int64], sun: SunAtCapture, albedo: Albedo,
                  transfer: LightTransport) -> ViewMaps:
    """The panorama's maps (``transfer``: its points' hemisphere rays)."""
    sky_visibility = smoothed_sky_visibility(albedo.smooth, transfer, env.surface)
    return ViewMaps(env.position, env.normal, env.depth, sky_visibility, sun.envmap, albedo.envmap, env_node)


def resample_to_camera(cam_pos: NDArray, cam_surface: NDArray[np.bool_], visible: NDArray[np.bool_],
                       env_pos_map: NDArray, env_values: NDArray, env_valid: NDArray[np.bool_],
                       capture_point: NDArray, heading_deg: float) -> tuple[NDArray, NDArray[np.bool_]]:
    """Bilinear lookup of panorama values at the camera pixels' hit points.

    Only panorama pixels that are valid and whose own hit lies on the same
    surface point (within the panorama's footprint) contribute.

    Parameters
    ----------
    cam_pos : (N, 3) float
        Camera pixels' hit points.
    visible : (N,) bool
        Whether each point is seen from the capture point.
    env_values : (H, W, C) float

    Returns
    -------
    values : (N, C) float32, NaN where no panorama pixel applies
    found : (N,) bool
    """
    h, w = env_values.shape[:2]
    out = np.full((len(cam_pos), env_values.shape[-1]), np.nan, dtype=np.float32)
    todo = np.nonzero(cam_surface & visible)[0]
    if len(todo) == 0:
        return out, np.zeros(len(cam_pos), bool)
    p = cam_pos[todo].astype(np.float64)
    v = p - capture_point
    dist = np.linalg.norm(v, axis=1)
    r, c = direction_to_equirect(v, h, heading_deg)
    r0 = np.floor(r - 0.5).astype(np.int64)
    c0 = np.floor(c - 0.5).astype(np.int64)
    fr, fc = r - 0.5 - r0, c - 0.5 - c0
    radius = 3.0 * np.pi / h * dist + 0.05
    acc = np.zeros((len(todo), env_values.shape[-1]))
    wsum = np.zeros(len(todo))
    for dr, dc, wgt in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        rr = np.clip(r0 + dr, 0, h - 1)
        cc = (c0 + dc) % w
        ok = env_valid[rr, cc] & (np.linalg.norm(env_pos_map[rr, cc] - p, axis=1) < radius)
        wgt = np.where(ok, wgt + tol.lookup_weight, 0.0)
        acc += wgt[:, None] * np.nan_to_num(env_values[rr, cc])
        wsum += wgt
    found = wsum > 0
    out[todo[found]] = acc[found] / wsum[found, None]
    found_all = np.zeros(len(cam_pos), bool)
    found_all[todo[found]] = True
    return out, found_all


@dataclass
class CameraMaps:
    """The camera's maps, and how much of them the panorama measured.

    Attributes
    ----------
    maps : ViewMaps
        Its albedo from the panorama where the panorama sees the same point, else the pixel's node's.
    from_panorama : float
        Share of the camera's surface pixels whose albedo the panorama measured.
    """

    maps: ViewMaps
    from_panorama: float


def camera_maps(caster: RayCaster, envmap: Envmap, camera: Camera, env: ViewHits, cam: ViewHits,
                cam_node: NDArray[np.int64], sun: SunAtCapture, transfer: LightTransport, capture: CaptureSky,
                albedo: Albedo) -> CameraMaps:
    """The camera's maps from the panorama's albedo (``transfer``: the camera points' hemisphere rays)."""
    visible = on_pixels(cam.surface, visible_from(caster, envmap.position, cam.points), fill=False, dtype=bool)
    env_valid = capture.usable & capture.off_edge & np.all(np.isfinite(albedo.envmap), axis=-1)
    values, found = resample_to_camera(cam.position.reshape(-1, 3), cam.surface.ravel(), visible.ravel(),
                                       env.position, albedo.envmap, env_valid, envmap.position, envmap.heading_deg)
    cam_albedo = values.reshape(cam.position.shape)
    flat_node = cam_node.ravel()
    fill = cam.surface.ravel() & ~found & (flat_node >= 0)
    cam_albedo.reshape(-1, 3)[fill] = albedo.nodes[flat_node[fill]]
    footprint = np.where(cam.surface, cam.depth, 0.0) / camera.fx
    smooth = denoise_operator(cam.position, cam.normal, footprint)
    maps = ViewMaps(cam.position, cam.normal, cam.depth, smoothed_sky_visibility(smooth, transfer, cam.surface),
                    sun.camera, cam_albedo.astype(np.float32), cam_node)
    return CameraMaps(maps, float(found.sum() / max(1, cam.surface.sum())))
