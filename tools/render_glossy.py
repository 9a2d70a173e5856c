"""Truth composites of the courtyard with a glossy statue, for issue #17's materials beyond Lambert.

The same frames as ``render_fixture.py`` (same sky, sun, exposure, car and
seeds), rendered by Mitsuba 3 with the statue in a rough metal
(``roughconductor``, GGX, a perfect conductor tinted by the albedo) and a
rough plastic (``principled``, Mitsuba's Disney-style metallic-roughness
BSDF, ``specular = 0.5``: F0 = 0.04, the glTF dielectric), at glTF roughness
``r`` (GGX ``alpha = r^2``). Not ``roughplastic``: at the same diffuse
reflectance its coating model returns 26 % less diffuse light (its
``eval`` against ``diffuse``, measured), so it is another material than the
glTF one sunlit takes from ``[[objects]]``. Every ``--every``-th frame; written under
``BUNDLE/truth/glossy/NAME/NNNN.png`` with ``BUNDLE/truth/glossy/glossy.json``
naming the materials (sunlit's ``[[objects]]`` keys) and the frames. The
plain frames are rendered again with the same samples per pixel and seeds
(``truth/glossy/frames``): the composites' input, so that the truth and the
input differ only where the statue changes the light (at 1024 samples the
metal's caustics on the ground are no longer fireflies).

    python tools/render_glossy.py examples/courtyard        # about 5 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import fixture_scene  # noqa: E402
import mitsuba_setup  # noqa: E402
import render_fixture as R  # noqa: E402

from sunlit.io.images import ToneCurve, write_png  # noqa: E402
from sunlit.solar import sun_direction  # noqa: E402

MATERIALS = {
    # name: (sunlit's [[objects]] keys, Mitsuba's BSDF)
    "metal_r0.2": ({"roughness": 0.2, "metallic": 1.0},
                   {"type": "roughconductor", "distribution": "ggx", "alpha": 0.2 ** 2, "material": "none",
                    "specular_reflectance": {"type": "rgb", "value": R.STATUE["albedo"]}}),
    "plastic_r0.5": ({"roughness": 0.5, "metallic": 0.0},
                     {"type": "principled", "base_color": {"type": "rgb", "value": R.STATUE["albedo"]},
                      "roughness": 0.5, "metallic": 0.0, "specular": 0.5}),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--only", help="render only this material")
    ap.add_argument("--every", type=int, default=6, help="render every N-th frame (default 6)")
    ap.add_argument("--spp", type=int, default=1024, help="samples per pixel (default 1024: the metal's "
                    "caustics on the ground are fireflies at 256)")
    ap.add_argument("--frames", type=int, default=36)
    a = ap.parse_args(argv)
    mi = mitsuba_setup.init(None)
    parts, tex, sky = fixture_scene.courtyard(), fixture_scene.textures(), fixture_scene.Sky()
    lat, lon, elev = R.SITE["latitude"], R.SITE["longitude"], R.SITE["elevation_m"]
    cam = R.CAMERA
    sensor = mitsuba_setup.perspective_sensor(mi, cam["position"], cam["look_at"], cam["up"], cam["width"],
                                              cam["height"], cam["fov_deg"], 32)
    out = a.bundle / "truth" / "glossy"
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="sunlit-glossy-"))
    frames = R.default_frames(a.frames)
    chosen = list(range(0, a.frames, a.every))
    srgb = ToneCurve("srgb")
    record = {"renderer": f"mitsuba {mi.__version__} {mi.variant()}", "spp": a.spp, "frames": chosen,
              "materials": {}}
    old = out / "glossy.json"
    if old.is_file():
        record["materials"] = json.loads(old.read_text())["materials"]
    plain = []
    for i in chosen:                              # the input frames again, at the same samples and seeds
        fs = frames[i]
        sdir = sun_direction([fs.time], lat, lon, elev)[0]
        sky_bmp = R.sky_bitmap(sky, sdir) * fs.sky_scale
        radiance = mitsuba_setup.render(mi, R.build_scene(mi, parts, tex, sky_bmp, sdir, R.SUN_IRRADIANCE * fs.sun_scale,
                                                          sensor, workdir=work, car=fs.car), a.spp)[..., :3]
        rel = f"truth/glossy/frames/{i:04d}.png"
        (a.bundle / rel).parent.mkdir(parents=True, exist_ok=True)
        write_png(a.bundle / rel, np.rint(srgb.encode(radiance * fs.exposure) * 255.0).astype(np.uint8))
        plain.append(rel)
    record["plain_frames"] = plain
    for name, (keys, bsdf) in MATERIALS.items():
        if a.only and name != a.only:
            continue
        files = []
        for i in chosen:
            t = time.time()
            fs = frames[i]
            sdir = sun_direction([fs.time], lat, lon, elev)[0]
            sky_bmp = R.sky_bitmap(sky, sdir) * fs.sky_scale
            radiance = mitsuba_setup.render(mi, R.build_scene(mi, parts, tex, sky_bmp, sdir, R.SUN_IRRADIANCE * fs.sun_scale,
                                                              sensor, workdir=work, car=fs.car, statue=True,
                                                              statue_bsdf=bsdf), a.spp)[..., :3]
            rel = f"truth/glossy/{name}/{i:04d}.png"
            (a.bundle / rel).parent.mkdir(parents=True, exist_ok=True)
            write_png(a.bundle / rel, np.rint(srgb.encode(radiance * fs.exposure) * 255.0).astype(np.uint8))
            files.append(rel)
            print(f"{name} frame {i} in {time.time() - t:.0f} s", flush=True)
        record["materials"][name] = {"object": keys, "mitsuba": bsdf, "composites": files}
    (out / "glossy.json").write_text(json.dumps(record, indent=1) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
