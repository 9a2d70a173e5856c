"""The objects' camera samples: where the camera's rays meet the placed objects, and their sun.

One sample per interior pixel; ``EDGE_SAMPLES^2`` stratified ones in the pixels an edge crosses (the
outline, and inside it creases and parts in front of others), each with its shading normal (smooth
where faces share vertices), face normal and albedo; the sun term of sample points (``n.l`` times
exact visibility against scene and objects), and of a pixel's sub-pixel points where the objects'
own shadow edge crosses it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
from numpy.typing import NDArray

from .conventions import Camera, pixel_rays, project
from .geometry import Hits, RayCaster
from .tolerances import tol

if TYPE_CHECKING:
    from .shade import PlacedObjects

EDGE_SAMPLES = 4            # per axis: 4x4 samples in edge pixels (the silhouette, creases, parts overlapping)
CREASE_DEG = 30.0           # an object's face normal turning by more than this to the next pixel's is a crease
DEPTH_STEP = 0.05           # ... and its depth jumping by more than this share of itself, an overlap


@dataclass
class ObjectSamples:
    """Camera samples that land on an object (several per edge pixel, one per interior pixel)."""

    pixel: NDArray[np.int64]          # (S,) flat pixel index
    weight: NDArray[np.float64]       # (S,) 1 / samples in its pixel
    position: NDArray[np.float64]     # (S, 3)
    normal: NDArray[np.float64]       # (S, 3) shading normal, facing the camera
    albedo: NDArray[np.float32]       # (S, 3)
    coverage: NDArray[np.float64]     # (H*W,) fraction of each pixel covered by objects
    pixels: NDArray[np.int64]         # flat indices of the pixels with coverage > 0
    triangle: NDArray[np.int64] | None = None   # (S,) the object triangle each sample is on
    geometric: NDArray[np.float64] | None = None  # (S, 3) its face normal, on the camera's side


def sample_grid(n: int) -> NDArray[np.float64]:
    g = (np.arange(n) + 0.5) / n
    return np.stack(np.meshgrid(g, g, indexing="xy"), axis=-1).reshape(-1, 2)


def object_samples(camera: Camera, combined: RayCaster, n_scene_faces: int, placed: PlacedObjects) -> ObjectSamples:
    """Cast the camera's rays over the objects' screen box against scene + objects."""
    h, w = camera.height, camera.width
    lo, hi = placed.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    u, v, depth = project(camera, corners)
    coverage = np.zeros(h * w)
    empty = ObjectSamples(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros((0, 3), np.float32), coverage, np.zeros(0, np.int64))
    if np.all(depth <= 0):
        return empty
    if np.any(depth <= 0):      # the box reaches behind the camera: the whole frame
        u0, v0, u1, v1 = 0, 0, w, h
    else:
        u0, v0 = max(0, int(np.floor(u.min())) - 2), max(0, int(np.floor(v.min())) - 2)
        u1, v1 = min(w, int(np.ceil(u.max())) + 2), min(h, int(np.ceil(v.max())) + 2)
    if u1 <= u0 or v1 <= v0:
        return empty
    uu, vv = np.meshgrid(np.arange(u0, u1), np.arange(v0, v1))
    centre_hit = cast_pixels(camera, combined, uu + 0.5, vv + 0.5)
    on_obj = centre_hit.triangle >= n_scene_faces
    grid = on_obj.reshape(uu.shape)
    g8 = grid.astype(np.uint8)
    kernel = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(g8, kernel) != cv2.erode(g8, kernel)) | _inner_edges(centre_hit, grid, placed, n_scene_faces)
    interior = grid & ~edge
    # interior: the centre sample; edges: EDGE_SAMPLES^2 stratified samples
    sub = sample_grid(EDGE_SAMPLES)
    ey, ex = np.nonzero(edge)
    eu = (uu[ey, ex][:, None] + sub[None, :, 0]).ravel()
    ev = (vv[ey, ex][:, None] + sub[None, :, 1]).ravel()
    edge_hit = cast_pixels(camera, combined, eu, ev)
    iy, ix = np.nonzero(interior)
    flat_interior = (vv[iy, ix] * w + uu[iy, ix]).astype(np.int64)
    flat_edge = np.repeat((vv[ey, ex] * w + uu[ey, ex]).astype(np.int64), len(sub))
    sel_i = np.flatnonzero(interior.ravel())
    n_sub = len(sub)
    hit_i = hit_points(centre_hit, sel_i)
    obj_e = edge_hit.triangle >= n_scene_faces
    hit_e = hit_points(edge_hit, np.flatnonzero(obj_e))
    pixel = np.concatenate([flat_interior, flat_edge[obj_e]])
    weight = np.concatenate([np.ones(len(flat_interior)), np.full(int(obj_e.sum()), 1.0 / n_sub)])
    tri = np.concatenate([hit_i["triangle"], hit_e["triangle"]]) - n_scene_faces
    bary = np.concatenate([hit_i["bary"], hit_e["bary"]]).astype(np.float64)
    pos = np.concatenate([hit_i["pos"], hit_e["pos"]])
    np.add.at(coverage, pixel, weight)
    return ObjectSamples(pixel, weight, pos, shading_normals(camera, placed, tri, bary, pos),
                         placed.face_albedo[tri], coverage, np.flatnonzero(coverage > 0), tri,
                         facing_face_normals(camera, placed, tri, pos))


def shading_normals(camera: Camera, placed: PlacedObjects, tri: NDArray, bary: NDArray, pos: NDArray) -> NDArray:
    """The objects' interpolated vertex normals at camera hits (triangle ``tri`` of the objects, barycentric
    ``bary``), turned to the camera where a face is seen from behind (open meshes)."""
    faces = placed.mesh.faces[tri]
    vn = placed.vertex_normals
    bary = np.asarray(bary, np.float64)
    normal = (1.0 - bary.sum(axis=1))[:, None] * vn[faces[:, 0]] + bary[:, :1] * vn[faces[:, 1]] \
        + bary[:, 1:] * vn[faces[:, 2]]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), tol.tiny)
    flip = np.einsum("ij,ij->i", placed.mesh.face_normals()[tri], pos - camera.position) > 0
    normal[flip] *= -1.0
    return normal


def facing_face_normals(camera: Camera, placed: PlacedObjects, tri: NDArray, pos: NDArray) -> NDArray:
    """The objects' geometric (face) normals at camera hits, on the side the camera sees."""
    geo = placed.mesh.face_normals()[tri].astype(np.float64)
    geo[np.einsum("ij,ij->i", geo, pos - camera.position) > 0] *= -1.0
    return geo


def _inner_edges(hit: _PixelHits, grid: NDArray[np.bool_], placed: PlacedObjects,
                 n_scene_faces: int) -> NDArray[np.bool_]:
    """Object pixels with an edge inside the object's outline: a crease (the face normal turns by more
    than ``CREASE_DEG`` to a neighbour's) or one part in front of another (the depth jumps by more
    than ``DEPTH_STEP`` of itself): their centre sample alone would alias as a silhouette would."""
    h, w = grid.shape
    tri = np.where(grid.ravel(), hit.triangle - n_scene_faces, 0)
    fn = placed.mesh.face_normals()[tri].reshape(h, w, 3)
    depth = np.where(grid, hit.hits.distance.reshape(h, w), np.nan)
    out = np.zeros((h, w), bool)
    cos_crease = np.cos(np.radians(CREASE_DEG))
    for dy, dx in ((0, 1), (1, 0)):
        a = (slice(0, h - dy), slice(0, w - dx))
        b = (slice(dy, h), slice(dx, w))
        both = grid[a] & grid[b]
        step = both & ((np.einsum("ijk,ijk->ij", fn[a], fn[b]) < cos_crease) |
                       (np.abs(depth[a] - depth[b]) > DEPTH_STEP * np.fmin(depth[a], depth[b])))
        out[a] |= step
        out[b] |= step
    return out


@dataclass
class _PixelHits:
    hits: Hits
    direction: NDArray[np.float64]
    origin: NDArray[np.float64]

    @property
    def triangle(self) -> NDArray[np.int64]:
        return self.hits.triangle


def cast_pixels(camera: Camera, caster: RayCaster, u: NDArray, v: NDArray) -> _PixelHits:
    d = pixel_rays(camera, np.ravel(u), np.ravel(v)).reshape(-1, 3)
    return _PixelHits(caster.cast(np.broadcast_to(camera.position, d.shape), d, barycentric=True), d,
                      np.asarray(camera.position, dtype=np.float64))


def hit_points(ph: _PixelHits, idx: NDArray) -> dict:
    pos = ph.origin + ph.direction[idx] * ph.hits.distance[idx, None]
    return {"triangle": ph.hits.triangle[idx], "bary": ph.hits.barycentric[idx], "pos": pos}


# ---------------------------------------------------------------- the compositor


def subpixel_points(pixels: NDArray[np.int64], width: int) -> tuple[NDArray, NDArray]:
    """(u, v) of ``EDGE_SAMPLES^2`` stratified points in each of the flat ``pixels``, pixel by pixel."""
    sub = sample_grid(EDGE_SAMPLES)
    return (((pixels % width)[:, None] + sub[None, :, 0]).ravel(),
            ((pixels // width)[:, None] + sub[None, :, 1]).ravel())


def sun_term(caster: RayCaster, pos: NDArray, nrm: NDArray, sun_dir: NDArray) -> NDArray[np.float64]:
    """``max(0, n.l)`` where the sun reaches the point past everything ``caster`` holds, else 0."""
    ndl = np.maximum(nrm @ sun_dir, 0.0)
    lit = ndl > 0
    if sun_dir[2] > 0 and lit.any():
        origins = caster.offset(pos[lit], nrm[lit])
        ndl[lit] *= ~caster.occluded(origins, np.broadcast_to(sun_dir, (int(lit.sum()), 3)))
    else:
        ndl[:] = 0.0
    return ndl


def supersampled_sun(camera: Camera, combined: RayCaster, n_scene_faces: int, placed: PlacedObjects,
                     pixels: NDArray[np.int64], sun_dir: NDArray, face_diffuse: NDArray) -> NDArray[np.float64]:
    """The sun term (diffuse albedo/pi x n.l x V) of ``EDGE_SAMPLES^2`` sub-pixel points of each pixel,
    averaged over those on an object (the pixel is covered: it held one sample on an object);
    ``face_diffuse`` (F, 3): the diffuse albedo of each object triangle."""
    u, v = subpixel_points(pixels, camera.width)
    hits = cast_pixels(camera, combined, u, v)
    n_sub = EDGE_SAMPLES * EDGE_SAMPLES
    on = np.flatnonzero(hits.triangle >= n_scene_faces)
    got = hit_points(hits, on)
    tri = got["triangle"] - n_scene_faces
    nrm = shading_normals(camera, placed, tri, got["bary"], got["pos"])
    term = sun_term(combined, got["pos"], nrm, sun_dir)[:, None] * face_diffuse[tri] / np.pi
    owner = on // n_sub
    total = np.zeros((len(pixels), 3))
    np.add.at(total, owner, term)
    return total / np.maximum(np.bincount(owner, minlength=len(pixels)), 1)[:, None]


__all__ = ["EDGE_SAMPLES", "ObjectSamples", "object_samples", "shading_normals", "facing_face_normals", "sun_term",
           "cast_pixels", "sample_grid", "hit_points", "subpixel_points",
           "supersampled_sun"]
