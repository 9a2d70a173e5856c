"""``sunlit export --format gltf``: the sun, the site and the objects as glTF 2.0 (``DIR/scene.glb``, SPEC §14).

glTF is Y-up, metres: ENU ``(x, y, z)`` is ``(x, z, -y)`` here. The node
``Sun`` holds a ``KHR_lights_punctual`` directional light, which shines along
its node's local -Z; an animation turns the node (its ``rotation``, one key
per frame at ``t = frame index`` seconds, step interpolation) so that local
+Z points at the sun, and, through ``KHR_animation_pointer``, sets the
light's ``color`` (``Pd`` over its largest channel) and ``intensity`` (that
channel, camera units: ``KHR_lights_punctual`` asks for lux, which sunlit
knows only with ``[camera] exposure_ev`` or ``reference_luminance``; then the
light's ``extras.sunlit.lux_per_unit`` gives the factor per key). The site
(its recovered albedo per face as ``COLOR_0``) and the objects (their albedo,
roughness, metallic and smooth normals) are meshes with metallic-roughness
materials; sunlit's Lambertian surfaces have ``KHR_materials_ior`` 1 (no
specular reflection).

pygltflib writes it (trimesh's exporter drops lights).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .io.atomic import atomic_path
from .validate import InputError


def _gltf():
    try:
        import pygltflib
    except ImportError:
        raise InputError(None, "--format", "gltf export needs pygltflib (pip install pygltflib)") from None
    return pygltflib


class _Buffer:
    """One binary buffer, its views and accessors appended to as data comes."""

    def __init__(self, g, gl):
        self.g, self.gl, self.data = g, gl, bytearray()

    def add(self, array: NDArray, kind: str, target: int | None = None) -> int:
        gl = self.gl
        array = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        offset = len(self.data)
        self.data += array.tobytes()
        self.g.bufferViews.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=array.nbytes, target=target))
        component = gl.UNSIGNED_INT if array.dtype == np.uint32 else gl.FLOAT
        flat = array.reshape(len(array), -1)
        acc = gl.Accessor(bufferView=len(self.g.bufferViews) - 1, componentType=component, count=len(array),
                          type=kind)
        if component == gl.FLOAT:
            acc.min, acc.max = flat.min(axis=0).tolist(), flat.max(axis=0).tolist()
        self.g.accessors.append(acc)
        return len(self.g.accessors) - 1


def _mesh_node(g, gl, buf: _Buffer, name: str, vertices: NDArray, faces: NDArray, face_albedo: NDArray,
               roughness: float | None = None, metallic: float = 0.0, normals: NDArray | None = None) -> int:
    """A mesh node with a metallic-roughness material: one base colour where the faces share one, else
    the per-face albedo as ``COLOR_0`` (each face given its own three vertices). sunlit's Lambertian
    surfaces are roughness 1 with ``KHR_materials_ior`` 1 (no specular: F0 = 0)."""
    from .export import to_y_up

    face_albedo = np.asarray(face_albedo, np.float32)
    uniform = np.ptp(face_albedo, axis=0).max() < 1e-6
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    attributes = {}
    if not uniform:                                 # per-face colours: unshared vertices
        vertices, normals = vertices[faces.ravel()], None if normals is None else normals[faces.ravel()]
        attributes["COLOR_0"] = buf.add(np.repeat(face_albedo, 3, axis=0), "VEC3", gl.ARRAY_BUFFER)
        faces = np.arange(len(vertices)).reshape(-1, 3)
    attributes["POSITION"] = buf.add(to_y_up(vertices).astype(np.float32), "VEC3", gl.ARRAY_BUFFER)
    if normals is not None:
        n = to_y_up(normals)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        attributes["NORMAL"] = buf.add(n.astype(np.float32), "VEC3", gl.ARRAY_BUFFER)
    idx = buf.add(faces.astype(np.uint32).ravel(), "SCALAR", gl.ELEMENT_ARRAY_BUFFER)
    base = [*map(float, face_albedo[0]), 1.0] if uniform else [1.0, 1.0, 1.0, 1.0]
    material = gl.Material(name=f"{name}_material", pbrMetallicRoughness=gl.PbrMetallicRoughness(
        baseColorFactor=base, metallicFactor=0.0 if roughness is None else float(metallic),
        roughnessFactor=1.0 if roughness is None else float(roughness)))
    if roughness is None:
        material.extensions = {"KHR_materials_ior": {"ior": 1.0}}
    g.materials.append(material)
    g.meshes.append(gl.Mesh(name=name, primitives=[gl.Primitive(attributes=gl.Attributes(**attributes), indices=idx,
                                                                material=len(g.materials) - 1)]))
    g.nodes.append(gl.Node(name=name, mesh=len(g.meshes) - 1))
    return len(g.nodes) - 1


def export_gltf(ctx, rows: list[dict[str, Any]]) -> Path:
    """``CTX.out/scene.glb`` for the scene of an :class:`~sunlit.export.ExportContext` and the estimate
    ``rows``."""
    from .export import frame_light, lux_per_unit, object_parts, to_y_up, units_record
    from .export_usd import sun_orientation
    from .pipeline import frame_suns

    gl = _gltf()
    runner, photo = ctx.runner, ctx.photo
    scene = runner.scene
    suns = frame_suns(scene)
    g = gl.GLTF2(asset=gl.Asset(generator="sunlit", version="2.0"), scenes=[gl.Scene(nodes=[])], scene=0)
    buf = _Buffer(g, gl)
    roots = [_mesh_node(g, gl, buf, "Site", scene.mesh.vertices, scene.mesh.faces, ctx.site_albedo)]
    for part in object_parts(runner.placed):
        roots.append(_mesh_node(g, gl, buf, f"Object_{part.index}", part.vertices, part.faces, part.face_albedo,
                                part.roughness, part.metallic, part.normals))
    keys = [(int(r["frame"]),) + light for r in rows if (light := frame_light(r)) is not None]
    times = np.array([float(i) for i, _, _ in keys], np.float32)
    quats = np.array([_xyzw(sun_orientation(to_y_up(suns[i]))) for i, _, _ in keys], np.float32)
    peaks = np.array([max(float(pd.max()), 1e-12) for _, _, pd in keys], np.float32)
    colours = np.array([pd / p for (_, _, pd), p in zip(keys, peaks)], np.float32)
    first = keys[0] if keys else (0, np.zeros(3), np.ones(3))
    g.extensionsUsed = ["KHR_lights_punctual", "KHR_animation_pointer", "KHR_materials_ior"]
    units = {"units": units_record(photo)["light"], "frames": [i for i, _, _ in keys]}
    if photo is not None:
        units["lux_per_unit"] = [lux_per_unit(scene, photo, i) for i, _, _ in keys]
    g.extensions = {"KHR_lights_punctual": {"lights": [{"name": "Sun", "type": "directional",
                                                       "color": (first[2] / max(first[2].max(), 1e-12)).tolist(),
                                                       "intensity": float(max(first[2].max(), 1e-12)),
                                                       "extras": {"sunlit": units}}]}}
    g.nodes.append(gl.Node(name="Sun", rotation=quats[0].tolist() if len(quats) else None,
                           extensions={"KHR_lights_punctual": {"light": 0}}))
    sun_node = len(g.nodes) - 1
    roots.append(sun_node)
    if len(keys):
        t = buf.add(times, "SCALAR")
        samplers = [gl.AnimationSampler(input=t, output=buf.add(quats, "VEC4"), interpolation="STEP"),
                    gl.AnimationSampler(input=t, output=buf.add(colours, "VEC3"), interpolation="STEP"),
                    gl.AnimationSampler(input=t, output=buf.add(peaks, "SCALAR"), interpolation="STEP")]
        channels = [gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(node=sun_node, path="rotation"))]
        for k, prop in ((1, "color"), (2, "intensity")):
            channels.append(gl.AnimationChannel(sampler=k, target=gl.AnimationChannelTarget(
                path="pointer", extensions={"KHR_animation_pointer": {
                    "pointer": f"/extensions/KHR_lights_punctual/lights/0/{prop}"}})))
        g.animations.append(gl.Animation(name="sun", samplers=samplers, channels=channels))
    g.scenes[0].nodes = roots
    g.buffers.append(gl.Buffer(byteLength=len(buf.data)))
    g.set_binary_blob(bytes(buf.data))
    path = ctx.out / "scene.glb"
    with atomic_path(path) as tmp:
        g.save_binary(str(tmp))
    return path


class GltfExport:
    """:func:`export_gltf` as :class:`sunlit.export.Exporter` drives a format: it needs the rows only,
    so :meth:`frame` has nothing to do and :meth:`close` writes the file."""

    def __init__(self, ctx):
        _gltf()                                          # a missing pygltflib is an error before any work
        self.ctx = ctx

    def frame(self, row: dict[str, Any], sun: NDArray, relit: NDArray | None) -> None:
        pass

    def close(self, rows: list[dict[str, Any]]) -> str:
        return f"wrote {export_gltf(self.ctx, rows)} (KHR_lights_punctual sun, animated)"


def _xyzw(wxyz: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    w, x, y, z = wxyz
    return (x, y, z, w)


__all__ = ["export_gltf", "GltfExport"]
