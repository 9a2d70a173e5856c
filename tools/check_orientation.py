"""Check that Mitsuba renders in sunlit's conventions (SPEC §3).

Three emitting marker spheres stand at known ENU points; a marker painted into
the sky bitmap stands at a known direction. The brightest pixels of the
rendered panorama and camera image must land where ``sunlit.conventions``
puts them. Run: ``python tools/check_orientation.py`` (exit 1 on failure).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mitsuba_setup  # noqa: E402

from sunlit.conventions import direction_to_equirect, make_camera, project  # noqa: E402

MARKERS = {  # name: (world position, emitted colour channel)
    "north": (np.array([0.0, 12.0, 1.6]), 0),
    "east": (np.array([12.0, 0.0, 4.0]), 1),
    "south_west_low": (np.array([-6.0, -8.0, 0.5]), 2),
}


def _scene(mi, sensor: dict, sky_height: int = 64) -> dict:
    sky = np.zeros((sky_height, 2 * sky_height, 3), np.float32)
    # a sky marker straight above north-east at 30 deg elevation, channel 0+1
    d = np.array([np.sin(np.radians(45)) * np.cos(np.radians(30)),
                  np.cos(np.radians(45)) * np.cos(np.radians(30)), np.sin(np.radians(30))])
    r, c = direction_to_equirect(d, sky_height)
    sky[int(r), int(c)] = [50.0, 50.0, 0.0]
    scene = {"type": "scene", "integrator": {"type": "path", "max_depth": 2}, "sensor": sensor,
             "sky": {"type": "envmap", "bitmap": mi.Bitmap(sky), "to_world": mitsuba_setup.envmap_to_world(mi)}}
    for name, (pos, ch) in MARKERS.items():
        rgb = [0.0, 0.0, 0.0]
        rgb[ch] = 20.0
        scene[name] = {"type": "sphere", "center": pos.tolist(), "radius": 0.4,
                       "emitter": {"type": "area", "radiance": {"type": "rgb", "value": rgb}}}
    return scene, d


def _peak(img: np.ndarray, weights) -> tuple[float, float]:
    score = img[..., :3] @ np.asarray(weights, float)
    mask = score > 0.5 * score.max()
    rows, cols = np.nonzero(mask)
    return float(rows.mean() + 0.5), float(cols.mean() + 0.5)


def check(height: int = 128, width: int = 160, spp: int = 8) -> list[str]:
    """Return a list of failures (empty when every marker lands within 1.5 px)."""
    mi = mitsuba_setup.init()
    failures = []
    origin = np.array([0.0, 0.0, 1.6])
    sensor = mitsuba_setup.panorama_sensor(origin, height, spp)
    scene, sky_dir = _scene(mi, sensor)
    pano = mitsuba_setup.render(mi, scene, spp, spp)
    checks = [(name, pos - origin, [1 if i == ch else -1 for i in range(3)]) for name, (pos, ch) in MARKERS.items()]
    checks.append(("sky marker", sky_dir, [0.5, 0.5, -1]))
    for name, direction, weights in checks:
        r_exp, c_exp = direction_to_equirect(direction, height)
        r, c = _peak(pano, weights)
        dc = (c - c_exp + height) % (2 * height) - height
        if abs(r - r_exp) > 1.5 or abs(dc) > 1.5:
            failures.append(f"panorama {name}: at ({r:.1f}, {c:.1f}), expected ({r_exp:.1f}, {c_exp:.1f})")
    # camera: looking north-east-ish so that the north and east markers are in view
    cam_pos, look_at = np.array([-3.0, -4.0, 2.0]), np.array([5.0, 6.0, 2.0])
    cam = make_camera(width, int(width * 3 / 4), cam_pos, look_at, [0, 0, 1], fov_deg=80.0)
    sensor = mitsuba_setup.perspective_sensor(mi, cam_pos, look_at, [0, 0, 1], cam.width, cam.height, 80.0, spp)
    scene, _ = _scene(mi, sensor)
    img = mitsuba_setup.render(mi, scene, spp, spp)
    for name in ("north", "east"):
        pos, ch = MARKERS[name]
        u, v, depth = project(cam, pos)
        r, c = _peak(img, [1 if i == ch else -1 for i in range(3)])
        if depth <= 0 or abs(c - u) > 1.5 or abs(r - v) > 1.5:
            failures.append(f"camera {name}: at (u={c:.1f}, v={r:.1f}), expected (u={float(u):.1f}, v={float(v):.1f})")
    return failures


if __name__ == "__main__":
    problems = check()
    for p in problems:
        print("FAIL", p)
    print("orientation OK" if not problems else f"{len(problems)} orientation failure(s)")
    sys.exit(1 if problems else 0)
