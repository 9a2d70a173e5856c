"""The capture's checks: input errors that stop prepare (exit 2) and the warnings it records."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..capture_sun import SunMeasurement, capture_warnings
from ..conventions import equirect_angles, equirect_solid_angle
from ..scene import Scene
from ..validate import InputError

MIN_CAMERA_SEEN = 0.5  # share of the camera's surface the panorama should see (else its albedo is a guess)
MIN_SKY_SHARE = 0.01   # share of the panorama's pixels that must see sky (else nothing measures its light)
MAX_SUN_SPREAD = 1.0   # a sun measured with a larger spread over its regions or pairs measured nothing ...
ZERO_SUN_SHARE = 0.1   # ... unless it is a zero: under this share of the sky's irradiance (an overcast capture)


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
                         "surface: nothing measures the albedo (check [envmap] diffuse_mask and position, and "
                         "[geometry] non_diffuse and non_diffuse_boxes)")


def seen_sky_irradiance(radiance: NDArray, sky: NDArray[np.bool_]) -> float:
    """The irradiance on a horizontal plane from the sky pixels of an (H, 2H) panorama, mean over channels
    (the sky the panorama sees: hidden sky adds nothing)."""
    h = radiance.shape[0]
    theta, _ = equirect_angles(h)
    weight = equirect_solid_angle(h) * np.clip(np.cos(theta), 0.0, None)
    return float(np.einsum("r,rc,rck->", weight, sky.astype(np.float64), radiance) / radiance.shape[-1])


def require_sun_measured(scene: Scene, sun: SunMeasurement, sky_irradiance: float) -> None:
    """Raise when the sun's strength was measured with a spread over :data:`MAX_SUN_SPREAD` and is not a
    zero (under :data:`ZERO_SUN_SHARE` of ``sky_irradiance``, :func:`seen_sky_irradiance`): the capture's
    shadows are not where the model casts them, so the value is no measurement. The heading is named
    first when it was left at its default (north), the capture time otherwise."""
    if sun.method not in ("regions", "pairs") or float(np.max(sun.spread)) <= MAX_SUN_SPREAD:
        return
    if float(np.mean(sun.irradiance)) < ZERO_SUN_SHARE * sky_irradiance:
        return
    raw = scene.raw["envmap"]
    unset = "heading_deg" not in raw
    key = "envmap.heading_deg" if unset else "envmap.captured_at"
    first = ("[envmap] heading_deg was left unset, so the panorama's centre column is taken to look north: "
             'give its azimuth, or "auto"; then ' if unset else "")
    raise InputError(scene.file, key, f"the sun's strength at capture was measured with a spread of "
                     f"{float(np.max(sun.spread)):.0%} over its {sun.method} (value "
                     f"{np.round(sun.irradiance, 3).tolist()}): the panorama's shadows do not fall where the model "
                     f"casts them at the capture time. {first}check [envmap] captured_at (and its UTC offset), "
                     "heading_deg, [site] latitude/longitude; or give [envmap] sun_irradiance")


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

def non_diffuse_warnings(scene: Scene, env_points: NDArray, cam_points: NDArray) -> list[str]:
    """A warning naming the ``[geometry] non_diffuse_boxes`` that hold the hit of no pixel centre of either view
    (``env_points``, ``cam_points`` (N, 3): the views' surface hits, ENU metres); none when every box holds one."""
    if scene.non_diffuse is None:
        return []
    points = np.concatenate([env_points, cam_points])
    empty = [f"[{i}]" for i, (lo, hi) in enumerate(scene.non_diffuse.boxes)
             if not np.all((points >= lo) & (points <= hi), axis=-1).any()]
    if not empty:
        return []
    return [f"[geometry] non_diffuse_boxes {', '.join(empty)}: no pixel centre of the panorama or the camera lies "
            "inside (right for a part that both views miss; else check the corners [xmin, ymin, zmin, xmax, ymax, "
            "zmax], ENU metres)"]
