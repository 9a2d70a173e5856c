"""Render the courtyard ground-truth fixture with Mitsuba 3 as a sunlit scene bundle.

The bundle (SPEC §4) holds the geometry, an HDR panorama whose sun is clipped
the way a real capture clips it, PNG stills with timestamps, diffuse masks,
and ``truth.json`` with the true sun direction (NREL SPA, set here, not
Mitsuba's own solar model), ``direct`` and ``ambient`` per frame in camera
units, the true panorama albedo and the sun's irradiance at capture time.

Lighting: a ``directional`` emitter for the sun (its irradiance is the truth
``direct`` before exposure) and an ``envmap`` emitter holding an analytic CIE
clear sky (its cosine-weighted integral over the upper hemisphere is the
truth ``ambient``). Run ``python tools/render_fixture.py --help``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time as _time
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fixture_scene  # noqa: E402
import mitsuba_setup  # noqa: E402

from sunlit.conventions import equirect_directions, equirect_solid_angle  # noqa: E402
from sunlit.io.images import ToneCurve, write_exr, write_png  # noqa: E402
from sunlit.io.meshes import Mesh, save_mesh  # noqa: E402
from sunlit.solar import sun_direction  # noqa: E402

SITE = {"latitude": 57.0488, "longitude": 9.9217, "elevation_m": 10.0, "timezone": "Europe/Copenhagen"}
ENVMAP_POSITION = np.array([1.5, 6.0, 1.6])
CAPTURED_AT = "2005-05-27T16:30:00+02:00"
SUN_IRRADIANCE = np.array([3.0, 2.85, 2.6])   # sun irradiance at capture, panorama units
CLIP_LEVEL = 6.0                               # the capture's saturation radiance
CLIP_RADIUS_DEG = 3.0                          # sun disc plus glow that saturates
CAMERA = {"width": 320, "height": 240, "fov_deg": 62.0, "position": [10.0, 17.0, 4.5],
          "look_at": [-0.5, 3.0, 0.8], "up": [0.0, 0.0, 1.0]}
SKY_HEIGHT = 256


STATUE = {"position": [3.0, 10.0, 0.0], "rotation_deg": [0.0, 0.0, 20.0], "scale": 1.0,
          "albedo": [0.72, 0.70, 0.66]}   # the virtual object: in the bundle, rendered only into the composites

# a second site (``--layout plaza``): its own buildings, camera, capture point, statue and car lane
LAYOUTS = {
    "courtyard": {"parts": "courtyard", "camera": dict(CAMERA), "envmap_position": ENVMAP_POSITION.tolist(),
                  "statue": dict(STATUE), "car_y": 7.5},
    "plaza": {"parts": "plaza",
              "camera": {"width": 320, "height": 240, "fov_deg": 56.0, "position": [15.0, -15.0, 5.5],
                         "look_at": [-1.0, 5.0, 1.0], "up": [0.0, 0.0, 1.0]},
              "envmap_position": [0.5, -4.5, 1.6],
              "statue": {"position": [4.5, -5.0, 0.0], "rotation_deg": [0.0, 0.0, -35.0], "scale": 1.0,
                         "albedo": [0.62, 0.66, 0.70]},
              "car_y": -9.0},
}
CAR_Y = 7.5


def use_layout(name: str) -> list:
    """Set the module's camera, capture point, statue and car lane to layout ``name``; its parts."""
    global CAMERA, ENVMAP_POSITION, STATUE, CAR_Y
    layout = LAYOUTS[name]
    CAMERA, STATUE = dict(layout["camera"]), dict(layout["statue"])
    ENVMAP_POSITION, CAR_Y = np.array(layout["envmap_position"], float), float(layout["car_y"])
    return getattr(fixture_scene, layout["parts"])()


CAR_SIZE = np.array([4.4, 1.8, 1.45])          # a car-sized box, in neither the geometry nor the panorama
CAR_ALBEDO = [0.55, 0.07, 0.05]
AOV = {"type": "aov", "aovs": "alb:albedo"}    # the true albedo, Mitsuba's albedo AOV
BASE_GAIN = 0.7


@dataclass
class FrameSpec:
    time: datetime
    sun_scale: float = 1.0     # cloud: fraction of the sun's irradiance that gets through
    sky_scale: float = 1.0
    exposure_stops: float = 0.0
    car: tuple[float, float] | None = None   # (x, y) of the car's centre on the ground

    @property
    def exposure(self) -> float:
        """Linear camera gain: a base of 0.7 (lit plaster well below clipping) times 2^stops."""
        return float(BASE_GAIN * 2.0 ** self.exposure_stops)


def sky_bitmap(sky: fixture_scene.Sky, sun_dir: np.ndarray, height: int = SKY_HEIGHT) -> np.ndarray:
    return sky.radiance(equirect_directions(height), sun_dir)


def sky_irradiance(bitmap: np.ndarray) -> np.ndarray:
    """Cosine-weighted integral of a sky bitmap over the upper hemisphere (open horizontal ground)."""
    h = bitmap.shape[0]
    theta = np.pi * (np.arange(h) + 0.5) / h
    w = equirect_solid_angle(h) * np.clip(np.cos(theta), 0.0, None)
    return np.einsum("r,rck->k", w, bitmap.astype(np.float64))


def placed_statue() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The statue's world vertices, faces and smooth vertex normals, placed as the bundle says.

    Placement (SPEC §4): scaled, rotated about world x, then y, then z
    (extrinsic XYZ, R = Rz Ry Rx), moved to ``position``.
    """
    from scipy.spatial.transform import Rotation

    v, f = fixture_scene.statue()
    rot = Rotation.from_euler("xyz", STATUE["rotation_deg"], degrees=True).as_matrix()
    world = (STATUE["scale"] * v) @ rot.T + np.asarray(STATUE["position"])
    return world, f, Mesh(world, f).vertex_normals()


def build_scene(mi, parts, tex, sky_bmp, sun_dir, sun_irr, sensor, *, integrator=None, override=None, workdir: Path,
                car=None, statue: bool = False, statue_bsdf: dict | None = None):
    """A Mitsuba scene dict: every part as a PLY with UVs, textured diffuse or window BSDF."""
    scene = {"type": "scene", "integrator": integrator or {"type": "path", "max_depth": 8},
             "sensor": sensor,
             "sky": {"type": "envmap", "bitmap": mi.Bitmap(sky_bmp),
                     "to_world": mitsuba_setup.envmap_to_world(mi)}}
    if sun_irr is not None and np.any(np.asarray(sun_irr) > 0):
        scene["sun"] = {"type": "directional", "direction": (-np.asarray(sun_dir)).tolist(),
                        "irradiance": {"type": "rgb", "value": [float(x) for x in sun_irr]}}
    for part in parts:
        ply = workdir / f"{part.name}.ply"
        if not ply.exists():
            mitsuba_setup.write_ply_uv(ply, part.vertices, part.faces, part.uv)
        if override is not None:
            bsdf = override(part)
        elif part.material == "window":
            # a smooth mirror: the sun's caustic through it is a delta-delta path the path
            # tracer cannot sample (and sunlit does not model), so it stays out of the truth
            bsdf = {"type": "conductor", "material": "none",
                    "specular_reflectance": {"type": "rgb", "value": [0.35, 0.37, 0.4]}}
        else:
            bsdf = {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(tex[part.material]),
                                                      "raw": True, "filter_type": "bilinear", "wrap_mode": "repeat"}}
        scene[part.name] = {"type": "ply", "filename": str(ply), "face_normals": True, "bsdf": bsdf}
    if car is not None:
        scene["car"] = {"type": "cube", "to_world": mi.ScalarTransform4f().translate(
            [float(car[0]), float(car[1]), CAR_SIZE[2] / 2]).scale((CAR_SIZE / 2).tolist()),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": CAR_ALBEDO}}}
    if statue:
        ply = workdir / "statue_world.ply"
        if not ply.exists():
            v, f, n = placed_statue()
            mitsuba_setup.write_ply_uv(ply, v, f, normals=n)
        scene["statue"] = {"type": "ply", "filename": str(ply), "face_normals": False,
                           "bsdf": statue_bsdf or {"type": "diffuse",
                                                   "reflectance": {"type": "rgb", "value": STATUE["albedo"]}}}
    return scene


def window_override(part):
    value = [1.0, 1.0, 1.0] if part.material == "window" else [0.0, 0.0, 0.0]
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": value}}


def paint_sun(sky_bmp: np.ndarray, sun_dir: np.ndarray, sun_irr: np.ndarray, radius_deg: float = 0.2666
              ) -> np.ndarray:
    """The sky bitmap with the sun's disc in it, its radiance such that the disc's pixels give
    ``sun_irr`` on a surface facing it (the sky bitmap should resolve the disc: 2048 rows or more)."""
    h = sky_bmp.shape[0]
    dirs = equirect_directions(h)
    cos_to_sun = dirs @ sun_dir
    disc = cos_to_sun >= np.cos(np.radians(radius_deg))
    if not disc.any():
        disc = cos_to_sun >= cos_to_sun.max()
    omega = np.repeat(equirect_solid_angle(h)[:, None], 2 * h, axis=1)
    weight = float((omega[disc] * cos_to_sun[disc]).sum())
    out = sky_bmp.copy()
    out[disc] = np.asarray(sun_irr, dtype=np.float32) / weight
    return out


def clip_sun(pano: np.ndarray, sun_dir: np.ndarray) -> np.ndarray:
    """Saturate the sun's disc and glow and everything above the clip level, as a capture does."""
    dirs = equirect_directions(pano.shape[0])
    near_sun = dirs @ sun_dir > np.cos(np.radians(CLIP_RADIUS_DEG))
    out = np.minimum(pano, CLIP_LEVEL)
    out[near_sun] = CLIP_LEVEL
    return out


def render_panorama(mi, parts, tex, sky_bmp, sun_dir, sun_irr, position, height: int, spp: int, out: Path,
                    work: Path, *, clip: bool = True) -> None:
    """The capture at ``position``: ``envmap.exr`` (sun clipped as a capture clips it, unless ``clip``
    is False), ``envmap_diffuse.png`` and the true albedo ``truth/envmap_albedo.exr`` (0 on sky and windows)."""
    sensor = mitsuba_setup.panorama_sensor(position, height, 32)
    pano = mitsuba_setup.render(mi, build_scene(mi, parts, tex, sky_bmp, sun_dir, sun_irr, sensor, workdir=work),
                                spp)[..., :3]
    write_exr(out / "envmap.exr", clip_sun(pano, sun_dir) if clip else pano)
    albedo = mitsuba_setup.render(mi, build_scene(mi, parts, tex, sky_bmp, sun_dir, None, sensor, integrator=AOV,
                                                  workdir=work), 64)[..., :3]
    window = mitsuba_setup.render(mi, build_scene(mi, parts, tex, sky_bmp, sun_dir, None, sensor, integrator=AOV,
                                                  override=window_override, workdir=work), 64)[..., 0]
    pano_diffuse = window < 1e-6
    albedo[~pano_diffuse] = 0.0
    (out / "truth").mkdir(exist_ok=True)
    write_exr(out / "truth" / "envmap_albedo.exr", albedo)
    write_png(out / "envmap_diffuse.png", pano_diffuse.astype(np.float32))


# exposure in stops per frame: changes of up to one stop from frame to frame, within +-1 stop
EXPOSURE_STEPS = [0.0, 0.5, 0.5, -1.0, 0.0, -0.5, 1.0, 0.25, -0.75, 0.5]


def default_frames(n: int) -> list[FrameSpec]:
    """A sunny time-lapse from 13:00 to 15:00 with a cloud over the sun and a car passing by.

    With ``n >= 30``: frames 12-18 under a cloud (the sun at 25 % for five
    frames, 60 % on the edges, the sky at 90 %), frames 22-29 a car crossing
    the courtyard, exposure stepping by up to one stop between frames.
    """
    start = datetime.fromisoformat("2005-05-27T13:00:00+02:00")
    span = timedelta(hours=2)
    frames = []
    stops = 0.0
    for i in range(n):
        t = start + timedelta(seconds=round(span.total_seconds() * i / max(1, n - 1)))
        if n > 3:
            stops = float(np.clip(stops + EXPOSURE_STEPS[i % len(EXPOSURE_STEPS)], -1.0, 1.0)) if i else 0.0
        else:
            stops = 0.25 * ((i % 3) - 1)
        fs = FrameSpec(t, exposure_stops=stops)
        if n >= 30:
            if i in (12, 18):
                fs.sun_scale, fs.sky_scale = 0.6, 0.95
            elif 13 <= i <= 17:
                fs.sun_scale, fs.sky_scale = 0.25, 0.9
            if 22 <= i <= 29:
                fs.car = (-1.0 + 2.0 * (i - 22), CAR_Y)
        frames.append(fs)
    return frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path, help="bundle folder to (re)create")
    ap.add_argument("--pano-height", type=int, default=256)
    ap.add_argument("--pano-spp", type=int, default=1024)
    ap.add_argument("--frame-spp", type=int, default=256)
    ap.add_argument("--frames", type=int, default=36)
    ap.add_argument("--variant", default=None)
    ap.add_argument("--layout", choices=sorted(LAYOUTS), default="courtyard",
                    help="the site: the courtyard, or another one the code was not developed on")
    ap.add_argument("--texture-seed", type=int, default=7, help="the albedo textures' draw")
    ap.add_argument("--seed", type=int, default=0, help="the sampler's draw (every render's seeds offset by it)")
    ap.add_argument("--no-composites", action="store_true",
                    help="skip the truth composites (each frame again with the statue in place)")
    args = ap.parse_args(argv)
    t0 = _time.time()
    mi = mitsuba_setup.init(args.variant)
    out: Path = args.out
    if out.exists():
        shutil.rmtree(out)
    (out / "frames").mkdir(parents=True)
    (out / "truth").mkdir()
    work = out / ".mitsuba"
    work.mkdir()
    parts = use_layout(args.layout)
    mitsuba_setup.SEED_OFFSET = 104729 * args.seed
    tex = fixture_scene.textures(args.texture_seed)
    sky = fixture_scene.Sky()
    lat, lon, elev = SITE["latitude"], SITE["longitude"], SITE["elevation_m"]

    # geometry for sunlit: every part in one PLY, as stored (Z up)
    verts, faces, off = [], [], 0
    for p in parts:
        verts.append(p.vertices)
        faces.append(p.faces + off)
        off += len(p.vertices)
    save_mesh(out / "geometry.ply", Mesh(np.concatenate(verts), np.concatenate(faces)))
    sv, sf = fixture_scene.statue()
    save_mesh(out / "statue.ply", Mesh(sv, sf))   # the object as a user supplies it: at the origin, Z up

    # ---- panorama at capture time
    cap_sun = sun_direction([CAPTURED_AT], lat, lon, elev)[0]
    cap_sky = sky_bitmap(sky, cap_sun)
    ph = args.pano_height
    render_panorama(mi, parts, tex, cap_sky, cap_sun, SUN_IRRADIANCE, ENVMAP_POSITION, ph, args.pano_spp, out,
                    work)
    print(f"panorama {2 * ph}x{ph} done in {_time.time() - t0:.0f} s", flush=True)

    # ---- camera frames
    cam = CAMERA
    frames = default_frames(args.frames)
    sensor_c = mitsuba_setup.perspective_sensor(mi, cam["position"], cam["look_at"], cam["up"], cam["width"],
                                                cam["height"], cam["fov_deg"], 32)
    window_c = mitsuba_setup.render(mi, build_scene(mi, parts, tex, cap_sky, cap_sun, None, sensor_c, integrator=AOV,
                                                    override=window_override, workdir=work), 64)[..., 0]
    write_png(out / "camera_diffuse.png", (window_c < 1e-6).astype(np.float32))
    alb_c = mitsuba_setup.render(mi, build_scene(mi, parts, tex, cap_sky, cap_sun, None, sensor_c, integrator=AOV,
                                                 workdir=work), 64)[..., :3]
    alb_c[window_c >= 1e-6] = 0.0
    write_exr(out / "truth" / "camera_albedo.exr", alb_c)
    srgb = ToneCurve("srgb")
    truth_frames, rows, composites = [], ["file,time"], []
    for i, fs in enumerate(frames):
        tf = _time.time()
        sdir = sun_direction([fs.time], lat, lon, elev)[0]
        sky_bmp = sky_bitmap(sky, sdir) * fs.sky_scale
        e_sun = SUN_IRRADIANCE * fs.sun_scale
        radiance = mitsuba_setup.render(mi, build_scene(mi, parts, tex, sky_bmp, sdir, e_sun, sensor_c, workdir=work,
                                                        car=fs.car), args.frame_spp)[..., :3]
        codes = np.rint(srgb.encode(radiance * fs.exposure) * 255.0).astype(np.uint8)
        name = f"frames/{i:04d}.png"
        write_png(out / name, codes)
        rows.append(f"{name},{fs.time.isoformat()}")
        truth_frames.append({"file": name, "time": fs.time.isoformat(), "sun_direction": sdir.tolist(),
                             "direct": (fs.exposure * e_sun).tolist(),
                             "ambient": (fs.exposure * sky_irradiance(sky_bmp)).tolist(),
                             "exposure_stops": fs.exposure_stops, "sun_scale": fs.sun_scale,
                             "sky_scale": fs.sky_scale, "car": list(fs.car) if fs.car else None})
        if not args.no_composites:
            # the same frame, same seeds, with the statue in place: the composite's ground truth
            radiance = mitsuba_setup.render(mi, build_scene(mi, parts, tex, sky_bmp, sdir, e_sun, sensor_c,
                                                            workdir=work, car=fs.car, statue=True), args.frame_spp)[..., :3]
            comp = f"truth/composite/{i:04d}.png"
            (out / comp).parent.mkdir(exist_ok=True)
            write_png(out / comp, np.rint(srgb.encode(radiance * fs.exposure) * 255.0).astype(np.uint8))
            composites.append(comp)
        print(f"frame {i} ({fs.time.isoformat()}) in {_time.time() - tf:.0f} s", flush=True)
    (out / "frames.csv").write_text("\n".join(rows) + "\n")
    truth = {"frames": truth_frames, "envmap_albedo": "truth/envmap_albedo.exr",
             "camera_albedo": "truth/camera_albedo.exr",
             "envmap_sun_irradiance": SUN_IRRADIANCE.tolist(),
             "envmap_sky_irradiance": sky_irradiance(cap_sky).tolist(),
             "renderer": f"mitsuba {mi.__version__} {mi.variant()}",
             "pano_spp": args.pano_spp, "frame_spp": args.frame_spp}
    if composites:
        truth["composites"] = composites
    (out / "truth.json").write_text(json.dumps(truth, indent=1) + "\n")
    toml = f"""# Rendered by tools/render_fixture.py with Mitsuba 3 (see README.md beside this file).
[site]
latitude = {lat}
longitude = {lon}
elevation_m = {elev}
timezone = "{SITE['timezone']}"

[geometry]
mesh = "geometry.ply"

[envmap]
image = "envmap.exr"
position = {ENVMAP_POSITION.tolist()}
captured_at = "{CAPTURED_AT}"
diffuse_mask = "envmap_diffuse.png"

[camera]
width = {cam['width']}
height = {cam['height']}
fov_deg = {cam['fov_deg']}
position = {cam['position']}
look_at = {cam['look_at']}
up = {cam['up']}
transfer = "srgb"
diffuse_mask = "camera_diffuse.png"

[frames]
images = "frames/*.png"
timestamps = "frames.csv"

[[objects]]
mesh = "statue.ply"
position = {STATUE['position']}
rotation_deg = {STATUE['rotation_deg']}
scale = {STATUE['scale']}
albedo = {STATUE['albedo']}

[truth]
file = "truth.json"
"""
    (out / "scene.toml").write_text(toml)
    shutil.rmtree(work)
    print(f"fixture written to {out} in {_time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
