"""The first step: each view's pixel rays cast into the site, and helpers for maps over a view's pixels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import DTypeLike, NDArray

from ..geometry import RayCaster, cast_view
from ..transfer import Nodes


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
