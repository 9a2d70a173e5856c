"""Blender as a real client of ``sunlit export --format usd``: render the exported stage with Cycles and
compare it with sunlit's own composite (issue #13).

    python tools/blender_check.py SCENE EXPORT_DIR --bpy-python /path/to/venv-with-bpy/bin/python \\
        [--frames 0,18,35] [--samples 256] [--dome panorama|sky] [--picture PNG] [--json OUT.json]

``EXPORT_DIR`` holds a ``sunlit export --format json,exr,usd`` (``lighting.json``, ``scene.usda``,
``dome/``, ``layers/``): the scene needs ``[[objects]]``. Frames default to the first, middle and last.
With ``[camera] stabilize`` the layers are in the first frame's view and the plate is not: use a scene
without it.
``tools/blender_render.py`` renders each frame in Blender (the objects over a transparent film and the
site as a shadow catcher); both composites are built the same way, ``plate * shadow * (1 - A) + RGB`` in
linear light, from sunlit's EXR layers and from Blender's passes, then encoded with the scene's tone
curve to 8-bit levels. Reported per frame:

- ``sun_angle_deg``: the angle between the sun Blender's imported light points at (its local +Z at that
  frame) and ``lighting.json``'s / SPA's sun;
- ``psnr_A_vs_B`` between sunlit, Blender and the truth (the bundle's ``truth/composite``, where it has
  one), each over ``object`` (the pixels either render covers with an object), ``shadow`` (the rest of
  SPEC §9's changed region; without a truth, where sunlit changes the light by more than 5 %) and
  ``changed`` (the two together);
- ``shadow_iou``: the overlap of the two shadows (the site's light cut by more than 30 %).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

TOOLS = Path(__file__).resolve().parent


def render(bpy_python: str, usd: Path, out: Path, frames: list[int], size: tuple[int, int], samples: int,
           dome: str = "panorama") -> dict:
    cmd = [bpy_python, "-W", "ignore", str(TOOLS / "blender_render.py"), str(usd), "--out", str(out),
           "--frames", ",".join(map(str, frames)), "--width", str(size[0]), "--height", str(size[1]),
           "--samples", str(samples), "--dome", dome]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"blender_render failed ({r.returncode}): {(r.stderr or r.stdout)[-2000:]}")
    return json.loads((out / "render.json").read_text())


def _rgb(ch: dict, prefix: str) -> np.ndarray:
    return np.stack([ch[f"{prefix}{c}"] for c in "RGB"], -1)


def frame_codes(scene, frame: int) -> np.ndarray:
    """The frame's code values, from a still or the video."""
    from sunlit.pipeline import frame_source

    for f, codes, error in frame_source(scene):
        if f.index == frame:
            if codes is None:
                raise SystemExit(f"frame {frame} cannot be read ({error})")
            return codes
    raise SystemExit(f"the scene has no frame {frame}")


def frame_figures(scene, truth: dict | None, export_dir: Path, render_dir: Path, frame: int, sun_enu: np.ndarray,
                  blender_sun: np.ndarray) -> tuple[dict, list[np.ndarray], np.ndarray]:
    """The figures of one frame, the composites (sunlit's, Blender's and the truth's where there is one;
    8-bit levels) and the pixels the objects and their shadow cover."""
    from sunlit.evaluate import changed_region, psnr
    from sunlit.io.images import read_exr_channels, read_ldr_codes

    tone = scene.camera.tone_curve
    codes = frame_codes(scene, frame)
    plate = tone.decode(codes)
    ours = read_exr_channels(export_dir / "layers" / f"{frame:04d}.exr")
    theirs = read_exr_channels(render_dir / f"{frame:04d}.exr")
    a_ours, a_theirs = ours["A"][..., None], theirs["ViewLayer.Combined.A"][..., None]
    shadow_ours, shadow_theirs = _rgb(ours, "shadow."), _rgb(theirs, "ViewLayer.Shadow Catcher.")

    def comp(rgb, alpha, shadow):
        return np.rint(np.clip(tone.encode(np.maximum(plate * shadow * (1 - alpha) + rgb, 0.0)) * 255, 0, 255))

    images = {"sunlit": comp(_rgb(ours, ""), a_ours, shadow_ours),
              "blender": comp(_rgb(theirs, "ViewLayer.Combined."), a_theirs, shadow_theirs)}
    rel = (truth or {}).get("composites", [None] * (frame + 1))[frame] if truth else None
    if rel is not None:
        images["truth"] = np.rint(read_ldr_codes(scene.root / rel) * 255.0)
        changed = changed_region(images["truth"], np.rint(codes * 255.0))
    else:                                   # no truth: where either changes the light by more than 5 %
        changed = (np.abs(shadow_ours.mean(-1) - 1) > 0.05) | (a_ours[..., 0] > 0) | (a_theirs[..., 0] > 0)
    objects = (a_ours[..., 0] > 0) | (a_theirs[..., 0] > 0)
    regions = {"object": objects, "shadow": changed & ~objects, "changed": changed | objects}
    site = ~objects
    deep_ours, deep_theirs = site & (shadow_ours.mean(-1) < 0.7), site & (shadow_theirs.mean(-1) < 0.7)
    union = (deep_ours | deep_theirs).sum()
    cos = float(np.clip(sun_enu @ blender_sun / np.linalg.norm(sun_enu) / np.linalg.norm(blender_sun), -1, 1))
    if not objects.any():
        raise SystemExit(f"frame {frame}: no object pixels in either render (does the scene have [[objects]]?)")
    figures = {"frame": frame, "sun_angle_deg": float(np.degrees(np.arccos(cos))),
               "shadow_iou": float((deep_ours & deep_theirs).sum() / union) if union else 1.0,
               "pixels": {k: int(v.sum()) for k, v in regions.items()},
               "object_level_ratio": [float(np.median(images["blender"][objects][:, k]
                                                      / np.maximum(images["sunlit"][objects][:, k], 1)))
                                      for k in range(3)]}
    pairs = [("sunlit", "blender")] + ([("sunlit", "truth"), ("blender", "truth")] if "truth" in images else [])
    for a, b in pairs:
        figures[f"psnr_{a}_vs_{b}"] = {k: psnr(images[a], images[b], m) for k, m in regions.items() if m.any()}
    near = objects | (np.abs(shadow_ours.mean(-1) - 1) > 0.05)     # what the picture crops to
    return figures, list(images.values()), near


def picture(path: Path, rows: list[tuple[int, list[np.ndarray]]], region: np.ndarray) -> None:
    """Per frame, cropped around ``region`` (the objects and their shadow) and enlarged three times: sunlit's
    composite | Blender's | the truth's (where there is one) | |sunlit - Blender| x 4."""
    from sunlit.io.images import write_png

    ys, xs = np.nonzero(region)
    pad = 12
    y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, region.shape[0])
    x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, region.shape[1])
    strips = []
    for _, images in rows:
        diff = np.clip(np.abs(images[0] - images[1]) * 4, 0, 255)
        strip = np.concatenate([im[y0:y1, x0:x1] for im in [*images, diff]], axis=1)
        strips.append(np.pad(np.repeat(np.repeat(strip, 3, 0), 3, 1), ((0, 6), (0, 0), (0, 0))))
    write_png(path, np.concatenate(strips, axis=0) / 255.0)


def check(scene_dir: Path, export_dir: Path, bpy_python: str | None, frames: list[int], samples: int,
          render_dir: Path | None = None, dome: str = "panorama") -> tuple[dict, list, np.ndarray]:
    """Render (unless ``bpy_python`` is None: then read the renders already in ``render_dir``) and measure."""
    from sunlit.scene import load_scene

    scene = load_scene(scene_dir)
    truth = json.loads(scene.truth_path.read_text()) if scene.truth_path else None
    cam = scene.camera.camera
    render_dir = render_dir or export_dir / f"blender_{dome}"
    if bpy_python is None:
        report = json.loads((render_dir / "render.json").read_text())
        samples = report["samples"]
    else:
        report = render(bpy_python, export_dir / "scene.usda", render_dir, frames, (cam.width, cam.height), samples,
                        dome)
    lighting = {f["frame"]: f for f in json.loads((export_dir / "lighting.json").read_text())["frames"]}
    results, images, region = [], [], None
    for rec in report["frames"]:
        i = rec["frame"]
        figs, images_i, changed = frame_figures(scene, truth, export_dir, render_dir, i,
                                           np.array(lighting[i]["sun"]["direction_enu"]), np.array(rec["sun_toward"]))
        results.append(figs)
        images.append((i, images_i))
        region = changed if region is None else region | changed
    summary = {"blender": report["blender"], "samples": samples, "dome": report.get("dome", dome), "imported_sun": report["imported_sun"],
               "frames": results}
    summary["median_shadow_iou"] = float(np.median([r["shadow_iou"] for r in results]))
    for key in sorted({k for r in results for k in r if k.startswith("psnr_")}):
        regions = sorted({g for r in results for g in r.get(key, {})})
        summary[f"median_{key}"] = {g: float(np.median([r[key][g] for r in results if g in r.get(key, {})]))
                                    for g in regions}
    summary["max_sun_angle_deg"] = max(r["sun_angle_deg"] for r in results)
    return summary, images, region


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("export_dir", type=Path)
    ap.add_argument("--bpy-python", help="a Python with bpy (Blender as a module); without it, the renders "
                    "already in EXPORT_DIR/blender_DOME are measured again")
    ap.add_argument("--frames", help="comma-separated frame indices (default: the first, middle and last)")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--dome", choices=("panorama", "sky"), default="panorama",
                    help="which /World/Sky variant Blender renders")
    ap.add_argument("--picture", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.frames:
        frames = [int(f) for f in args.frames.split(",")]
    else:
        from sunlit.scene import load_scene

        n = len(load_scene(args.scene).frames.frames)
        frames = sorted({0, n // 2, n - 1})
    summary, images, region = check(args.scene, args.export_dir, args.bpy_python, frames, args.samples,
                                    dome=args.dome)
    text = json.dumps(summary, indent=1)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    if args.picture:
        picture(args.picture, images, region)
    return 0


if __name__ == "__main__":
    sys.exit(main())
