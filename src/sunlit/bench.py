"""Speed benchmarks (``sunlit bench``): median of repeats, with a baseline in the same run.

``bench prepare``: the offline stage on a synthetic site of about 200k
triangles, a 1024x512 panorama and a 640x480 camera with 128 sky rays,
GI transfer cache included (target <= 60 s on 2 cores); and the ray-casting
layer's throughput on all cores against one thread (the baseline).
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .conventions import equirect_directions
from .estimate import solve_light
from .geometry import RayCaster, cast_view, sun_visibility
from .io.atomic import write_text
from .io.images import ToneCurve, read_hdr, read_ldr_codes, read_mask, write_exr, write_png
from .io.meshes import Mesh, load_mesh, save_mesh
from .lighting import SKY_BASIS_WINDOW, LightModel, SunState
from .pipeline import Runner, frame_source, make_estimator, make_light, make_stabilizer, replace_camera_flags
from .prepare import prepare
from .scene import bundled_scene, load_scene
from .solar import sun_direction

SITE_LATITUDE, SITE_LONGITUDE = 52.0, 5.0
SITE_CAPTURE = np.array([0.0, 0.0, 1.6])           # the panorama's capture point, ENU metres
SITE_CAPTURED_AT = "2024-06-01T14:00:00+02:00"


def _site_mesh(target_triangles: int):
    """A subdivided ground, a street of boxes, and dense spheres (statue-like) up to ``target_triangles``."""
    import trimesh   # heavy, and only the benchmark site is built with it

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
    return trimesh.util.concatenate(parts)


def _site_panorama(vertices: NDArray, faces: NDArray, pano_height: int) -> NDArray[np.float32]:
    """The panorama at :data:`SITE_CAPTURE`: a sky gradient, surfaces lit by the sun and a constant sky,
    the sun (where the solar model puts it at :data:`SITE_CAPTURED_AT`) clipped."""
    caster = RayCaster(vertices, faces)
    dirs = equirect_directions(pano_height)
    pos, nrm, depth = cast_view(caster, SITE_CAPTURE, dirs)
    sun = sun_direction([SITE_CAPTURED_AT], SITE_LATITUDE, SITE_LONGITUDE)[0]
    surface = np.isfinite(depth)
    s = np.zeros(surface.shape, np.float32)
    s[surface] = sun_visibility(caster, pos[surface], nrm[surface], sun)
    sky = (0.08 + 0.1 * np.clip(1 - dirs[..., 2], 0, 1))[..., None] * np.array([0.8, 0.9, 1.2])
    shade = 0.4 / np.pi * (3.0 * s * np.clip(np.nan_to_num(nrm) @ sun, 0, None) + 0.35)
    pano = np.where(surface[..., None], shade[..., None] * np.ones(3), sky).astype(np.float32)
    pano[dirs @ sun > np.cos(np.radians(2.0))] = 5.0
    return pano


def _site_toml(width: int, height: int, sky_rays: int) -> str:
    capture = ", ".join(f"{x:.1f}" for x in SITE_CAPTURE)
    return f"""[site]
latitude = {SITE_LATITUDE}
longitude = {SITE_LONGITUDE}
timezone = "Europe/Amsterdam"
[geometry]
mesh = "geometry.ply"
[envmap]
image = "envmap.exr"
position = [{capture}]
captured_at = "{SITE_CAPTURED_AT}"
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
"""


def synthetic_site(folder: Path, *, pano_height: int = 512, width: int = 640, height: int = 480,
                   target_triangles: int = 200_000, sky_rays: int = 128) -> Path:
    """Write a benchmark scene bundle into ``folder`` and return it.

    The site: a subdivided ground, a street of boxes and a dense sphere (a
    statue-like object) that brings the count to ``target_triangles``. The
    panorama is shaded with a simple sun and sky, the sun where the solar
    model puts it at the capture time, so that ``prepare`` measures the
    sun's strength from the shadows as it would on a capture.
    """
    folder.mkdir(parents=True, exist_ok=True)
    mesh = _site_mesh(target_triangles)
    save_mesh(folder / "geometry.ply", Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)))
    write_exr(folder / "envmap.exr", _site_panorama(mesh.vertices, mesh.faces, pano_height))
    write_png(folder / "frame.png", np.full((height, width, 3), 0.5, np.float32))
    (folder / "frames.csv").write_text(f"file,time\nframe.png,{SITE_CAPTURED_AT}\n")
    (folder / "scene.toml").write_text(_site_toml(width, height, sky_rays))
    return folder


def ray_throughput(mesh_vertices: NDArray, mesh_faces: NDArray, *, n_rays: int = 2_000_000, repeats: int = 3) -> dict:
    """Rays per second of Open3D's ray casting on all cores and on one thread (the baseline), and through
    ``RayCaster.cast``."""
    import open3d as o3d   # heavy: only this benchmark builds its own tensor of rays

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
    """The offline stage on the synthetic site (median over runs, seconds per step), and the ray-casting
    throughput (:func:`ray_throughput`)."""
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
              "cpus": os.cpu_count()}
    _write_result(result, out)
    return 0


def _model_frame(prep, state: SunState) -> NDArray[np.float32]:
    """The camera's linear light from the model itself: known ``Pa``, ``Pd`` at the sun of ``state``,
    exposed so that ~2 % of the surface saturates (at 2.5x this exposure two thirds would)."""
    pa, pd = np.array([0.04, 0.048, 0.064], np.float32), np.array([0.4, 0.384, 0.352], np.float32)
    surface = np.isfinite(prep.camera.depth)
    h, w = surface.shape
    irr = state.camera.at(pa, pd)
    lin = np.zeros((h, w, 3), np.float32)
    lin[surface] = np.nan_to_num(prep.camera.albedo[surface]) / np.pi * irr
    return lin


def _time_estimates(est, lin: NDArray, sun: SunState, srgb: ToneCurve, n_frames: int
                    ) -> tuple[list[float], list[float], list[int], NDArray[np.float32]]:
    """Seconds per frame that passes the test, per frame that re-derives, and the samples each derivation used.

    First frames where the sun has not moved past the tolerance; then frames that must re-derive: the
    exposure (of the linear light) jumps by a fifth every frame, unknown to sunlit, and stays below
    saturation, so that each derivation has its 2000 samples; each frame is made just before it is timed,
    as a decoder's output would be. Returns the steady frame's codes too.
    """
    codes = (np.rint(srgb.encode(lin) * 255.0) / 255.0).astype(np.float32)
    est.process(codes, sun)    # warm up
    test_only, derive, used = [], [], []
    for _ in range(n_frames):
        t = time.perf_counter()
        rec = est.process(codes, sun)
        (derive if rec.updated != "none" else test_only).append(time.perf_counter() - t)
    for k in range(n_frames):
        c = (np.rint(srgb.encode(lin * (0.95 if k % 2 else 0.8)) * 255.0) / 255.0).astype(np.float32)
        t = time.perf_counter()
        rec = est.process(c, sun)
        if rec.updated != "none":
            derive.append(time.perf_counter() - t)
            used.append(rec.samples_lit + rec.samples_shadow)
        else:
            test_only.append(time.perf_counter() - t)
    return test_only, derive, used, codes


def _time_full_lsq(est, codes: NDArray, repeats: int) -> list[float]:
    """The baseline: a plain least-squares solve over every accepted pixel of the frame (no sampling)."""
    base = []
    pool = est.samples
    all_idx = np.arange(len(pool))
    for _ in range(max(3, repeats)):
        t = time.perf_counter()
        got = pool.accept(codes.reshape(-1, 3), all_idx, 1.0)
        sel = all_idx[got.ok]
        coef = pool.coefficients(sel)
        solve_light(got.linear[got.ok], pool.albedo[sel], coef[:, 0:3], coef[:, 3:6], robust=False)
        base.append(time.perf_counter() - t)
    return base


def _time_sun_moves(est, light: LightModel, scene, t0, repeats: int) -> list[float]:
    """Sun-move updates (the camera's sun state: sun visibility and the transfer terms b_a, b_d; the
    estimator's kappa), a sun 2 minutes apart."""
    moves = []
    times = [t0.replace(minute=(t0.minute + 2 * (k + 1)) % 60) for k in range(max(3, repeats))]
    suns = sun_direction(times, scene.site.latitude, scene.site.longitude, scene.site.elevation_m)
    for s in suns:
        t = time.perf_counter()
        est.update_sun(light.sun_state(s, nodes=False))
        moves.append(time.perf_counter() - t)
    return moves


def _medians_ms(series: dict[str, list[float]]) -> dict[str, float]:
    """Median of each series of seconds, in milliseconds (NaN for an empty one)."""
    return {k: (statistics.median(v) * 1e3 if v else float("nan")) for k, v in series.items()}


def _write_result(result: dict, out: Path | None) -> None:
    if out is not None:
        write_text(out, json.dumps(result, indent=2) + "\n")
        print(f"results written to {out}")


def bench_estimate(*, repeats: int = 3, out: Path | None = None, small: bool = False) -> int:
    """Per-frame estimation at 640x480 (masks at the samples, test, derivation), and the sun-move update.

    Frames are made in memory by sunlit's own forward model (speed only; the
    accuracy is measured against Mitsuba by ``sunlit eval``), so decoding is
    excluded. Baseline in the same run: a plain least-squares solve over every
    accepted pixel of the frame (no sampling), as a full-image estimator would do.
    """
    config = (dict(pano_height=128, width=160, height=120, target_triangles=20_000, sky_rays=32) if small
              else dict(pano_height=256, width=640, height=480, target_triangles=200_000, sky_rays=128))
    n_frames = 10 if small else 40
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-") as tmp:
        folder = synthetic_site(Path(tmp) / "site", **config)
        scene = load_scene(folder)
        print(f"benchmark site: {len(scene.mesh.faces)} triangles, camera {config['width']}x{config['height']}, "
              f"{config['sky_rays']} sky rays; preparing (not timed) ...", flush=True)
        prep, _ = prepare(scene, cache_dir=Path(tmp) / "cache", progress=False, report=False)
        t0 = scene.frames.frames[0].time
        sun = sun_direction([t0], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
        light = make_light(scene, prep, RayCaster(scene.mesh.vertices, scene.mesh.faces), scene.estimation.model)
        est = make_estimator(scene, prep, light)
        opts = est.opts
        state = light.sun_state(sun, nodes=False)       # an estimate alone: no node radiance
        est.update_sun(state)
        srgb = ToneCurve("srgb")
        test_only, derive, used, codes = _time_estimates(est, _model_frame(prep, state), state, srgb, n_frames)
        base = _time_full_lsq(est, codes, repeats)
        moves = _time_sun_moves(est, light, scene, t0, repeats)
    med = _medians_ms({"test_only_ms": test_only, "derivation_ms": derive, "baseline_full_lsq_ms": base,
                       "sun_move_ms": moves})
    print(f"estimate per frame at {config['width']}x{config['height']} (decoding excluded), median over frames:")
    print(f"  test passes, no derivation : {med['test_only_ms']:7.2f} ms  ({len(test_only)} frames)")
    print(f"  test fails, derivation     : {med['derivation_ms']:7.2f} ms  ({len(derive)} frames; target <= 5 ms)")
    if used:
        print(f"    samples in a derivation: {opts.derivation_samples} drawn, median {statistics.median(used):.0f} "
              f"used after Delta and the region pass")
    print(f"  baseline: plain LSQ over all accepted pixels: {med['baseline_full_lsq_ms']:7.2f} ms")
    print(f"sun-move update (sun visibility, kappa, b_a, b_d): {med['sun_move_ms']:7.1f} ms "
          f"({len(moves)} updates; target <= 500 ms)")
    result = {"benchmark": "estimate", "config": config, "medians": med, "frames": {"test_only": len(test_only),
              "derivation": len(derive)}, "derivation_samples": opts.derivation_samples,
              "derivation_samples_used_median": statistics.median(used) if used else None,
              "machine": platform.platform(), "cpus": os.cpu_count()}
    _write_result(result, out)
    return 0


def _courtyard_at(folder: Path, width: int, pano_height: int, height: int | None = None) -> Path:
    """A copy of the bundled courtyard with its frames, camera and panorama resampled to the given size.

    The frames are scaled to ``width`` at the courtyard's 4:3; another ``height`` (16:9, say) is a centred
    crop of that, with the camera given as the same focal length and a centred principal point, so the
    model still lines up with the frames."""
    import cv2   # heavy: imported where used (ARCHITECTURE.md)

    src = bundled_scene()
    shutil.copytree(src, folder, ignore=shutil.ignore_patterns(".sunlit", "truth"))
    full = width * 3 // 4
    height = full if height is None else height
    if not 0 < height <= full:
        raise ValueError(f"height {height}: at most {full} (a crop of the courtyard's 4:3 at width {width})")
    top = (full - height) // 2
    for f in sorted((folder / "frames").glob("*.png")):
        codes = cv2.resize(read_ldr_codes(f), (width, full), interpolation=cv2.INTER_LINEAR)[top:top + height]
        write_png(f, np.rint(codes * 255).astype(np.uint8))
    mask = read_mask(folder / "camera_diffuse.png").astype(np.float32)
    write_png(folder / "camera_diffuse.png",
              cv2.resize(mask, (width, full), interpolation=cv2.INTER_NEAREST)[top:top + height])
    pano = read_hdr(folder / "envmap.exr")
    write_exr(folder / "envmap.exr", cv2.resize(pano, (2 * pano_height, pano_height), interpolation=cv2.INTER_LINEAR))
    emask = read_mask(folder / "envmap_diffuse.png").astype(np.float32)
    write_png(folder / "envmap_diffuse.png", cv2.resize(emask, (2 * pano_height, pano_height),
                                                        interpolation=cv2.INTER_NEAREST))
    toml = (folder / "scene.toml").read_text()
    toml = toml.replace("width = 320", f"width = {width}").replace("height = 240", f"height = {height}")
    if height != full:                       # the same camera, cropped: its focal length and a centred centre
        fov = float(load_scene(src).raw["camera"]["fov_deg"])
        fx = float(width / 2 / np.tan(np.radians(fov) / 2))
        toml = toml.replace(f"fov_deg = {fov}", f"fx = {fx!r}\nfy = {fx!r}\ncx = {width / 2!r}\ncy = {height / 2!r}")
    toml = "\n".join(line for line in toml.splitlines() if not line.startswith("[truth]") and "truth.json" not in line)
    (folder / "scene.toml").write_text(toml + "\n")
    return folder


def kept_courtyard(base: Path, width: int, height: int, pano_height: int, *, frames: int | None = None) -> Path:
    """The courtyard at ``width`` x ``height`` under ``base`` (a ``--keep`` folder, or a scratch one), made
    unless it is there already; ``frames``: its sequence cut into that many
    (:func:`sunlit.bench_batch.long_sequence`)."""
    folder = Path(base) / (f"courtyard_{width}x{height}" + (f"_{frames}" if frames else ""))
    if not (folder / "scene.toml").is_file():
        _courtyard_at(folder, width, pano_height, height)
        if frames:
            from .bench_batch import long_sequence

            long_sequence(folder, frames)
    return folder


def path_tracer_seconds(width: int, height: int, spp: int = 256) -> dict | None:
    """Time the fixture renderer (Mitsuba 3) on the courtyard frame 0 with the statue, at this size."""
    tools = bundled_scene().parent.parent / "tools"
    if not (tools / "render_fixture.py").is_file():
        return None
    try:
        sys.path.insert(0, str(tools))
        import fixture_scene
        import mitsuba_setup
        import render_fixture as rf
    except Exception as exc:   # mitsuba missing: the comparison is skipped, not the benchmark
        return {"skipped": str(exc)}
    mi = mitsuba_setup.init()
    fs = rf.default_frames(36)[0]
    s = rf.SITE
    sdir = sun_direction([fs.time], s["latitude"], s["longitude"], s["elevation_m"])[0]
    cam = rf.CAMERA
    sensor = mitsuba_setup.perspective_sensor(mi, cam["position"], cam["look_at"], cam["up"], width, height,
                                              cam["fov_deg"], 32)
    with tempfile.TemporaryDirectory(prefix="sunlit-mitsuba-") as tmp:
        scene = rf.build_scene(mi, fixture_scene.courtyard(), fixture_scene.textures(),
                               rf.sky_bitmap(fixture_scene.Sky(), sdir), sdir, rf.SUN_IRRADIANCE, sensor,
                               workdir=Path(tmp), statue=True)
        t = time.perf_counter()
        mitsuba_setup.render(mi, scene, spp)
        seconds = time.perf_counter() - t
    return {"seconds": seconds, "spp": spp, "variant": mi.variant(), "size": [width, height]}


def _subdivide_site(folder: Path, triangles: int) -> int:
    """Split the bundle's long site edges until the mesh has about ``triangles`` (the nearest count of a
    dozen tries: edges split in halves): the same surfaces in more triangles, as a photogrammetry mesh of
    the site would give them. Returns the count."""
    import trimesh   # heavy, and only benchmark sites are built with it

    mesh = load_mesh(folder / "geometry.ply")
    edge = float(np.sqrt(2.0 * mesh.face_areas().sum() / triangles))
    best = None
    for _ in range(12):
        v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=edge, max_iter=40)
        if best is None or abs(np.log(len(f) / triangles)) < abs(np.log(len(best[1]) / triangles)):
            best = v, f
        if abs(len(f) / triangles - 1.0) <= 0.05:
            break
        edge *= float(np.sqrt(len(f) / triangles)) ** (0.5 if len(f) < triangles else 1.0)
    save_mesh(folder / "geometry.ply", Mesh(np.asarray(best[0]), np.asarray(best[1], dtype=np.int64)))
    return len(best[1])


def _peak_rss_mb() -> float:
    """This process's peak resident memory so far, MB."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _steady_frames(runner, frame, codes: NDArray, sun: NDArray, n_frames: int) -> list[tuple[float, bool]]:
    """(seconds, re-derived) per frame at the sun of ``frame``; every fourth frame the exposure jumps: a
    re-derivation."""
    out = []
    for k in range(n_frames):
        c = (np.rint(np.clip(codes * (1.3 if k % 8 == 3 else 0.8), 0, 1) * 255) / 255
             ).astype(np.float32) if k % 4 == 3 else codes
        t = time.perf_counter()
        rec, _ = runner.process(frame, c, sun, reconstruction=False)
        out.append((time.perf_counter() - t, rec.updated != "none"))
    return out


def _time_run_sun_moves(runner, frames, codes: list[NDArray], suns: NDArray, repeats: int
                        ) -> tuple[list[float], list[float]]:
    """Seconds of the sequence's sun-move frames (the sun moves ~0.8 degrees between them), and of the sun
    moves that start a new sky basis (once per ``SKY_BASIS_WINDOW`` anticipated suns)."""
    moves, rebases = [], []
    n_moves = max(3, repeats * 2)
    for k in range(1, min(len(frames), 1 + n_moves)):
        t = time.perf_counter()
        rec, _ = runner.process(frames[k], codes[k], suns[k], reconstruction=False)
        moves.append(time.perf_counter() - t)
        assert rec.sun_update
    for k in range(1 + n_moves, min(len(frames), 1 + n_moves + max(2, repeats))):
        runner.light.anticipate(suns)          # forgets the basis: the next move builds one
        t = time.perf_counter()
        rec, _ = runner.process(frames[k], codes[k], suns[k], reconstruction=False)
        rebases.append(time.perf_counter() - t)
    return moves, rebases


def _time_relight(runner, sun: NDArray, repeats: int) -> list[float]:
    """Seconds per re-lighting of the panorama for display."""
    rl = runner.relighter
    rl.update_sun(runner.sun.at(sun))
    buf = np.empty(rl.maps.ambient.shape, np.float32)
    pa, pd = np.array([0.1, 0.12, 0.16]), np.array([1.0, 0.96, 0.88])
    relight = []
    for _ in range(max(20, 10 * repeats)):
        t = time.perf_counter()
        rl.relight(pa, pd, out=buf)
        relight.append(time.perf_counter() - t)
    return relight


def _print_run(med: dict[str, float], counts: dict[str, int], cam, pano_h: int, on_screen: int, per_move: float,
               setup_s: float, pt: dict | None) -> None:
    print(f"sunlit run per frame at {cam.width}x{cam.height}, object on {on_screen} pixels "
          "(decoding/encoding excluded), medians:")
    print(f"  sun not moved (estimate + probes + shading + composite): {med['steady_ms']:7.2f} ms "
          f"({counts['steady']} frames; target <= 16 ms)")
    print(f"    of which test passes: {med['test_only_ms']:.2f} ms ({counts['test_only']}), "
          f"re-derivation: {med['derivation_ms']:.2f} ms ({counts['derivation']})")
    print(f"  the same with [camera] stabilize on: {med['steady_stabilized_ms']:7.2f} ms "
          f"({counts['stabilized']} frames; target <= 16 ms)")
    print(f"  sun-move frames (visibility, b_a, b_d, probe sets, shadows): {med['sun_move_ms']:7.1f} ms "
          f"({counts['sun_move']} frames; target <= 300 ms)")
    print(f"    about one sun move in {SKY_BASIS_WINDOW} also builds a new sky basis: "
          f"{med['sun_move_new_basis_ms']:.1f} ms ({counts['sun_move_new_basis']} frames); spread over a sequence "
          f"{per_move:.1f} ms per sun move")
    print(f"  re-lighting the {2 * pano_h}x{pano_h} panorama: {med['relight_ms']:7.2f} ms (target <= 8 ms)")
    print(f"  set-up (the prepared cache read, probes, object pixels, occlusion; once): {setup_s:.1f} s")
    if pt and "seconds" in pt:
        print(f"  baseline: path tracer (Mitsuba {pt['variant']}, {pt['spp']} spp) on the same frame and size: "
              f"{pt['seconds']:.1f} s = {pt['seconds'] * 1e3 / med['steady_ms']:.0f}x sunlit's steady frame")
    elif pt:
        print(f"  path tracer comparison skipped: {pt['skipped']}")


def bench_run(*, repeats: int = 3, out: Path | None = None, small: bool = False,
              path_tracer: bool = True, size: tuple[int, int] | None = None, triangles: int | None = None) -> int:
    """The per-frame loop of ``sunlit run``: estimate, probe update, shading, compositing.

    On the bundled courtyard resampled to 640x480 (panorama 1024x512) with its
    statue on screen; frames decoded beforehand (decoding and encoding
    excluded). Frames where the sun has not moved past the tolerance (every
    fourth with an exposure jump that forces a re-derivation, and the frame
    after it) and frames with a
    sun-move update are reported apart; re-lighting the panorama for display;
    and, as the comparison, the path tracer's time for the same frame at the
    same resolution (the fixture renderer, Mitsuba 3, 256 samples per pixel). ``size``: another frame
    size (``sunlit bench run --size 1920x1080``; not 4:3, a centred crop of the 4:3 frames). ``triangles``:
    the site's mesh split into about that many (``--triangles 1000000``: the same surfaces), its prepare
    timed apart.
    """
    width, pano_h = (160, 64) if small else (640, 512)
    height = None
    if size is not None:
        width, height = size
    n_frames = 8 if small else max(20, 10 * repeats)
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-run-") as tmp:
        folder = _courtyard_at(Path(tmp) / "courtyard", width, pano_h, height)
        if triangles:
            _subdivide_site(folder, triangles)
        scene = load_scene(folder)
        cam = scene.camera.camera
        print(f"benchmark: courtyard at {cam.width}x{cam.height}, panorama {2 * pano_h}x{pano_h}, "
              f"{len(scene.mesh.faces)} scene + {sum(len(o.mesh.faces) for o in scene.objects)} object triangles; "
              "preparing ...", flush=True)
        t = time.perf_counter()
        prepare(scene, cache_dir=Path(tmp) / "cache", progress=False, report=False)
        prepared = {"prepare_s": time.perf_counter() - t,
                    "cache_mb": (Path(tmp) / "cache" / "cache" / "prepared.npz").stat().st_size / 1e6}
        t = time.perf_counter()
        runner = Runner(scene, cache_dir=Path(tmp) / "cache", progress=False)
        setup_s = time.perf_counter() - t
        frames, suns = scene.frames.frames, runner.suns
        codes = [c for _, c, _ in frame_source(scene)]     # decoded beforehand: not timed
        on_screen = int((runner.compositor.coverage > 0).sum()) if runner.compositor else 0
        runner.process(frames[0], codes[0], suns[0], reconstruction=False)   # steady frames: frame 0's sun
        timed = _steady_frames(runner, frames[0], codes[0], suns[0], n_frames)
        test_only = [s for s, derived in timed if not derived]
        derive = [s for s, derived in timed if derived]
        # the same steady frames with [camera] stabilize on (registration, warps in and out), in this run
        runner.stabilizer = make_stabilizer(replace_camera_flags(scene, stabilize=True), runner.prep, runner.light)
        stabilized = [s for s, _ in _steady_frames(runner, frames[0], codes[0], suns[0], n_frames)]
        runner.stabilizer = None
        moves, rebases = _time_run_sun_moves(runner, frames, codes, suns, repeats)
        relight = _time_relight(runner, suns[0], repeats)
    med = _medians_ms({"steady_ms": test_only + derive, "test_only_ms": test_only, "derivation_ms": derive,
                       "steady_stabilized_ms": stabilized, "sun_move_ms": moves, "sun_move_new_basis_ms": rebases,
                       "relight_ms": relight})
    per_move = ((SKY_BASIS_WINDOW - 1) * med["sun_move_ms"] + med["sun_move_new_basis_ms"]) / SKY_BASIS_WINDOW
    pt = path_tracer_seconds(cam.width, cam.height) if path_tracer else None
    counts = {"steady": len(test_only) + len(derive), "test_only": len(test_only), "derivation": len(derive),
              "stabilized": len(stabilized), "sun_move": len(moves), "sun_move_new_basis": len(rebases)}
    _print_run(med, counts, cam, pano_h, on_screen, per_move, setup_s, pt)
    print(f"  prepare: {prepared['prepare_s']:.1f} s, cache {prepared['cache_mb']:.1f} MB; "
          f"{len(scene.mesh.faces)} site triangles; peak memory {_peak_rss_mb():.0f} MB")
    result = {"benchmark": "run", "size": [cam.width, cam.height], "panorama": [2 * pano_h, pano_h],
              "triangles": len(scene.mesh.faces), **prepared, "peak_rss_mb": _peak_rss_mb(),
              "object_pixels": on_screen, "medians": med, "frames": {"test_only": len(test_only),
              "derivation": len(derive), "sun_move": len(moves), "sun_move_new_basis": len(rebases)},
              "sun_move_mean_over_a_basis_ms": per_move, "setup_s": setup_s, "path_tracer": pt,
              "machine": platform.platform(), "cpus": os.cpu_count()}
    _write_result(result, out)
    return 0


def bench_export(*, repeats: int = 3, out: Path | None = None, small: bool = False) -> int:
    """``sunlit export`` of all four formats, estimating the sequence itself, against ``sunlit run`` on
    the same frames, in the same run: the courtyard resampled to 640x480 (panorama 1024x512), its 36
    frames; each command timed whole as the CLI runs it (set-up included, the prepared cache not),
    alternately, median of repeats (SPEC §14's bar: export within 2x of run)."""
    from .export import FORMATS, export_sequence
    from .pipeline import run_run

    width, pano_h = (160, 64) if small else (640, 512)
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-export-") as tmp:
        folder = _courtyard_at(Path(tmp) / "courtyard", width, pano_h)
        scene = load_scene(folder)
        cam = scene.camera.camera
        cache = Path(tmp) / "cache"
        print(f"benchmark: sunlit run against sunlit export --format {','.join(FORMATS)}; courtyard at "
              f"{cam.width}x{cam.height}, panorama {2 * pano_h}x{pano_h}, {len(scene.frames.frames)} frames; "
              "preparing (not timed) ...", flush=True)
        Runner(scene, cache_dir=cache, progress=False)
        times: dict[str, list[float]] = {"run_s": [], "export_s": []}
        for r in range(repeats):
            t = time.perf_counter()
            run_run(scene, Path(tmp) / f"run{r}", cache_dir=cache, progress=False)
            times["run_s"].append(time.perf_counter() - t)
            t = time.perf_counter()
            export_sequence(scene, Path(tmp) / f"export{r}", list(FORMATS), cache_dir=cache, progress=False)
            times["export_s"].append(time.perf_counter() - t)
            print(f"  repeat {r + 1}: run {times['run_s'][-1]:.2f} s, export {times['export_s'][-1]:.2f} s", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratio = med["export_s"] / med["run_s"]
    print(f"  median: run {med['run_s']:.2f} s, export {med['export_s']:.2f} s: {ratio:.2f}x (bar: 2x)")
    _write_result({"benchmark": "export", "size": [cam.width, cam.height], "panorama": [2 * pano_h, pano_h],
                   "frames": len(scene.frames.frames), "formats": list(FORMATS), "seconds": times, "medians": med,
                   "export_over_run": ratio, "machine": platform.platform(), "cpus": os.cpu_count()}, out)
    return 0
