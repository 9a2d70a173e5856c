"""Mesh files (OBJ, PLY, glTF/GLB) via trimesh, in world ENU (SPEC §3).

OBJ and PLY are taken as stored (Z up). glTF/GLB is Y-up by its own
specification and is converted on load as Blender does: (x, y, z) -> (x, -z, y).
glTF base-colour textures are sRGB; colour factors and OBJ ``Kd`` are linear.

The names a file gives its parts are kept per face (``Mesh.part_names``): OBJ's
object, groups and material (``o``, ``g``, ``usemtl``), glTF's node, mesh and
material. PLY, STL and OFF hold none.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from fnmatch import fnmatchcase
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path

if TYPE_CHECKING:                  # imported where a mesh is read or written (0.5 s)
    import trimesh

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
GLTF_TO_ENU = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
OBJ_PART = "sunlit-part-"    # the object name each run of OBJ faces is loaded under (:func:`_obj_parts`)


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
    face_part : (F,) int64 or None
        The part of each face, an index into ``part_names``; None when the file names no part.
    part_names : tuple of tuple of str
        The names of each part (OBJ: object, groups, material; glTF: node, mesh, material).
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    face_albedo: NDArray[np.float32] | None = None
    face_part: NDArray[np.int64] | None = None
    part_names: tuple[tuple[str, ...], ...] = ()

    def names(self) -> list[str]:
        """Every name the file gives a part, sorted."""
        return sorted({n for names in self.part_names for n in names})

    def named_faces(self, pattern: str) -> NDArray[np.bool_]:
        """(F,) bool: the faces of the parts with a name that matches the glob ``pattern`` (case-sensitive)."""
        if self.face_part is None:
            return np.zeros(len(self.faces), bool)
        parts = [k for k, names in enumerate(self.part_names) if any(fnmatchcase(n, pattern) for n in names)]
        return np.isin(self.face_part, parts)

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


def _obj_parts(text: str) -> tuple[str, list[tuple[str, ...]]]:
    """An OBJ's text with each run of faces under one object, group and material loaded as the object
    ``sunlit-part-<k>``, and the names of each part ``k`` (object, groups, material).

    trimesh joins an OBJ chunk's names into one geometry name that cannot be split again; each
    geometry loaded from this text is one part, and its number says whose names it has.
    """
    parts: dict[tuple[str, ...], int] = {}
    obj, groups, material, current = "", (), "", None
    lines = []
    for line in text.replace("\\\n", "").splitlines():
        key, _, rest = line.strip().partition(" ")
        if key == "o":
            obj = rest.strip()
            continue
        if key == "g":
            groups = tuple(rest.split())
            continue
        if key == "usemtl":
            material = rest.strip()
        elif key == "f":
            names = tuple(dict.fromkeys(n for n in (obj, *groups, material) if n))
            k = parts.setdefault(names, len(parts))
            if k != current:
                lines.append(f"o {OBJ_PART}{k}")
                current = k
        lines.append(line)
    return "\n".join(lines) + "\n", list(parts)


def _load_parts(path: Path) -> list[tuple[trimesh.Trimesh, tuple[str, ...]]]:
    """The file's triangle meshes (trimesh), node transforms applied, each with the names of its part."""
    import trimesh  # 0.5 s to import: only where a mesh is read or written

    obj_names = None
    try:
        if path.suffix.lower() == ".obj":
            text, obj_names = _obj_parts(path.read_text(errors="replace"))
            loaded = trimesh.load(io.BytesIO(text.encode()), file_type="obj", force="scene", process=False,
                                  maintain_order=True, split_objects=True,
                                  resolver=trimesh.resolvers.FilePathResolver(path))
        else:
            loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:
        raise ValueError(f"cannot read mesh {path}: {exc}") from exc
    if isinstance(loaded, trimesh.Trimesh):
        return [(loaded, ())]
    if not isinstance(loaded, trimesh.Scene):
        return []
    parts = []
    for node in loaded.graph.nodes_geometry:
        transform, geometry_name = loaded.graph[node]
        geom = loaded.geometry[geometry_name]
        if not isinstance(geom, trimesh.Trimesh):
            continue
        if obj_names is not None:
            names = obj_names[int(re.match(rf"{OBJ_PART}(\d+)", geometry_name).group(1))]
        else:
            material = getattr(getattr(geom.visual, "material", None), "name", None)
            names = tuple(dict.fromkeys(n for n in (node, geometry_name, material) if n))
        g = geom.copy()
        g.apply_transform(transform)
        parts.append((g, names))
    return parts


def load_mesh(path: str | Path) -> Mesh:
    """Load a mesh file into world ENU coordinates.

    Scenes (several nodes, as in GLB) are flattened with their node
    transforms applied. Meshes need not be closed. Each face keeps the
    names of its part (``Mesh.part_names``) where the file has them.

    Raises
    ------
    ValueError
        When the file cannot be read or holds no triangles.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    vertices, faces, albedos, part_of_faces, part_names = [], [], [], [], []
    offset = 0
    for part, names in _load_parts(path):
        if len(part.faces) == 0:
            continue
        # a part keeps only the vertices it uses (an OBJ's parts are each loaded with all of the file's)
        used, part_faces = np.unique(np.asarray(part.faces, dtype=np.int64), return_inverse=True)
        vertices.append(np.asarray(part.vertices, dtype=np.float64)[used])
        faces.append(part_faces.reshape(-1, 3) + offset)
        albedos.append(_face_albedo(part))
        part_of_faces.append(np.full(len(part.faces), len(part_names), np.int64))
        part_names.append(names)
        offset += len(used)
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
    if not any(part_names):
        return Mesh(v, f, face_albedo)
    return Mesh(v, f, face_albedo, np.concatenate(part_of_faces), tuple(part_names))


def save_mesh(path: str | Path, mesh: Mesh) -> None:
    """Write a mesh as PLY or OBJ (world coordinates, as stored) atomically."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    if mesh.face_albedo is not None:
        tm.visual.face_colors = np.clip(np.rint(mesh.face_albedo * 255), 0, 255).astype(np.uint8)
    with atomic_path(path) as tmp:
        tm.export(str(tmp), file_type=Path(path).suffix.lstrip(".").lower())
