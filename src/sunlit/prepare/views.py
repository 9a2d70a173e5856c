"""The first step: each view's pixel rays cast into the site, its diffuse mask, and helpers for maps over a
view's pixels."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
from numpy.typing import DTypeLike, NDArray

from ..conventions import Camera, dilate_panorama, pixel_rays
from ..geometry import RayCaster, cast_view
from ..masks import on_non_diffuse
from ..scene import Scene
from ..transfer import Nodes

# rays per side over a pixel beside a non-diffuse one: a pixel of which 1/64 is glass is no diffuse sample
# (a glint there outshines the rest); the fixtures' hand-made masks, rendered at 64 rays a pixel, mark the same
FOOTPRINT_SUB = 8


@dataclass
class ViewHits:
    """First hits of one view's pixel rays (the panorama's or the camera's).

    Attributes
    ----------
    directions : (H, W, 3) float
        Unit ray directions, world ENU.
    position : (H, W, 3) float32
        Hit position, world ENU metres; NaN where the pixel sees sky.
    normal : (H, W, 3) float32
        Unit normal facing the viewer; NaN where sky.
    depth : (H, W) float32
        Metres from the viewpoint; inf where sky.
    surface : (H, W) bool
        Pixels that hit the site.
    points, normals : (N, 3) float64
        ``position`` and ``normal`` of the ``surface`` pixels, in row-major order.
    """

    directions: NDArray
    position: NDArray[np.float32]
    normal: NDArray[np.float32]
    depth: NDArray[np.float32]
    surface: NDArray[np.bool_]
    points: NDArray[np.float64]
    normals: NDArray[np.float64]


def view_hits(caster: RayCaster, origin: NDArray, directions: NDArray) -> ViewHits:
    """Cast a view's rays from ``origin`` (3,) along ``directions`` (H, W, 3)."""
    position, normal, depth = cast_view(caster, origin, directions)
    surface = np.all(np.isfinite(position), axis=-1)
    return ViewHits(directions, position, normal, depth, surface,
                    position[surface].astype(np.float64), normal[surface].astype(np.float64))


def equirect_rays(height: int, heading_deg: float, rows: NDArray, cols: NDArray) -> NDArray[np.float64]:
    """Unit world directions (..., 3) through continuous pixel coordinates of an H x 2H panorama (SPEC §3:
    pixel ``(r, c)`` spans ``[r, r+1) x [c, c+1)``, its centre at ``(r + 0.5, c + 0.5)``)."""
    theta = np.pi * np.asarray(rows, np.float64) / height
    phi = 2.0 * np.pi * (np.asarray(cols, np.float64) / (2 * height) - 0.5) + np.radians(heading_deg)
    return np.stack([np.sin(theta) * np.sin(phi), np.sin(theta) * np.cos(phi), np.cos(theta)], axis=-1)


def non_diffuse_map(caster: RayCaster, origin: NDArray, view: ViewHits,
                    rays_at: Callable[[NDArray, NDArray], NDArray], named_faces: NDArray[np.bool_] | None,
                    boxes: NDArray, *, wrap_columns: bool, sub: int = FOOTPRINT_SUB) -> NDArray[np.bool_]:
    """(H, W) bool: the pixels of ``view`` whose footprint touches the model's non-diffuse parts
    (:func:`~sunlit.masks.on_non_diffuse`).

    Each surface pixel's centre hit is tested; a pixel beside one whose centre is on a non-diffuse part is
    traced with ``sub x sub`` stratified rays and is non-diffuse when any of them is. (A part smaller than
    a pixel, that no centre sees, is missed.)

    Parameters
    ----------
    origin : (3,) float
        The view's viewpoint, world ENU metres.
    rays_at : callable
        ``rays_at(rows, cols)``: unit directions (N, 3) through continuous pixel coordinates (N,) each
        (pixel ``(r, c)`` spans ``[r, r+1) x [c, c+1)``).
    named_faces : (F,) bool or None
        The mesh's non-diffuse faces; None when none is named (the centres are then not cast again).
    boxes : (B, 2, 3) float
        ``[min, max]`` corners, world ENU metres.
    wrap_columns : bool
        True for an equirect panorama (columns wrap around in azimuth).
    """
    import cv2

    o = np.asarray(origin, np.float32)
    faces = (None if named_faces is None
             else caster.cast(np.broadcast_to(o, view.points.shape), view.directions[view.surface]).triangle)
    centre = on_pixels(view.surface, on_non_diffuse(view.points, faces, named_faces, boxes), fill=False, dtype=bool)
    if wrap_columns:
        beside = dilate_panorama(centre, 1)
    else:
        beside = cv2.dilate(centre.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rows, cols = np.nonzero(beside & ~centre)
    offset = (np.arange(sub) + 0.5) / sub
    dy, dx = (a.ravel() for a in np.meshgrid(offset, offset, indexing="ij"))
    d = rays_at(rows[:, None] + dy, cols[:, None] + dx).reshape(-1, 3)
    hits = caster.cast(np.broadcast_to(o, d.shape), d)
    points = o + d * np.where(hits.hit, hits.distance, np.nan)[:, None]
    touched = on_non_diffuse(points, hits.triangle, named_faces, boxes).reshape(len(rows), sub * sub).any(axis=1)
    out = centre.copy()
    out[rows[touched], cols[touched]] = True
    return out


def diffuse_masks(scene: Scene, caster: RayCaster, camera: Camera, env: ViewHits, cam: ViewHits
                  ) -> tuple[NDArray[np.bool_] | None, NDArray[np.bool_] | None]:
    """The panorama's and the camera's diffuse masks, (H, W) bool each: the view's ``diffuse_mask`` PNG
    AND off the model's non-diffuse parts (``[geometry] non_diffuse``, ``non_diffuse_boxes``:
    :func:`non_diffuse_map`); None where neither is given."""
    spec, envmap = scene.non_diffuse, scene.envmap
    pngs = (envmap.diffuse_mask, scene.camera.diffuse_mask)
    if spec is None:
        return pngs
    non_diffuse = (
        non_diffuse_map(caster, envmap.position, env, partial(equirect_rays, envmap.height, envmap.heading_deg),
                        spec.faces, spec.boxes, wrap_columns=True),
        non_diffuse_map(caster, camera.position, cam, lambda rows, cols: pixel_rays(camera, cols, rows),
                        spec.faces, spec.boxes, wrap_columns=False))
    env_mask, cam_mask = (~n if png is None else png & ~n for png, n in zip(pngs, non_diffuse))
    return env_mask, cam_mask


def on_pixels(surface: NDArray[np.bool_], values: NDArray, *, fill: float | bool = np.nan,
              dtype: DTypeLike = np.float32) -> NDArray:
    """Per-pixel ``values`` (N, ...) of the ``surface`` pixels (H, W) as a map (H, W, ...), ``fill`` elsewhere."""
    out = np.full(surface.shape + np.shape(values)[1:], fill, dtype)
    out[surface] = values
    return out


def node_map(nodes: Nodes, view: ViewHits) -> NDArray[np.int64]:
    """(H, W) int64: the surface node of each pixel of ``view``, -1 on sky or where no node lies."""
    return on_pixels(view.surface, nodes.locate(view.points, view.normals), fill=-1, dtype=np.int64)


def node_means(node_of_pixel: NDArray, values: NDArray, use: NDArray[np.bool_],
               n_nodes: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Mean of per-pixel values over the ``use`` pixels of each node, (K, C) (NaN where none), and their count (K,)."""
    idx = node_of_pixel[use]
    v = values[use].astype(np.float64)
    count = np.bincount(idx, minlength=n_nodes)
    sums = np.stack([np.bincount(idx, weights=v[:, k], minlength=n_nodes) for k in range(v.shape[1])], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / count[:, None], count
