"""``sunlit export --format gltf``: the sun, the site and the objects as glTF 2.0 (``DIR/scene.glb``, SPEC §14).

glTF is Y-up, metres: ENU ``(x, y, z)`` is ``(x, z, -y)`` here. The node
``Sun`` holds a ``KHR_lights_punctual`` directional light, which shines along
its node's local -Z; an animation turns the node (its ``rotation``, one key
per frame at ``t = frame index`` seconds, step interpolation) so that local
+Z points at the sun, and, through ``KHR_animation_pointer``, sets the
light's ``color`` (``Pd`` over its largest channel) and ``intensity`` (that
channel, camera units). The site and the objects are meshes (the objects
with their albedo as a material's base colour).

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


def _mesh_node(g, gl, buf: _Buffer, name: str, vertices: NDArray, faces: NDArray,
               colour: NDArray | None = None) -> int:
    to_y_up = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    pos = buf.add((np.asarray(vertices, np.float64) @ to_y_up.T).astype(np.float32), "VEC3", gl.ARRAY_BUFFER)
    idx = buf.add(np.asarray(faces, np.uint32).ravel(), "SCALAR", gl.ELEMENT_ARRAY_BUFFER)
    material = None
    if colour is not None:
        g.materials.append(gl.Material(name=f"{name}_albedo", pbrMetallicRoughness=gl.PbrMetallicRoughness(
            baseColorFactor=[*map(float, colour), 1.0], metallicFactor=0.0, roughnessFactor=1.0)))
        material = len(g.materials) - 1
    g.meshes.append(gl.Mesh(name=name, primitives=[gl.Primitive(attributes=gl.Attributes(POSITION=pos), indices=idx,
                                                                material=material)]))
    g.nodes.append(gl.Node(name=name, mesh=len(g.meshes) - 1))
    return len(g.nodes) - 1


def export_gltf(runner, rows: list[dict[str, Any]], out: Path) -> Path:
    """``DIR/scene.glb`` for ``runner``'s scene and the estimate ``rows``."""
    from .export import row_light, to_y_up
    from .export_usd import sun_orientation
    from .pipeline import frame_suns

    gl = _gltf()
    scene = runner.scene
    suns = frame_suns(scene)
    g = gl.GLTF2(asset=gl.Asset(generator="sunlit", version="2.0"), scenes=[gl.Scene(nodes=[])], scene=0)
    buf = _Buffer(g, gl)
    roots = [_mesh_node(g, gl, buf, "Site", scene.mesh.vertices, scene.mesh.faces)]
    placed = runner.placed
    if placed is not None:
        for k in np.unique(placed.object_of_face):
            sel = placed.object_of_face == k
            used, faces = np.unique(placed.mesh.faces[sel], return_inverse=True)
            roots.append(_mesh_node(g, gl, buf, f"Object_{k}", placed.mesh.vertices[used], faces.reshape(-1, 3),
                                    placed.face_albedo[sel].mean(axis=0)))
    keys = [(int(r["frame"]),) + row_light(r) for r in rows]
    keys = [(i, pa, pd) for i, pa, pd in keys if np.all(np.isfinite(pd))]
    times = np.array([float(i) for i, _, _ in keys], np.float32)
    quats = np.array([_xyzw(sun_orientation(to_y_up(suns[i]))) for i, _, _ in keys], np.float32)
    peaks = np.array([max(float(pd.max()), 1e-12) for _, _, pd in keys], np.float32)
    colours = np.array([pd / p for (_, _, pd), p in zip(keys, peaks)], np.float32)
    first = keys[0] if keys else (0, np.zeros(3), np.ones(3))
    g.extensionsUsed = ["KHR_lights_punctual", "KHR_animation_pointer"]
    g.extensions = {"KHR_lights_punctual": {"lights": [{"name": "Sun", "type": "directional",
                                                       "color": (first[2] / max(first[2].max(), 1e-12)).tolist(),
                                                       "intensity": float(max(first[2].max(), 1e-12))}]}}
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
    path = Path(out) / "scene.glb"
    with atomic_path(path) as tmp:
        g.save_binary(str(tmp))
    return path


def _xyzw(wxyz: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    w, x, y, z = wxyz
    return (x, y, z, w)


__all__ = ["export_gltf"]
