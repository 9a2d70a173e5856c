"""Mesh files (OBJ, PLY, glTF/GLB) via trimesh, in world ENU (SPEC §3).

OBJ and PLY are taken as stored (Z up). glTF/GLB is Y-up by its own
specification and is converted on load as Blender does: (x, y, z) -> (x, -z, y).
glTF base-colour textures are sRGB; colour factors and OBJ ``Kd`` are linear.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
GLTF_TO_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass
class Mesh:
    """A triangle soup in world coordinates.

    Attributes
    ----------
    vertices : (V, 3) float64
        World ENU metres.
    faces : (F, 3) int64
        Vertex indices.
    face_albedo : (F, 3) float32 or None
        Linear diffuse albedo per face from the file's materials, if any.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_albedo: NDArray[np.float32] | None = None

    @property
    def triangles(self) -> NDArray[np.float64]:
        """(F, 3, 3) float64 corner positions."""
        return self.vertices[self.faces]

    def face_normals(self) -> NDArray[np.float64]:
        """(F, 3) unit normals by the right-hand rule (zero for degenerate faces)."""
        t = self.triangles
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    def face_areas(self) -> NDArray[np.float64]:
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def vertex_normals(self) -> NDArray[np.float64]:
        """(V, 3) unit normals: the area-weighted mean of the faces sharing each vertex.

        Faces meet smoothly where they share vertices; a sharp edge is one whose
        faces have their own vertices (as in the files sunlit writes).
        """
        t = self.triangles
        weighted = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])   # length = 2 * area
        n = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(n, self.faces[:, k], weighted)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def _srgb_to_linear(c: NDArray) -> NDArray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _face_albedo(mesh) -> NDArray[np.float32] | None:
    """Per-face linear albedo from a trimesh mesh's visuals, or None."""
    visual = getattr(mesh, "visual", None)
    if visual is None:
        return None
    nf = len(mesh.faces)
    kind = getattr(visual, "kind", None)
    if kind == "face":
        return (np.asarray(visual.face_colors[:, :3], dtype=np.float32) / 255.0)
    if kind == "vertex":
        vc = np.asarray(visual.vertex_colors[:, :3], dtype=np.float32) / 255.0
        return vc[mesh.faces].mean(axis=1)
    material = getattr(visual, "material", None)
    if material is None:
        return None
    factor = getattr(material, "baseColorFactor", None)
    image = getattr(material, "baseColorTexture", None)
    if factor is None:
        factor = getattr(material, "diffuse", None)
    if image is None:
        image = getattr(material, "image", None)
    color = np.ones(3, dtype=np.float32)
    if factor is not None:
        f = np.asarray(factor, dtype=np.float32)[:3]
        color = f / 255.0 if f.max() > 1.0 else f
    albedo = np.broadcast_to(color, (nf, 3)).astype(np.float32)
    uv = getattr(visual, "uv", None)
    if image is not None and uv is not None and len(uv) == len(mesh.vertices):
        tex = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
        tex = _srgb_to_linear(tex)
        centroid_uv = np.asarray(uv, dtype=np.float64)[mesh.faces].mean(axis=1)
        h, w = tex.shape[:2]
        cu = np.clip((centroid_uv[:, 0] % 1.0) * w, 0, w - 1).astype(int)
        cv = np.clip((1.0 - centroid_uv[:, 1] % 1.0) * h, 0, h - 1).astype(int)
        albedo = albedo * tex[cv, cu]
    elif factor is None:
        return None
    return albedo.astype(np.float32)


def load_mesh(path: str | Path) -> Mesh:
    """Load a mesh file into world ENU coordinates.

    Scenes (several nodes, as in GLB) are flattened with their node
    transforms applied. Meshes need not be closed.

    Raises
    ------
    ValueError
        When the file cannot be read or holds no triangles.
    """
    import trimesh  # 0.5 s to import: only where a mesh is read or written

    path = Path(path)
    suffix = path.suffix.lower()
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:
        raise ValueError(f"cannot read mesh {path}: {exc}") from exc
    parts = []
    if isinstance(loaded, trimesh.Scene):
        for name in loaded.graph.nodes_geometry:
            transform, geometry_name = loaded.graph[name]
            geom = loaded.geometry[geometry_name]
            if not isinstance(geom, trimesh.Trimesh):
                continue
            g = geom.copy()
            g.apply_transform(transform)
            parts.append(g)
    elif isinstance(loaded, trimesh.Trimesh):
        parts.append(loaded)
    vertices, faces, albedos = [], [], []
    offset = 0
    for part in parts:
        if len(part.faces) == 0:
            continue
        vertices.append(np.asarray(part.vertices, dtype=np.float64))
        faces.append(np.asarray(part.faces, dtype=np.int64) + offset)
        albedos.append(_face_albedo(part))
        offset += len(part.vertices)
    if not faces:
        raise ValueError(f"mesh {path} holds no triangles")
    v = np.concatenate(vertices)
    f = np.concatenate(faces)
    if suffix in (".glb", ".gltf"):
        v = v @ GLTF_TO_ENU.T
    if all(a is None for a in albedos):
        face_albedo = None
    else:
        face_albedo = np.concatenate([
            a if a is not None else np.full((len(fa), 3), np.nan, np.float32)
            for a, fa in zip(albedos, faces)])
    if not np.all(np.isfinite(v)):
        raise ValueError(f"mesh {path} has non-finite vertex coordinates")
    return Mesh(v, f, face_albedo)


def save_mesh(path: str | Path, mesh: Mesh) -> None:
    """Write a mesh as PLY or OBJ (world coordinates, as stored) atomically."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    if mesh.face_albedo is not None:
        tm.visual.face_colors = np.clip(np.rint(mesh.face_albedo * 255), 0, 255).astype(np.uint8)
    with atomic_path(path) as tmp:
        tm.export(str(tmp), file_type=Path(path).suffix.lstrip(".").lower())
