"""Make a variant of the courtyard bundle whose panorama is captured elsewhere (Mitsuba 3).

The courtyard's panorama is taken between the houses, with shadow edges on
walls a few metres away. Real captures are often taken at eye height in the
open, where every shadow edge lies on the ground metres away, seen at grazing
angles. This tool copies a courtyard bundle (frames, camera, objects, truth)
and renders a new panorama from ``--position`` at ``--captured-at`` (same
scene, sky model, clipping of the sun and albedo AOVs as
``render_fixture.py``), rewriting ``[envmap]`` in ``scene.toml`` and the
capture's truth in ``truth.json``. ``--sun-scale`` dims the sun of the
capture (0: an overcast capture with no sun at all); ``--visible-sun`` puts
the sun's disc into the sky, unclipped (an HDR capture through a filter),
where it also lights the scene: give it ``--pano-spp 2048`` or more, since the
path tracer's independent samples leave about 2 % of noise on how much of a
pixel a disc smaller than the pixel covers at 512 (0.6 % at 2048).

    python tools/render_capture.py examples/courtyard /tmp/open --position 14,-8,1.6

(about 10 s for 512x256 at 512 samples per pixel on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import time as _time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fixture_scene  # noqa: E402
import mitsuba_setup  # noqa: E402
import render_fixture as rf  # noqa: E402

from sunlit.solar import sun_direction  # noqa: E402


def _vector(text: str) -> list[float]:
    values = [float(x) for x in text.split(",")]
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"expected x,y,z, got {text!r}")
    return values


def _set_envmap_key(toml: str, key: str, value: str) -> str:
    """Replace ``key = ...`` inside the ``[envmap]`` table of a scene.toml."""
    head, sep, rest = toml.partition("[envmap]\n")
    body, nxt, tail = rest.partition("\n[")
    pattern = re.compile(rf"^{key} = .*$", re.M)
    body = pattern.sub(f"{key} = {value}", body) if pattern.search(body) else body + f"\n{key} = {value}"
    return head + sep + body + nxt + tail


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path, help="a courtyard bundle made by render_fixture.py")
    ap.add_argument("out", type=Path, help="variant bundle folder to (re)create")
    ap.add_argument("--position", type=_vector, required=True, help="capture point x,y,z (ENU metres)")
    ap.add_argument("--captured-at", default=rf.CAPTURED_AT, help="capture time, ISO 8601 with offset")
    ap.add_argument("--sun-scale", type=float, default=1.0, help="fraction of the sun at capture (0 = overcast)")
    ap.add_argument("--visible-sun", action="store_true",
                    help="the sun as a disc in the sky, not clipped (an HDR capture through a filter)")
    ap.add_argument("--sun-radius-deg", type=float, default=0.2666, help="the visible sun's radius")
    ap.add_argument("--pano-height", type=int, default=256)
    ap.add_argument("--pano-spp", type=int, default=512)
    ap.add_argument("--variant", default=None)
    args = ap.parse_args(argv)
    t0 = _time.time()
    if args.out.exists():
        shutil.rmtree(args.out)
    shutil.copytree(args.bundle, args.out, ignore=shutil.ignore_patterns(".sunlit", ".mitsuba"))
    mi = mitsuba_setup.init(args.variant)
    work = args.out / ".mitsuba"
    work.mkdir()
    site = rf.SITE
    sun = sun_direction([args.captured_at], site["latitude"], site["longitude"], site["elevation_m"])[0]
    sun_irr = rf.SUN_IRRADIANCE * args.sun_scale
    if args.visible_sun:        # the sun lights the scene from the sky bitmap, which resolves its disc
        sky_bmp = rf.paint_sun(rf.sky_bitmap(fixture_scene.Sky(), sun, height=2048), sun, sun_irr,
                               args.sun_radius_deg)
        emitter_irr = None
    else:
        sky_bmp, emitter_irr = rf.sky_bitmap(fixture_scene.Sky(), sun), sun_irr
    rf.render_panorama(mi, fixture_scene.courtyard(), fixture_scene.textures(), sky_bmp, sun, emitter_irr,
                       np.asarray(args.position), args.pano_height, args.pano_spp, args.out, work,
                       clip=not args.visible_sun)
    shutil.rmtree(work)
    scene = (args.out / "scene.toml").read_text()
    scene = _set_envmap_key(scene, "position", json.dumps(args.position))
    scene = _set_envmap_key(scene, "captured_at", json.dumps(args.captured_at))
    (args.out / "scene.toml").write_text(scene)
    truth_path = args.out / "truth.json"
    truth = json.loads(truth_path.read_text())
    truth["envmap_sun_irradiance"] = sun_irr.tolist()
    truth["envmap_sky_irradiance"] = rf.sky_irradiance(rf.sky_bitmap(fixture_scene.Sky(), sun)).tolist()
    truth["envmap_capture"] = {"position": args.position, "captured_at": args.captured_at,
                               "sun_scale": args.sun_scale, "visible_sun": args.visible_sun,
                               "sun_radius_deg": args.sun_radius_deg if args.visible_sun else None,
                               "pano_spp": args.pano_spp,
                               "renderer": f"mitsuba {mi.__version__} {mi.variant()}"}
    truth_path.write_text(json.dumps(truth, indent=1) + "\n")
    print(f"variant written to {args.out} in {_time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
