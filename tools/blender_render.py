"""Render a ``sunlit export --format usd`` stage with Blender's Cycles: a real client's view of the export.

Run it with a Python that has ``bpy`` (Blender as a module, PyPI; ``pip install bpy`` in a venv of its
own: its wheel pins its own numpy)::

    python tools/blender_render.py EXPORT/scene.usda --out DIR --frames 0,18,35 \\
        --width 320 --height 240 [--samples 256] [--seed 0] [--dome panorama|sky]

It imports the stage with Blender's own USD importer (camera, sun, dome, meshes and their
``UsdPreviewSurface`` materials), makes the site a shadow catcher, and writes per frame
``DIR/NNNN.exr`` (multilayer: ``ViewLayer.Combined.RGBA``, the objects over a transparent film,
premultiplied, and ``ViewLayer.Shadow Catcher.RGB``, the ratio by which the objects change the site's
light) and ``DIR/render.json`` (what was imported and the light per frame). A plate then composites as
``plate * catcher * (1 - A) + RGB``: the same formula as sunlit's EXR layers.

What the importer leaves out and this script does by hand, per frame: Blender reads a ``DomeLight``'s
texture and a light's intensity and colour at time code 0 only ("time varying dome lights are not
currently supported"), so for each frame the world texture is swapped to that time code's
``dome/NNNN.exr`` and the sun's strength and colour are set from the stage's time samples (read from
the ``.usda`` text, as Blender's Python has no ``pxr``). The sun's orientation is imported animated (a
transform cache) and is left to Blender.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path


def time_samples(text: str, attribute: str, start: int = 0) -> dict[int, str]:
    """``{time code: value text}`` of the first ``attribute.timeSamples = {...}`` from ``start`` in a
    ``.usda`` file's text."""
    m = re.compile(re.escape(attribute) + r"\.timeSamples = \{(.*?)\n\s*\}", re.S).search(text, start)
    if m is None:
        return {}
    out = {}
    for line in m.group(1).strip().splitlines():
        key, _, value = line.strip().rstrip(",").partition(":")
        out[int(float(key))] = value.strip()
    return out


def numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+0-9.eE]+", text)]


def setup(usd: Path, width: int, height: int, samples: int, seed: int):
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.world = bpy.data.worlds.new("World")           # the importer turns the DomeLight into this
    if hasattr(scene.world, "use_nodes"):
        scene.world.use_nodes = True
    bpy.ops.wm.usd_import(filepath=str(usd), import_lights=True, import_cameras=True, create_world_material=True)
    objects = {o.name: o for o in bpy.data.objects}
    cameras = [o for o in objects.values() if o.type == "CAMERA"]
    suns = [o for o in objects.values() if o.type == "LIGHT" and o.data.type == "SUN"]
    if not cameras or not suns or "Site" not in objects:
        raise SystemExit(f"the stage {usd} lacks a camera, a sun or /World/Site: imported {sorted(objects)}")
    scene.camera = cameras[0]
    objects["Site"].is_shadow_catcher = True
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.seed = seed
    scene.cycles.max_bounces = 8
    scene.cycles.diffuse_bounces = 4
    scene.cycles.glossy_bounces = 4
    scene.cycles.sample_clamp_indirect = 0.0
    scene.cycles.filter_width = 1.0                  # a box-like pixel filter, as sunlit's and Mitsuba's fixtures
    scene.render.film_transparent = True
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    settings = scene.render.image_settings
    if "media_type" in settings.bl_rna.properties:      # Blender 5: multilayer is a media type
        settings.media_type = "MULTI_LAYER_IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"
    scene.view_settings.view_transform = "Standard"
    scene.view_layers[0].cycles.use_pass_shadow_catcher = True
    return scene, suns[0]


def world_image_node(scene):
    for node in scene.world.node_tree.nodes:
        if node.type == "TEX_ENVIRONMENT":
            return node
    raise SystemExit("the importer made no environment texture from the DomeLight")


def _mapping_rotation(tex) -> list[float] | None:
    """The rotation of the Mapping node the importer put before the environment texture, if any."""
    links = tex.inputs[0].links
    node = links[0].from_node if links else None
    if node is None or "Rotation" not in node.inputs:
        return None
    return list(node.inputs["Rotation"].default_value)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("usd", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", default="0")
    ap.add_argument("--width", type=int, required=True)
    ap.add_argument("--height", type=int, required=True)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dome", choices=("panorama", "sky"), default="panorama",
                    help="the /World/Sky variant to render (sunlit's stages have both)")
    args = ap.parse_args(argv)
    import bpy

    text = args.usd.read_text()
    usd = args.usd
    dome_at = text.find("def DomeLight")
    if 'variantSet "dome"' in text:                    # choose the dome: the stage's selection, rewritten
        block = text.find(f'"{args.dome}" {{', text.index('variantSet "dome"'))
        if block < 0:
            raise SystemExit(f"{args.usd}: its dome variant set has no variant {args.dome!r}")
        text = re.sub(r'string dome = "\w+"', f'string dome = "{args.dome}"', text, count=1)
        usd = args.usd.with_name(f".{args.usd.stem}_{args.dome}.usda")
        usd.write_text(text)
        dome_at = block
    elif args.dome != "panorama":
        raise SystemExit(f"{args.usd} has no dome variant set: only its one dome can be rendered (--dome panorama)")
    if dome_at < 0:
        raise SystemExit(f"{args.usd} has no DomeLight")
    textures = time_samples(text, "asset inputs:texture:file", dome_at)
    if not textures:                                   # a dome with one texture for every frame
        m = re.compile(r"asset inputs:texture:file = (@[^@]*@)").search(text, dome_at)
        textures = {} if m is None else {None: m.group(1)}
    sun_at = text.find("def DistantLight")
    if sun_at < 0:
        raise SystemExit(f"{args.usd} has no DistantLight")
    strengths = time_samples(text, "float inputs:intensity", sun_at)
    colours = time_samples(text, "color3f inputs:color", sun_at)
    m = re.compile(r"float inputs:angle = ([-+0-9.eE]+)").search(text, sun_at)
    angle_deg = float(m.group(1)) if m else 0.53
    scene, sun = setup(usd.resolve(), args.width, args.height, args.samples, args.seed)
    tex = world_image_node(scene)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"blender": bpy.app.version_string, "samples": args.samples, "dome": args.dome,
              "imported_sun": {"angle_deg": math.degrees(sun.data.angle), "normalize": bool(sun.data.normalize)},
              "frames": []}
    for frame in [int(f) for f in args.frames.split(",")]:
        if frame not in textures and None not in textures or frame not in strengths:
            raise SystemExit(f"{args.usd} has no light at time code {frame} (no estimate for that frame?)")
        scene.frame_set(frame)
        rel = textures.get(frame, textures.get(None)).strip("@")
        tex.image = bpy.data.images.load(str((args.usd.parent / rel).resolve()), check_existing=True)
        sun.data.energy = float(strengths[frame])
        sun.data.color = numbers(colours[frame])[:3]
        sun.data.angle = math.radians(angle_deg)          # Blender's importer doubles UsdLux's angular diameter
        bpy.context.view_layer.update()
        z = sun.matrix_world.to_3x3().col[2]              # the light's local +Z, toward the sun
        scene.render.filepath = str((args.out / f"{frame:04d}.exr").resolve())
        bpy.ops.render.render(write_still=True)
        report["frames"].append({"frame": frame, "dome": rel, "sun_strength": sun.data.energy,
                                 "sun_colour": list(sun.data.color), "sun_toward": [z.x, z.y, z.z],
                                 "sun_angle_deg": math.degrees(sun.data.angle),
                                 "world_rotation": _mapping_rotation(tex)})
        print(f"rendered frame {frame}", flush=True)
    (args.out / "render.json").write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
