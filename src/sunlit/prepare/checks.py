"""The capture's checks: input errors that stop prepare (exit 2) and the warnings it records."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..capture_sun import SunMeasurement, capture_warnings
from ..scene import Scene
from ..validate import InputError

MIN_CAMERA_SEEN = 0.5  # share of the camera's surface the panorama should see (else its albedo is a guess)
MIN_SKY_SHARE = 0.01   # share of the panorama's pixels that must see sky (else nothing measures its light)


def require_sky(scene: Scene, sky: NDArray[np.bool_]) -> None:
    """Raise when the panorama sees almost no sky (``sky`` (H, W): its pixels that see no geometry)."""
    env = scene.envmap
    if sky.sum() < MIN_SKY_SHARE * sky.size:
        raise InputError(scene.file, "envmap.position", f"the panorama at {env.position.tolist()} sees "
                         f"{int(sky.sum())} sky pixels: nothing measures the sky's light (is the capture "
                         "point inside the geometry, or below the ground?)")


def require_measured(scene: Scene, measured: NDArray[np.bool_]) -> None:
    """Raise when no node's albedo is measured (``measured`` (K,): nodes the panorama sees usable pixels of)."""
    if not measured.any():
        raise InputError(scene.file, "envmap.diffuse_mask", "the panorama sees no usable diffuse, unclipped "
                         "surface: nothing measures the albedo (check [envmap] diffuse_mask and position)")


def scale_warnings(scene: Scene, *, smallest_m: float = 2.0, largest_m: float = 50_000.0) -> list[str]:
    """A site mesh whose size cannot be metres, or viewpoints far off it (a unit or frame mix-up)."""
    lo, hi = scene.mesh.vertices.min(axis=0), scene.mesh.vertices.max(axis=0)
    size = float(np.linalg.norm(hi - lo))
    key = f"{scene.raw['geometry']['mesh']}"
    if not smallest_m <= size <= largest_m:
        return [f"[geometry] mesh {key} spans {size:.3g} m: sunlit reads metres (ENU); if it was modelled in "
                "other units (mm, cm, feet), scale it to metres"]
    out = []
    for name, point in (("[envmap] position", scene.envmap.position), ("[camera] position",
                                                                      scene.camera.camera.position)):
        off = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - point, point - hi))))
        if off > size:
            out.append(f"{name} {np.round(point, 3).tolist()} lies {off:.3g} m outside the mesh's bounds "
                       f"({np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()}): check that both are in the same "
                       "ENU metres")
    return out


def prepare_warnings(scene: Scene, sky: NDArray[np.bool_], sun_dir: NDArray, sun: SunMeasurement,
                     camera_from_panorama: float, pose: dict[str, Any] | None) -> list[str]:
    """Every warning of the offline stage: the capture's, the site's scale, the camera's albedo, the pose.

    Parameters
    ----------
    sky : (H, W) bool
        Panorama pixels that see no geometry.
    sun_dir : (3,) float
        Unit vector to the sun at capture, ENU.
    camera_from_panorama : float
        Share of the camera's surface pixels whose albedo the panorama measured.
    pose : dict or None
        ``refine_pose``'s record (its ``warning``, if any).
    """
    env = scene.envmap
    warnings = capture_warnings(env.radiance, sky, env.heading_deg, sun_dir, sun) + scale_warnings(scene)
    if camera_from_panorama < MIN_CAMERA_SEEN:
        warnings.append(f"the panorama sees only {camera_from_panorama:.0%} of the surfaces the camera sees: the "
                        "rest of the camera's albedo is taken from the nearest surfaces the panorama does see; "
                        "capture [envmap] where it sees what the camera sees")
    if pose and "warning" in pose:
        warnings.append(pose["warning"])
    return warnings
