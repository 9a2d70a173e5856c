"""Speed benchmarks (``sunlit bench``): median of repeats, with a baseline in the same run.

``bench prepare``: the offline stage on a synthetic site of about 200k
triangles, a 1024x512 panorama and a 640x480 camera with 128 sky rays,
GI transfer cache included (target <= 60 s on 2 cores); and the ray-casting
layer's throughput on all cores against one thread (the baseline).
"""

from __future__ import annotations

import json
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def synthetic_site(folder: Path, *, pano_height: int = 512, width: int = 640, height: int = 480,
                   target_triangles: int = 200_000, sky_rays: int = 128) -> Path:
    """Write a benchmark scene bundle into ``folder`` and return it.

    The site: a subdivided ground, a street of boxes and a dense sphere (a
    statue-like object) that brings the count to ``target_triangles``. The
    panorama is shaded with a simple sun and sky (only its size matters here).
    """
    import trimesh

    from .conventions import equirect_directions, sun_vector
    from .geometry import RayCaster, cast_view, sun_visibility
    from .io.images import write_exr, write_png
    from .io.meshes import Mesh, save_mesh

    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    ground = trimesh.creation.box(extents=[160.0, 160.0, 0.2])
    ground = ground.subdivide_to_size(4.0)
    ground.apply_translation([0, 0, -0.1])
    parts.append(ground)
    rng = np.random.default_rng(3)
    for i in range(14):
        ext = rng.uniform([4, 4, 3], [9, 9, 14])
        centre = [(-28 + 9 * (i % 7)), (14 if i < 7 else -14), ext[2] / 2]
        b = trimesh.creation.box(extents=ext).subdivide_to_size(1.5)
        b.apply_translation(centre)
        parts.append(b)
    # statue-like dense spheres bring the count up to the target
    count = sum(len(p.faces) for p in parts)
    k = 0
    while count < target_triangles:
        sub = 5 if target_triangles - count >= 20480 else max(1, int(np.log(max(target_triangles - count, 80) / 20) / np.log(4)))
        sphere = trimesh.creation.icosphere(subdivisions=sub, radius=1.0)
        sphere.apply_translation([2.0 + 3.0 * (k % 4), 4.0 + 3.0 * (k // 4), 1.0])
        parts.append(sphere)
        count += len(sphere.faces)
        k += 1
    mesh = trimesh.util.concatenate(parts)
    save_mesh(folder / "geometry.ply", Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)))
    # a panorama: sky gradient, surfaces lit by sun + constant sky, sun clipped
    caster = RayCaster(mesh.vertices, mesh.faces)
    capture = np.array([0.0, 0.0, 1.6])
    dirs = equirect_directions(pano_height)
    pos, nrm, depth = cast_view(caster, capture, dirs)
    sun = sun_vector(220.0, 45.0)
    surface = np.isfinite(depth)
    s = np.zeros(surface.shape, np.float32)
    s[surface] = sun_visibility(caster, pos[surface], nrm[surface], sun)
    sky = (0.08 + 0.1 * np.clip(1 - dirs[..., 2], 0, 1))[..., None] * np.array([0.8, 0.9, 1.2])
    shade = 0.4 / np.pi * (3.0 * s * np.clip(np.nan_to_num(nrm) @ sun, 0, None) + 0.35)
    pano = np.where(surface[..., None], shade[..., None] * np.ones(3), sky).astype(np.float32)
    pano[dirs @ sun > np.cos(np.radians(2.0))] = 5.0
    write_exr(folder / "envmap.exr", pano)
    write_png(folder / "frame.png", np.full((height, width, 3), 0.5, np.float32))
    (folder / "frames.csv").write_text("file,time\nframe.png,2024-06-01T14:00:00+02:00\n")
    (folder / "scene.toml").write_text(f"""[site]
latitude = 52.0
longitude = 5.0
timezone = "Europe/Amsterdam"
[geometry]
mesh = "geometry.ply"
[envmap]
image = "envmap.exr"
position = [0.0, 0.0, 1.6]
captured_at = "2024-06-01T14:00:00+02:00"
[camera]
width = {width}
height = {height}
fov_deg = 60.0
position = [-6.0, -12.0, 4.0]
look_at = [2.0, 4.0, 1.0]
[frames]
images = "frame.png"
timestamps = "frames.csv"
[prepare]
sky_rays = {sky_rays}
""")
    return folder


def ray_throughput(mesh_vertices, mesh_faces, *, n_rays: int = 2_000_000, repeats: int = 3) -> dict:
    """Rays per second of ``RayCaster.cast`` (all cores) and of one thread (the baseline)."""
    import open3d as o3d

    from .geometry import RayCaster

    caster = RayCaster(mesh_vertices, mesh_faces)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n_rays, 3)).astype(np.float32)
    d[:, 2] = np.abs(d[:, 2]) * 0.3 - 0.1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.tile(np.array([0.0, 0.0, 1.6], np.float32), (n_rays, 1))
    rays = o3d.core.Tensor(np.hstack([o, d]))
    out = {}
    for name, threads in (("all_cores", 0), ("one_thread_baseline", 1)):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            caster.scene.cast_rays(rays, nthreads=threads)["t_hit"].numpy()
            times.append(time.perf_counter() - t0)
        out[name] = {"median_s": statistics.median(times), "rays_per_s": n_rays / statistics.median(times)}
    t0 = time.perf_counter()
    hits = caster.cast(o, d)
    out["cast_wrapper_rays_per_s"] = n_rays / (time.perf_counter() - t0)
    out["hit_fraction"] = float(hits.hit.mean())
    out["speedup"] = out["one_thread_baseline"]["median_s"] / out["all_cores"]["median_s"]
    return out


def bench_prepare(*, repeats: int = 3, out: Path | None = None, small: bool = False) -> int:
    from .prepare import prepare
    from .scene import load_scene

    config = (dict(pano_height=128, width=160, height=120, target_triangles=20_000, sky_rays=32) if small
              else dict(pano_height=512, width=640, height=480, target_triangles=200_000, sky_rays=128))
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-") as tmp:
        folder = synthetic_site(Path(tmp) / "site", **config)
        scene = load_scene(folder)
        print(f"benchmark site: {len(scene.mesh.faces)} triangles, panorama "
              f"{2 * config['pano_height']}x{config['pano_height']}, camera {config['width']}x{config['height']}, "
              f"{config['sky_rays']} sky rays")
        rays = ray_throughput(scene.mesh.vertices, scene.mesh.faces, repeats=repeats,
                              n_rays=200_000 if small else 2_000_000)
        print(f"ray casting: {rays['all_cores']['rays_per_s'] / 1e6:.2f} M rays/s on all cores, "
              f"{rays['one_thread_baseline']['rays_per_s'] / 1e6:.2f} M rays/s on one thread "
              f"(x{rays['speedup']:.2f}); through RayCaster.cast {rays['cast_wrapper_rays_per_s'] / 1e6:.2f} M rays/s")
        totals, last = [], None
        prepare_repeats = max(1, repeats if small else min(repeats, 3))
        for k in range(prepare_repeats):
            t0 = time.perf_counter()
            prep, _ = prepare(scene, cache_dir=Path(tmp) / f"cache{k}", force=True, progress=False, report=False)
            totals.append(time.perf_counter() - t0)
            last = json.loads((Path(tmp) / f"cache{k}" / "prepare.json").read_text())
            print(f"  prepare run {k + 1}/{prepare_repeats}: {totals[-1]:.1f} s")
        median = statistics.median(totals)
        print(f"prepare: median {median:.1f} s over {len(totals)} run(s) (target <= 60 s); "
              f"{prep.info['rays_cast'] / 1e6:.1f} M rays, {prep.info['rays_cast'] / median / 1e6:.2f} M rays/s overall")
        for step, sec in last["seconds"].items():
            print(f"    {step:<30} {sec:7.2f} s")
    result = {"benchmark": "prepare", "config": config, "triangles": int(len(scene.mesh.faces)),
              "prepare_seconds": totals, "prepare_median_s": median, "steps_last_run": last["seconds"],
              "rays_cast": prep.info["rays_cast"], "ray_casting": rays, "machine": platform.platform(),
              "cpus": __import__("os").cpu_count()}
    if out is not None:
        from .io.atomic import write_text

        write_text(out, json.dumps(result, indent=2) + "\n")
        print(f"results written to {out}")
    return 0
