"""Offline stage (SPEC §5): geometry maps, sun irradiance at capture, albedo by
inverse global illumination, and the light-transport cache.

Everything here depends only on geometry and the capture; it is computed
once and cached in ``SCENE/.sunlit/`` (invalidated by a hash of its inputs).

References
----------
Andersen, M., Jensen, T. (2005). Estimating and Applying Dynamic Light Changes
to Environment Maps in Real-time for use in Image Based Lighting. Master
thesis, Aalborg University (ch. 5-6: albedo, sky visibility, shadow maps).
Yu, Y., Debevec, P., Malik, J., Hawkins, T. (1999). Inverse global
illumination. SIGGRAPH 99.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from . import __version__
from .conventions import (camera_rays, dilate_panorama, direction_to_equirect, equirect_directions,
                          equirect_solid_angle)
from .capture_sun import (SunMeasurement, SunNotMeasured, capture_warnings, disc_measurement,
                          footprint_sun_fraction, measure_sun_irradiance, pure_classes)
from .geometry import RayCaster, cast_view, denoise_operator, sun_visibility, visible_from
from .progress import Steps
from .scene import Scene
from .solar import sun_direction
from .tolerances import tol
from .validate import InputError
from .transfer import (SKY_BINS_COLS, SKY_BINS_ROWS, NodeLayout, Nodes, LightTransport, build_nodes, gather,
                       sky_bin_index, upper_bins)

CACHE_FORMAT = 2
MAP_NAMES = ("albedo", "normal", "position", "sky_visibility", "sun_visibility")
MIN_SUN_COS = 0.3      # n.l below which a lit pixel says too little about the sun (SPEC §5.4)
MIN_CAMERA_SEEN = 0.5  # share of the camera's surface the panorama should see (else its albedo is a guess)
MAX_POSE_CORRECTION_DEG = 3.0   # refine_pose corrects a survey; a larger turn is a wrong pose, not a refinement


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


# ---------------------------------------------------------------- panorama clean-up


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
        wgt = 1.0 / np.maximum(np.arccos(cosang), 1e-6) ** 2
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
            logv = np.log(np.maximum(grid[r, cols], 1e-12))
            for k in range(3):
                grid[r, miss, k] = np.exp(np.interp(miss, ext, np.tile(logv[:, k], 3)))
        else:
            grid[r] = grid[r - 1] if r > 0 else fallback
        seen[r] = True
    return grid.reshape(-1, 3).astype(np.float32), measured


# ---------------------------------------------------------------- albedo


def _fill_node_albedo(nodes: Nodes, albedo: NDArray, measured: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Albedo for nodes the panorama does not see: the nearest measured node facing the same way
    (``run_prepare`` has checked that some node is measured)."""
    from scipy.spatial import cKDTree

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


def _node_means(node_of_pixel: NDArray, values: NDArray, use: NDArray[np.bool_], n_nodes: int):
    """Mean of per-pixel values over the pixels of each node, (K, C), and the count per node."""
    idx = node_of_pixel[use]
    v = values[use].astype(np.float64)
    count = np.bincount(idx, minlength=n_nodes)
    sums = np.stack([np.bincount(idx, weights=v[:, k], minlength=n_nodes) for k in range(v.shape[1])], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / count[:, None], count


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
        wgt = np.where(ok, wgt + 1e-6, 0.0)
        acc += wgt[:, None] * np.nan_to_num(env_values[rr, cc])
        wsum += wgt
    found = wsum > 0
    out[todo[found]] = acc[found] / wsum[found, None]
    found_all = np.zeros(len(cam_pos), bool)
    found_all[todo[found]] = True
    return out, found_all


# ---------------------------------------------------------------- the stage


def cache_key(scene: Scene) -> str:
    """Hash of everything the offline stage depends on."""
    h = hashlib.sha256()
    h.update(f"sunlit {__version__} cache {CACHE_FORMAT}".encode())
    relevant = {k: scene.raw.get(k) for k in ("site", "geometry", "envmap", "camera", "prepare")}
    if relevant["camera"]:            # stabilisation is an online choice: the maps do not depend on it
        relevant["camera"] = {k: v for k, v in relevant["camera"].items() if k != "stabilize"}
    h.update(json.dumps(relevant, sort_keys=True, default=str).encode())
    files = [scene.mesh_path, scene.envmap.path]
    for sec in ("envmap", "camera"):
        mask = scene.raw.get(sec, {}).get("diffuse_mask")
        if mask:
            files.append(scene.root / mask)
    if scene.camera.refine_pose:
        first = scene.frames.frames[0]
        files.append(first.file if first.file is not None else scene.frames.video)
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def default_cache_dir(scene: Scene) -> Path:
    return scene.root / ".sunlit"


def _view_points(maps_pos, maps_norm):
    surface = np.all(np.isfinite(maps_pos), axis=-1)
    return surface, maps_pos[surface].astype(np.float64), maps_norm[surface].astype(np.float64)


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


def _refined_camera(scene: Scene, caster: RayCaster):
    """``[camera] refine_pose``: the camera aligned to the first frame, and the record of it."""
    from dataclasses import replace

    from .io.frames import read_frame_codes
    from .pose import refine_pose

    cam = scene.camera.camera
    first = scene.frames.frames[0]
    try:
        codes, linear = read_frame_codes(first, scene.frames.video)
    except Exception as exc:  # any decoder failure: the key that asked for it is named
        raise InputError(first.file or scene.frames.video, "camera.refine_pose",
                         f"the first frame cannot be read: {exc}") from None
    frame = scene.camera.tone_curve.encode(codes) if linear else codes
    sun = sun_direction([first.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    corr = refine_pose(frame, caster, cam, sun)
    if corr is None:
        return cam, {"applied": False, "warning": "[camera] refine_pose: the first frame shares too little "
                     "structure with the model to align them; the surveyed pose is kept (check the pose, or "
                     "the first frame's time)"}
    record = corr.record(float(np.linalg.norm(np.asarray(scene.raw["camera"]["look_at"], float) - cam.position)))
    if corr.angle_deg > MAX_POSE_CORRECTION_DEG:
        record.update(applied=False, warning=f"[camera] refine_pose: the first frame aligns with the model "
                      f"only {corr.angle_deg:.1f} deg away from the surveyed pose (more than "
                      f"{MAX_POSE_CORRECTION_DEG} deg): the surveyed pose is kept; check [camera] position, "
                      "look_at and up")
        return cam, record
    record["applied"] = True
    return replace(cam, rotation=corr.camera.rotation), record


def camera_of(scene: Scene, prep: Prepared):
    """The camera the prepared maps were made with: the scene's, turned by ``refine_pose``'s correction."""
    from dataclasses import replace

    cam = scene.camera.camera
    if prep.camera_rotation is None or np.array_equal(prep.camera_rotation, cam.rotation):
        return cam
    return replace(cam, rotation=np.asarray(prep.camera_rotation, dtype=np.float64))


def run_prepare(scene: Scene, *, steps: Steps | None = None) -> Prepared:
    """Compute the offline stage for ``scene`` (no caching; see :func:`prepare`)."""
    steps = steps or Steps(enabled=False)
    opts = scene.prepare
    rng = np.random.default_rng(opts.seed)
    env = scene.envmap
    cam = scene.camera.camera
    lat, lon, elev = scene.site.latitude, scene.site.longitude, scene.site.elevation_m

    with steps.step("ray-casting scene"):
        caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    pose: dict[str, Any] | None = None
    if scene.camera.refine_pose:
        with steps.step("camera pose against the first frame"):
            cam, pose = _refined_camera(scene, caster)
    with steps.step("view hits"):
        env_dirs = equirect_directions(env.height, env.heading_deg)
        env_pos, env_nrm, env_depth = cast_view(caster, env.position, env_dirs)
        cam_pos, cam_nrm, cam_depth = cast_view(caster, cam.position, camera_rays(cam))
    env_surface, env_p, env_n = _view_points(env_pos, env_nrm)
    cam_surface, cam_p, cam_n = _view_points(cam_pos, cam_nrm)

    with steps.step("surface nodes"):
        viewpoints = np.stack([env.position, cam.position])
        depths = np.concatenate([cam_depth[cam_surface], env_depth[env_surface]])
        scale = float(np.median(depths)) if len(depths) else 10.0
        spacing = opts.node_spacing_m or scale / 60.0
        layout = NodeLayout(spacing, max(scale, 1.0), viewpoints)
        nodes = build_nodes(scene.mesh, layout, rng=rng)
        while len(nodes) > opts.max_nodes:
            spacing *= np.sqrt(len(nodes) / opts.max_nodes) * 1.05
            layout = NodeLayout(spacing, max(scale, 1.0), viewpoints)
            nodes = build_nodes(scene.mesh, layout, rng=rng)

    transfers: dict[str, LightTransport] = {}
    for name, pts, nrm in (("envmap", env_p, env_n), ("camera", cam_p, cam_n),
                           ("nodes", nodes.position, nodes.normal)):
        with steps.step(f"hemisphere rays: {name}", total=len(pts)) as advance:
            transfers[name] = gather(caster, pts, nrm, nodes, opts.sky_rays, rng, progress=advance)

    env_node = np.full(env_surface.shape, -1, dtype=np.int64)
    env_node[env_surface] = nodes.locate(env_p, env_n)
    cam_node = np.full(cam_surface.shape, -1, dtype=np.int64)
    cam_node[cam_surface] = nodes.locate(cam_p, cam_n)

    with steps.step("sun visibility at capture"):
        sun_dir = sun_direction([env.captured_at], lat, lon, elev)[0]
        env_s = np.full(env_surface.shape, np.nan, np.float32)
        env_s[env_surface] = sun_visibility(caster, env_p, env_n, sun_dir)
        cam_s = np.full(cam_surface.shape, np.nan, np.float32)
        cam_s[cam_surface] = sun_visibility(caster, cam_p, cam_n, sun_dir)
        node_s = sun_visibility(caster, nodes.position, nodes.normal, sun_dir)
        # lit over each pixel's footprint and the sun's disc, not only at its centre
        env_sun_fraction, env_one_surface = footprint_sun_fraction(caster, env.position, env.heading_deg, env_s,
                                                                   env_nrm, sun_dir)

    with steps.step("sun and sky of the capture"):
        sky = ~env_surface
        if sky.sum() < 0.01 * sky.size:
            raise InputError(scene.file, "envmap.position", f"the panorama at {env.position.tolist()} sees "
                             f"{int(sky.sum())} sky pixels: nothing measures the sky's light (is the capture "
                             "point inside the geometry, or below the ground?)")
        radiance, replaced, clipped = replace_sun(env.radiance, sky, sun_dir, heading_deg=env.heading_deg)
        bins, bins_seen = sky_bin_radiance(radiance, sky, heading_deg=env.heading_deg)
        diffuse = env.diffuse_mask if env.diffuse_mask is not None else np.ones(env_surface.shape, bool)
        usable = env_surface & diffuse & ~clipped
        # a pixel on the capture's shadow edge mixes sun and shade while its sun visibility is that of its
        # centre: its albedo is wrong, so it is no source for the camera's or the nodes' albedo
        from .masks import penumbra_ok

        off_edge = penumbra_ok(np.nan_to_num(env_s, nan=1.0) < 0.5, 1, env_surface)
        # the panorama's measured radiance of each node (Lambertian: the same towards every viewer)
        node_meas, node_count = _node_means(env_node, radiance, usable & (env_node >= 0), len(nodes))
        measured = node_count > 0
        if not measured.any():
            raise InputError(scene.file, "envmap.diffuse_mask", "the panorama sees no usable diffuse, unclipped "
                             "surface: nothing measures the albedo (check [envmap] diffuse_mask and position)")

    with steps.step("albedo by inverse GI"):
        t_env, t_nodes = transfers["envmap"], transfers["nodes"]
        e_env_pix = np.pi * np.asarray(t_env.sky @ bins)                       # (P, 3) distant light
        e_env_nodes = np.pi * np.asarray(t_nodes.sky @ bins)
        env_ndl = np.full(env_surface.shape, np.nan, np.float32)
        env_ndl[env_surface] = np.maximum(env_n @ sun_dir, 0.0)
        env_view_cos = np.full(env_surface.shape, np.nan, np.float32)
        env_view_cos[env_surface] = -np.einsum("ij,ij->i", env_n, env_dirs[env_surface])
        node_ndl = np.maximum(nodes.normal @ sun_dir, 0.0)
        given = env.sun_irradiance
        e_sun = np.asarray(given, dtype=np.float64) if given is not None else np.zeros(3)
        measure = given is None and sun_dir[2] > 0
        if given is not None:
            sun = SunMeasurement(e_sun, "given", np.full(3, np.nan))
        elif not measure:
            sun = SunMeasurement(e_sun, "sun-below-horizon", np.zeros(3))
        pure_lit, pure_shadow = pure_classes(env_sun_fraction, env_one_surface,
                                             usable & (np.nan_to_num(env_ndl) > MIN_SUN_COS))
        disc = disc_measurement(env.radiance, sky, env.heading_deg, sun_dir) if measure else None
        node_albedo = np.full((len(nodes), 3), 0.3, dtype=np.float32)
        node_h = e_env_nodes + e_sun * (node_s * node_ndl)[:, None]
        albedo_pix = np.full(env_p.shape, np.nan)
        env_footprint = np.where(env_surface, env_depth, 0.0) * (np.pi / env.height)
        # Monte Carlo maps are smoothed along each surface by one linear operator, made once
        env_smooth = denoise_operator(env_pos, env_nrm, env_footprint, wrap_columns=True)
        for _ in range(max(2, opts.bounces)):
            l_nodes = np.where(measured[:, None], np.nan_to_num(node_meas), node_albedo * node_h / np.pi)
            e_sky_pix = env_smooth @ (e_env_pix + np.pi * np.asarray(t_env.hits @ l_nodes))
            if measure:
                e_sky_map = np.full(env_pos.shape, np.nan, np.float64)
                e_sky_map[env_surface] = e_sky_pix
                try:
                    sun = measure_sun_irradiance(radiance, env_sun_fraction, pure_lit, pure_shadow, env_ndl,
                                                 e_sky_map, env_pos, env_nrm, env_depth, env_view_cos, disc=disc)
                except SunNotMeasured as err:
                    raise InputError(scene.file, "envmap.sun_irradiance",
                                     f"{err}; measure it and give [envmap] sun_irradiance "
                                     "(RGB, the panorama's units)") from None
                e_sun = sun.irradiance
            h_pix = e_sky_pix + e_sun * (env_sun_fraction[env_surface] * env_ndl[env_surface])[:, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                albedo_pix = np.pi * radiance[env_surface] / h_pix
            albedo_pix[h_pix <= tol.min_irradiance] = np.nan
            alb_map = np.full(env_pos.shape, np.nan)
            alb_map[env_surface] = albedo_pix
            node_alb_meas, _ = _node_means(env_node, alb_map, usable & off_edge & np.all(np.isfinite(alb_map), -1)
                                           & (env_node >= 0), len(nodes))
            node_albedo = _fill_node_albedo(nodes, np.nan_to_num(node_alb_meas, nan=0.3), measured)
            node_h = (e_env_nodes + np.pi * np.asarray(t_nodes.hits @ l_nodes)
                      + e_sun * (node_s * node_ndl)[:, None])

    env_albedo = np.full(env_pos.shape, np.nan, np.float32)
    env_albedo[env_surface] = albedo_pix
    env_c = np.full(env_surface.shape, np.nan, np.float32)
    env_c[env_surface] = np.clip(env_smooth @ t_env.sky_visibility(), 0.0, 1.0)   # a fraction: rounding stays in

    with steps.step("camera maps"):
        visible = np.zeros(cam_surface.shape, bool)
        visible[cam_surface] = visible_from(caster, env.position, cam_p)
        env_valid = usable & off_edge & np.all(np.isfinite(env_albedo), axis=-1)
        vals, found = resample_to_camera(cam_pos.reshape(-1, 3), cam_surface.ravel(), visible.ravel(),
                                         env_pos, env_albedo, env_valid, env.position, env.heading_deg)
        cam_albedo = vals.reshape(cam_pos.shape)
        flat_node = cam_node.ravel()
        fill = cam_surface.ravel() & ~found & (flat_node >= 0)
        cam_albedo.reshape(-1, 3)[fill] = node_albedo[flat_node[fill]]
        cam_c = np.full(cam_surface.shape, np.nan, np.float32)
        cam_footprint = np.where(cam_surface, cam_depth, 0.0) / cam.fx
        cam_smooth = denoise_operator(cam_pos, cam_nrm, cam_footprint)
        cam_c[cam_surface] = np.clip(cam_smooth @ transfers["camera"].sky_visibility(), 0.0, 1.0)

    warnings = capture_warnings(env.radiance, sky, env.heading_deg, sun_dir, sun) + scale_warnings(scene)
    seen_share = float(found.sum() / max(1, cam_surface.sum()))
    if seen_share < MIN_CAMERA_SEEN:
        warnings.append(f"the panorama sees only {seen_share:.0%} of the surfaces the camera sees: the rest of the "
                        "camera's albedo is taken from the nearest surfaces the panorama does see; capture "
                        "[envmap] where it sees what the camera sees")
    env_maps = ViewMaps(env_pos, env_nrm, env_depth, env_c, env_s, env_albedo, env_node)
    cam_maps = ViewMaps(cam_pos, cam_nrm, cam_depth, cam_c, cam_s, cam_albedo.astype(np.float32), cam_node)
    info = {
        "nodes": len(nodes), "node_spacing_m": layout.spacing_m, "node_near_m": layout.near_m,
        "nodes_measured": int(measured.sum()),
        "sun_pixels_replaced": int(replaced.sum()), "clipped_pixels": int(clipped.sum()),
        "sun_measurement": sun.record(),
        "warnings": warnings + ([pose["warning"]] if pose and "warning" in pose else []),
        "camera_albedo_from_panorama": seen_share,
        "rays_cast": int(caster.rays_cast),
        "lost_ray_fraction": {k: float(t.lost.mean()) if len(t.lost) else 0.0 for k, t in transfers.items()},
    }
    if pose is not None:
        info["pose_correction"] = pose
    prep = Prepared(env_maps, cam_maps, nodes, node_albedo, measured, node_s.astype(np.float32), transfers,
                    bins, bins_seen, sun_dir, e_sun, sun.method, info, camera_rotation=cam.rotation)
    if sun.lit_used is not None:
        prep.sun_pixels = (sun.lit_used, sun.shadow_used)
    return prep


# ---------------------------------------------------------------- cache and outputs


def _pack_csr(prefix: str, m: sp.csr_matrix) -> dict[str, NDArray]:
    return {f"{prefix}.data": m.data, f"{prefix}.indices": m.indices, f"{prefix}.indptr": m.indptr,
            f"{prefix}.shape": np.asarray(m.shape)}


def _unpack_csr(z, prefix: str) -> sp.csr_matrix:
    return sp.csr_matrix((z[f"{prefix}.data"], z[f"{prefix}.indices"], z[f"{prefix}.indptr"]),
                         shape=tuple(z[f"{prefix}.shape"]))


def write_maps(prep: Prepared, maps_dir: Path) -> list[Path]:
    """The float32 EXR maps of SPEC §5 (``envmap_*.exr``, ``camera_*.exr``)."""
    from .io.images import write_exr

    written = []
    for view_name, view in (("envmap", prep.envmap), ("camera", prep.camera)):
        for name in MAP_NAMES:
            value = getattr(view, name)
            path = maps_dir / f"{view_name}_{name}.exr"
            write_exr(path, value, channels="Y" if value.ndim == 2 else "RGB")
            written.append(path)
        path = maps_dir / f"{view_name}_depth.exr"
        depth = np.where(np.isfinite(view.depth), view.depth, np.nan)
        write_exr(path, depth, channels="Y")
        written.append(path)
    return written


def save_prepared(prep: Prepared, cache_dir: Path, key: str, seconds: dict[str, float]) -> None:
    """Write the cache (``cache/prepared.npz``), the maps and ``prepare.json`` atomically."""
    from .io.atomic import atomic_path, write_text

    cache_dir.mkdir(parents=True, exist_ok=True)
    write_maps(prep, cache_dir / "maps")
    arrays: dict[str, NDArray] = {}
    for view_name, view in (("envmap", prep.envmap), ("camera", prep.camera)):
        for name in ("position", "normal", "depth", "sky_visibility", "sun_visibility", "albedo", "node"):
            arrays[f"{view_name}.{name}"] = getattr(view, name)
    for name, t in prep.transfer.items():
        arrays.update(_pack_csr(f"transfer.{name}.sky", t.sky))
        arrays.update(_pack_csr(f"transfer.{name}.hits", t.hits))
        arrays[f"transfer.{name}.lost"] = t.lost
    n = prep.nodes
    arrays.update({"nodes.keys": n.keys, "nodes.position": n.position, "nodes.normal": n.normal,
                   "nodes.area": n.area, "nodes.layout": np.array([n.layout.spacing_m, n.layout.near_m,
                                                                   n.layout.max_level]),
                   "nodes.viewpoints": n.layout.viewpoints, "nodes.albedo": prep.node_albedo,
                   "nodes.measured": prep.node_measured, "nodes.sun_visibility": prep.node_sun_visibility,
                   "sky_bins": prep.sky_bins, "sky_bins_seen": prep.sky_bins_seen,
                   "sun_dir_capture": prep.sun_dir_capture,
                   "sun_irradiance": prep.sun_irradiance,
                   "camera_rotation": prep.camera_rotation if prep.camera_rotation is not None else np.eye(3)})
    with atomic_path(cache_dir / "cache" / "prepared.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    record = {
        "sunlit_version": __version__,
        "cache_key": key,
        "sun_irradiance": [float(x) for x in prep.sun_irradiance],
        "sun_irradiance_source": prep.sun_irradiance_source,
        "sun_irradiance_method": prep.sun_irradiance_source,
        "sun_irradiance_spread": prep.info.get("sun_measurement", {}).get("sun_irradiance_spread"),
        "pose_correction": prep.info.get("pose_correction"),
        "sun_direction_capture": [float(x) for x in prep.sun_dir_capture],
        "seconds": seconds,
        "info": prep.info,
        "maps": sorted(p.name for p in (cache_dir / "maps").glob("*.exr")),
    }
    write_text(cache_dir / "prepare.json", json.dumps(record, indent=2, default=_json_default) + "\n")


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def load_prepared(cache_dir: Path) -> Prepared:
    """Read what :func:`save_prepared` wrote."""
    record = json.loads((cache_dir / "prepare.json").read_text())
    with np.load(cache_dir / "cache" / "prepared.npz") as z:
        views = {}
        for view_name in ("envmap", "camera"):
            views[view_name] = ViewMaps(*(z[f"{view_name}.{n}"] for n in (
                "position", "normal", "depth", "sky_visibility", "sun_visibility", "albedo", "node")))
        transfers = {name: LightTransport(_unpack_csr(z, f"transfer.{name}.sky"), _unpack_csr(z, f"transfer.{name}.hits"),
                                    z[f"transfer.{name}.lost"]) for name in ("envmap", "camera", "nodes")}
        spacing, near, max_level = z["nodes.layout"]
        layout = NodeLayout(float(spacing), float(near), z["nodes.viewpoints"], int(max_level))
        nodes = Nodes(layout, z["nodes.keys"], z["nodes.position"], z["nodes.normal"], z["nodes.area"])
        return Prepared(views["envmap"], views["camera"], nodes, z["nodes.albedo"], z["nodes.measured"],
                        z["nodes.sun_visibility"], transfers, z["sky_bins"], z["sky_bins_seen"], z["sun_dir_capture"],
                        z["sun_irradiance"], record["sun_irradiance_source"], record.get("info", {}),
                        camera_rotation=z["camera_rotation"] if "camera_rotation" in z else None)


def cache_is_current(cache_dir: Path, key: str) -> bool:
    """True when ``cache_dir`` holds a complete cache made from the same inputs."""
    try:
        record = json.loads((cache_dir / "prepare.json").read_text())
    except (OSError, ValueError):
        return False
    if record.get("cache_key") != key:
        return False
    needed = [cache_dir / "cache" / "prepared.npz"]
    needed += [cache_dir / "maps" / f"{v}_{n}.exr" for v in ("envmap", "camera") for n in MAP_NAMES]
    return all(p.is_file() for p in needed)


def prepare(scene: Scene, *, cache_dir: Path | None = None, force: bool = False,
            progress: bool = True, report: bool = True) -> tuple[Prepared, bool]:
    """The offline stage with its cache: reuse ``cache_dir`` when current, else compute and write it.

    With ``[camera] refine_pose``, ``scene.camera.camera`` is replaced by the refined camera (the one
    the maps were made with), so that every later stage projects with it.

    Returns
    -------
    prepared : Prepared
    reused : bool
        True when the cache was current and nothing was computed.
    """
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(scene)
    key = cache_key(scene)
    if not force and cache_is_current(cache_dir, key):
        prep = load_prepared(cache_dir)
        scene.camera.camera = camera_of(scene, prep)
        return prep, True
    steps = Steps(enabled=progress)
    prep = run_prepare(scene, steps=steps)
    scene.camera.camera = camera_of(scene, prep)
    seconds = dict(steps.seconds)
    seconds["total"] = round(sum(steps.seconds.values()), 4)
    if report:
        from .report import prepare_report

        with steps.step("report"):
            prepare_report(scene, prep, cache_dir / "report")
        seconds["report"] = steps.seconds["report"]
    save_prepared(prep, cache_dir, key, seconds)
    return prep, False
