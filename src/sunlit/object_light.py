"""Virtual objects lit through the same transfer as the scene (issue #17).

At placement, every camera sample on an object gathers ``GATHER_RAYS``
cosine-distributed rays against the scene and the objects together. Each ray
ends in one of four places, and each is light sunlit already knows per sun
position:

- the sky (an upper sky bin): the sky's radiance per unit ``Pa``;
- the distant open ground below the horizon: its radiance per unit ``Pa``, ``Pd``;
- a surface of the site: the radiance of the surface node there, per unit
  ``Pa`` and ``Pd``, the very numbers the scene's own global illumination uses
  (a sunlit red wall a metre away reddens the object's side);
- the objects themselves: their own radiance there (albedo times the probes'
  irradiance at the hit plus the sun at the hit), so creases, the underside
  and the faces turned to each other are occluded and lit by one bounce.

So a sample's irradiance per unit ``Pa`` and ``Pd`` is one sparse product per
sun move, and a frame costs a product of two numbers per pixel. Where an
object's shadow falls on the site near it, the rays that end there see that
shadow: the sun's share of those hits' radiance is taken out (a box on the
ground next to its own shadow receives less bounce light on that side).

The Monte Carlo noise of the rays is smoothed over neighbouring samples with
a similar normal (:func:`smoothing_matrix`), like the scene's own transfer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .geometry import RayCaster, stratified_cosine_directions
from .lighting import LinearLight, SunState
from .linalg import matmul
from .tolerances import tol
from .transfer import Nodes, sky_bin_index, upper_bins

GATHER_RAYS = 128           # per object sample
SMOOTH_RADIUS = 0.02        # samples within this share of the objects' radius are averaged ...
SMOOTH_COS = 0.9            # ... when their normals are within ~25 degrees of each other


@dataclass
class HemisphereRays:
    """Cosine rays from N points and where each ends, 1/rays per ray.

    Attributes
    ----------
    sky : (N, upper bins) csr
        Rays that escape into each upper sky bin.
    ground : (N,) float64
        Share of rays that reach the distant ground below the horizon.
    nodes : (N, nodes) csr
        Rays that end on the site, by the surface node they end on.
    site_matrix : (N, R) csr
        The same rays one by one (``site_*``: where each ends), for the objects' shadow on the site.
    hit_matrix : (N, H) csr
        Rays that end on an object, one by one (``hit_*``: where).
    """

    sky: sp.csr_matrix
    ground: NDArray[np.float64]
    nodes: sp.csr_matrix
    site_matrix: sp.csr_matrix
    site_position: NDArray[np.float64]
    site_normal: NDArray[np.float64]
    site_node: NDArray[np.int64]
    hit_matrix: sp.csr_matrix
    hit_position: NDArray[np.float64]
    hit_normal: NDArray[np.float64]
    hit_albedo: NDArray[np.float32]


@dataclass
class RayEnds:
    """Where a batch of rays from N points ends (the rays' order), before any weighting."""

    n: int                              # points
    n_nodes: int                        # the site's surface nodes
    owner: NDArray[np.int64]            # (R,) the point each ray leaves
    sky: NDArray[np.int64]              # rays escaping above the horizon, and their upper bin
    sky_bin: NDArray[np.int64]
    ground: NDArray[np.int64]           # rays escaping below it
    site: NDArray[np.int64]             # rays ending on a surface node of the site
    site_node: NDArray[np.int64]
    site_position: NDArray[np.float64]
    site_normal: NDArray[np.float64]
    hit: NDArray[np.int64]              # rays ending on an object
    hit_position: NDArray[np.float64]
    hit_normal: NDArray[np.float64]
    hit_albedo: NDArray[np.float32]


def trace(combined: RayCaster, n_scene_faces: int, nodes: Nodes, face_albedo: NDArray, points: NDArray,
          normals: NDArray, dirs: NDArray, owner: NDArray) -> RayEnds:
    """Cast rays ``dirs`` (R, 3) from ``points[owner]`` (moved off their surface along ``normals``) against
    the scene and the objects together (``combined``: scene faces first, then the objects', whose albedo
    is ``face_albedo``)."""
    up = upper_bins()
    up_index = np.cumsum(up) - 1
    origins = combined.offset(points, normals)[owner]
    first = combined.cast(origins, dirs)
    miss = np.flatnonzero(~first.hit)
    bins = sky_bin_index(dirs[miss])
    above = up[bins]
    site = np.flatnonzero(first.hit & (first.triangle < n_scene_faces))
    site_pos = origins[site] + dirs[site] * first.distance[site, None]
    site_nrm = first.normal[site].astype(np.float64)
    node = nodes.locate(site_pos, site_nrm)
    ok = node >= 0
    on_obj = np.flatnonzero(first.triangle >= n_scene_faces)
    return RayEnds(len(points), len(nodes), owner, miss[above], up_index[bins[above]], miss[~above], site[ok], node[ok],
                   site_pos[ok], site_nrm[ok], on_obj, origins[on_obj] + dirs[on_obj] * first.distance[on_obj, None],
                   first.normal[on_obj].astype(np.float64), face_albedo[first.triangle[on_obj] - n_scene_faces])


def weighted(ends: RayEnds, weight: NDArray) -> HemisphereRays:
    """The rays' ends as sparse matrices, each ray counted with ``weight`` (R,)."""
    n, o, w = ends.n, ends.owner, np.asarray(weight, np.float64)
    n_up = int(upper_bins().sum())

    def rows(idx, cols, width):
        return sp.csr_matrix((w[idx], (o[idx], cols)), shape=(n, width))

    return HemisphereRays(rows(ends.sky, ends.sky_bin, n_up), np.bincount(o[ends.ground], w[ends.ground], minlength=n),
                          rows(ends.site, ends.site_node, ends.n_nodes),
                          rows(ends.site, np.arange(len(ends.site)), len(ends.site)), ends.site_position,
                          ends.site_normal, ends.site_node, rows(ends.hit, np.arange(len(ends.hit)), len(ends.hit)),
                          ends.hit_position, ends.hit_normal, ends.hit_albedo)


def gather_rays(combined: RayCaster, n_scene_faces: int, nodes: Nodes, face_albedo: NDArray, points: NDArray,
                normals: NDArray, *, seed: int, n_rays: int = GATHER_RAYS) -> HemisphereRays:
    """``n_rays`` stratified cosine rays from each point, each weighing ``1 / n_rays``."""
    dirs = stratified_cosine_directions(normals, n_rays, np.random.default_rng(seed)).reshape(-1, 3)
    owner = np.arange(len(dirs)) // n_rays
    ends = trace(combined, n_scene_faces, nodes, face_albedo, points, normals, dirs.astype(np.float64), owner)
    return weighted(ends, np.full(len(dirs), 1.0 / n_rays))


def smoothing_matrix(points: NDArray, normals: NDArray, radius: float) -> sp.csr_matrix:
    """(N, N) row-normalised: each point's average over the points within ``radius`` whose normals are
    within ``arccos(SMOOTH_COS)`` of its own (itself included), weighted by ``1 - (d / radius)^2``."""
    n = len(points)
    if n == 0 or radius <= 0:
        return sp.identity(n, format="csr")
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    d2 = np.einsum("ij,ij->i", points[i] - points[j], points[i] - points[j])
    w = (1.0 - d2 / radius ** 2) * (np.einsum("ij,ij->i", normals[i], normals[j]) >= SMOOTH_COS)
    m = sp.csr_matrix((w, (i, j)), shape=(n, n))
    m.eliminate_zeros()
    return sp.diags(1.0 / np.maximum(np.asarray(m.sum(axis=1)).ravel(), tol.tiny)) @ m


class ObjectLight:
    """The objects' samples' irradiance from the scene's transfer, per unit ``Pa`` and ``Pd``.

    Parameters
    ----------
    rays : HemisphereRays
        The samples' gather rays (:func:`gather_rays`).
    smooth : (N, N) csr
        :func:`smoothing_matrix` of the samples.
    node_albedo : (K, 3)
        The surface nodes' albedo (for the sun the objects take from the site's hits).
    objects, scene : RayCaster
        For the objects' shadow on those hits.
    centre, radius
        The objects' bounding sphere.
    """

    def __init__(self, rays: HemisphereRays, smooth: sp.csr_matrix, node_albedo: NDArray, objects: RayCaster,
                 scene: RayCaster, centre: NDArray, radius: float):
        self.rays, self.smooth = rays, smooth
        self.node_albedo = np.asarray(node_albedo, np.float64)
        self.objects, self.scene = objects, scene
        self.centre, self.radius = np.asarray(centre, np.float64), float(radius)

    def irradiance(self, sun: SunState, back: LinearLight) -> LinearLight:
        """Each sample's irradiance (N, 3) per unit ``Pa`` and ``Pd`` for this sun, without its own sun term
        (the compositor adds ``n.l`` times exact visibility); ``back`` is what the rays that end on an
        object bring (:func:`~sunlit.shade.back_light`)."""
        r = self.rays
        nodes_ad = matmul(r.nodes, np.hstack([sun.nodes.ambient, sun.nodes.direct]))
        amb = np.pi * (r.sky @ sun.sky + nodes_ad[:, :3] + r.ground[:, None] * sun.ground.ambient[None, :])
        dirc = np.pi * (nodes_ad[:, 3:] + r.ground[:, None] * sun.ground.direct[None, :])
        dirc = dirc - r.site_matrix @ self._site_shadow(sun.sun_dir)
        amb, dirc = amb + back.ambient, dirc + back.direct
        return LinearLight(self.smooth @ amb, np.maximum(self.smooth @ dirc, 0.0))

    def _site_shadow(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """Per site hit, per unit Pd, ``pi`` times the sun radiance the objects take from it (R, 3):
        ``rho * n.l`` where the objects, and not the site, stand between the hit and the sun."""
        r = self.rays
        out = np.zeros((len(r.site_node), 3))
        if sun_dir[2] <= 0 or not len(out):
            return out
        ndl = r.site_normal @ sun_dir
        rel = r.site_position - self.centre
        along = rel @ sun_dir
        near = (ndl > 0) & (np.einsum("ij,ij->i", rel, rel) - along * along <= self.radius ** 2) & \
            (along <= self.radius)
        idx = np.flatnonzero(near)
        if not len(idx):
            return out
        org = self.objects.offset(r.site_position[idx], r.site_normal[idx])
        rays = np.broadcast_to(sun_dir, (len(idx), 3))
        taken = self.objects.occluded(org, rays)
        if taken.any():
            idx, org = idx[taken], org[taken]
            taken = ~self.scene.occluded(org, rays[: len(idx)])
            idx = idx[taken]
        out[idx] = self.node_albedo[r.site_node[idx]] * ndl[idx, None]
        return out


__all__ = ["GATHER_RAYS", "HemisphereRays", "gather_rays", "smoothing_matrix", "ObjectLight"]
