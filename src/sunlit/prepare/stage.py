"""The offline stage as a sequence of named steps (:func:`run_prepare`), and its cache (:func:`prepare`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..capture_sun import SunMeasurement
from ..conventions import camera_rays, equirect_directions
from ..geometry import RayCaster
from ..io.images import write_png
from ..progress import Steps
from ..scene import Scene
from ..solar import sun_direction
from ..validate import InputError
from ..transfer import LightTransport, Nodes
from .albedo import inverse_gi
from .cache import cache_is_current, cache_key, default_cache_dir, load_prepared, save_prepared
from .camera_pose import camera_of, refine_camera
from .capture import CaptureSky, capture_sky, sun_at_capture
from .heading import HeadingNotFound, find_heading
from .checks import non_diffuse_warnings, prepare_warnings, require_sun_measured, seen_sky_irradiance
from .panorama_check import GOOD_LEAD, check_panorama
from .maps import camera_maps, panorama_maps
from .prepared import Prepared
from .transport import hemisphere_rays, surface_nodes
from .views import diffuse_masks, node_map, view_hits


def run_prepare(scene: Scene, *, caster: RayCaster | None = None, steps: Steps | None = None) -> Prepared:
    """Compute the offline stage for ``scene`` (no caching; see :func:`prepare`).

    Each step is timed in ``steps.seconds`` under its name (``prepare.json``'s ``seconds``). ``caster``: the
    site's ray-casting scene, built here (step ``ray-casting scene``) when not given.
    """
    steps = steps or Steps(enabled=False)
    opts, envmap = scene.prepare, scene.envmap
    rng = np.random.default_rng(opts.seed)
    if caster is None:
        with steps.step("ray-casting scene"):
            caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    with steps.step("panorama against the model"):
        panorama = check_panorama(scene, caster)
    if envmap.heading_auto:
        with steps.step("panorama heading"):
            sun_dir = sun_direction([envmap.captured_at], scene.site.latitude, scene.site.longitude,
                                    scene.site.elevation_m)[0]
            skyline = ((panorama["skyline_heading_deg"], panorama["skyline_heading_uncertainty_deg"])
                       if panorama["skyline_lead"] >= GOOD_LEAD else None)
            try:
                found = find_heading(envmap, caster, sun_dir, skyline=skyline)
            except HeadingNotFound as exc:
                raise InputError(scene.file, "envmap.heading_deg", f'"auto": {exc}; give the heading in degrees '
                                 "(the azimuth of the panorama's centre column)") from None
            envmap.heading_deg = found.heading_deg      # every later step (and stage) uses the found heading
        heading = dict(found.record(), source="auto")
    else:
        heading = {"heading_deg": envmap.heading_deg, "heading_uncertainty_deg": None, "source": "given"}
    camera, pose = scene.camera.camera, None
    if scene.camera.refine_pose:
        with steps.step("camera pose against the first frame"):
            camera, pose = refine_camera(scene, caster)
    with steps.step("view hits"):
        env = view_hits(caster, envmap.position, equirect_directions(envmap.height, envmap.heading_deg))
        cam = view_hits(caster, camera.position, camera_rays(camera))
    with steps.step("diffuse masks"):
        env_diffuse, cam_diffuse = diffuse_masks(scene, caster, camera, env, cam)
    with steps.step("surface nodes"):
        nodes = surface_nodes(scene.mesh, env, cam, np.stack([envmap.position, camera.position]),
                              spacing_m=opts.node_spacing_m, max_nodes=opts.max_nodes, rng=rng)
    nodes, transfers = hemisphere_rays(caster, nodes, env, cam, n_rays=opts.sky_rays, rng=rng, steps=steps)
    env_node, cam_node = node_map(nodes, env), node_map(nodes, cam)
    with steps.step("sun visibility at capture"):
        sun = sun_at_capture(caster, envmap, scene.site, env, cam, nodes)
    with steps.step("sun and sky of the capture"):
        capture = capture_sky(scene, env, env_node, sun, len(nodes), env_diffuse)
    with steps.step("albedo by inverse GI"):
        albedo = inverse_gi(envmap, env, env_node, nodes, transfers, sun, capture, bounces=opts.bounces,
                            scene_file=scene.file)
    env_maps = panorama_maps(env, env_node, sun, albedo, transfers["envmap"])
    with steps.step("camera maps"):
        cam_maps = camera_maps(caster, envmap, camera, env, cam, cam_node, sun, transfers["camera"], capture, albedo)
    require_sun_measured(scene, albedo.sun, seen_sky_irradiance(capture.radiance, ~env.surface))
    warnings = prepare_warnings(scene, ~env.surface, sun.direction, albedo.sun, cam_maps.from_panorama, pose)
    warnings += non_diffuse_warnings(scene, env.points, cam.points)
    info = _info(nodes, capture, albedo.sun, warnings, cam_maps.from_panorama, caster, transfers, pose)
    info["heading"] = heading
    info["panorama_check"] = panorama
    if scene.non_diffuse is not None:
        info["non_diffuse_pixels"] = {"envmap": int((env.surface & ~env_diffuse).sum()),
                                      "camera": int((cam.surface & ~cam_diffuse).sum())}
    return Prepared(env_maps, cam_maps.maps, nodes, albedo.nodes, capture.node_measured, sun.nodes.astype(np.float32),
                    transfers, capture.sky_bins, capture.sky_bins_seen, sun.direction, albedo.sun.irradiance,
                    albedo.sun.method, info, camera_rotation=camera.rotation, sun_pixels=_sun_pixels(albedo.sun),
                    envmap_diffuse=env_diffuse, camera_diffuse=cam_diffuse)


def _sun_pixels(sun: SunMeasurement) -> tuple[NDArray[np.bool_], NDArray[np.bool_]] | None:
    """The panorama pixels the sun's measurement used, lit and shadowed (None when it used none)."""
    return (sun.lit_used, sun.shadow_used) if sun.lit_used is not None else None


def _info(nodes: Nodes, capture: CaptureSky, sun: SunMeasurement, warnings: list[str], camera_from_panorama: float,
          caster: RayCaster, transfers: dict[str, LightTransport], pose: dict[str, Any] | None) -> dict[str, Any]:
    """``Prepared.info``: what the stage measured, its warnings and the pose correction (``prepare.json``)."""
    info = {
        "nodes": len(nodes), "node_spacing_m": nodes.layout.spacing_m, "node_near_m": nodes.layout.near_m,
        "nodes_measured": int(capture.node_measured.sum()),
        "sun_pixels_replaced": int(capture.replaced.sum()), "clipped_pixels": int(capture.clipped.sum()),
        "sun_measurement": sun.record(),
        "warnings": warnings,
        "camera_albedo_from_panorama": camera_from_panorama,
        "rays_cast": int(caster.rays_cast),
        "lost_ray_fraction": {k: float(t.lost.mean()) if len(t.lost) else 0.0 for k, t in transfers.items()},
    }
    if pose is not None:
        info["pose_correction"] = pose
    return info


def adopt(scene: Scene, prep: Prepared) -> None:
    """What a prepared cache fixes of its scene, set on ``scene``: the camera the maps were made with
    (``refine_pose``'s), the panorama's heading when it was found (``heading_deg = "auto"``), and the
    diffuse masks with the model's non-diffuse parts in them (what the sample pool's ``psi`` reads)."""
    scene.camera.camera = camera_of(scene, prep)
    if scene.envmap.heading_auto:
        scene.envmap.heading_deg = float(prep.info["heading"]["heading_deg"])
    if prep.envmap_diffuse is not None:
        scene.envmap.diffuse_mask = prep.envmap_diffuse
    if prep.camera_diffuse is not None:
        scene.camera.diffuse_mask = prep.camera_diffuse


def prepare(scene: Scene, *, cache_dir: Path | None = None, force: bool = False,
            progress: bool = True, report: bool = True, caster: RayCaster | None = None) -> tuple[Prepared, bool]:
    """The offline stage with its cache: reuse ``cache_dir`` when current, else compute and write it.

    What the stage fixes of the scene is set on it (:func:`adopt`): with ``[camera] refine_pose`` the refined
    camera (the one the maps were made with), so that every later stage projects with it; a found heading;
    the diffuse masks with the model's non-diffuse parts in them. ``caster``: the site's
    ray-casting scene when the caller has one (the pipeline's); else it is built here when needed.

    Returns
    -------
    prepared : Prepared
    reused : bool
        True when the cache was current and nothing was computed.
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(scene)
    if cache_dir.exists() and not cache_dir.is_dir():
        raise InputError(cache_dir, "--cache", "is a file, not a folder: give a folder for the prepare cache")
    key = cache_key(scene)
    if not force and cache_is_current(cache_dir, key):
        prep = load_prepared(cache_dir)
        adopt(scene, prep)
        return prep, True
    steps = Steps(enabled=progress)
    if caster is None:
        with steps.step("ray-casting scene"):
            caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    prep = run_prepare(scene, caster=caster, steps=steps)
    adopt(scene, prep)
    seconds = dict(steps.seconds)
    seconds["total"] = round(sum(steps.seconds.values()), 4)
    if report:
        from ..report import prepare_report   # here: report -> estimate -> lighting -> prepare is a cycle

        with steps.step("report"):
            prepare_report(scene, prep, cache_dir / "report", caster=caster)
            if scene.non_diffuse is not None:
                _write_diffuse_masks(prep, cache_dir / "report")
        seconds["report"] = steps.seconds["report"]
    save_prepared(prep, cache_dir, key, seconds)
    return prep, False


def _write_diffuse_masks(prep: Prepared, out_dir: Path) -> None:
    """``envmap_diffuse.png`` and ``camera_diffuse.png``: the masks made with the model's non-diffuse parts, white
    where diffuse (as a hand-made ``diffuse_mask``), to hold against ``envmap_radiance.png`` and a frame."""
    for view_name, mask in (("envmap", prep.envmap_diffuse), ("camera", prep.camera_diffuse)):
        write_png(out_dir / f"{view_name}_diffuse.png", mask.astype(np.float32))
