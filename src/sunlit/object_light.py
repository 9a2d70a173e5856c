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

The same tracer serves the background points next to the objects
(:func:`contact_rays`: the light the objects block and send back) and the
glossy objects' specular part (:class:`GlossySamples`: rays from GGX's
distribution of visible normals, the sun's highlight), with glTF's
metallic-roughness material (:func:`material`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .geometry import RayCaster, stratified_cosine_directions, tangent_frames
from .lighting import LinearLight, SunState
from .linalg import matmul, unique_rows
from .probes import Probes
from .tolerances import tol
from .transfer import Nodes, sky_bin_index, upper_bins

GATHER_RAYS = 128           # per object sample
CONTACT_RAYS = 64           # per background point near the objects
CONTACT_ALBEDO_GROUPS = 3   # objects with at most this many albedos fold their back light per albedo
SMOOTH_RADIUS = 0.02        # samples within this share of the objects' radius are averaged ...
SMOOTH_COS = 0.9            # ... when their normals are within ~25 degrees of each other
CONTACT_SMOOTH_PX = 2.5     # contact occlusion averaged over this many of a pixel's footprints ...
CONTACT_SMOOTH_SHARE = 0.3  # ... at most this share of the distance to the nearest object its rays hit
SHADOW_CELL = 0.02          # the objects' shadow on the site points the rays end on: tested per cell of this
                            # share of the objects' radius


@dataclass
class HemisphereRays:
    """Rays from N points and where each ends, as sparse matrices of the rays' weights (``1 / rays`` for
    cosine gather and contact rays, the GGX estimator's for glossy ones).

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
    hit_diffuse: NDArray | None = None  # the albedo that scatters the sun diffusely (a metal's is 0)
    hit_vertices: sp.csr_matrix | None = None   # (H, object vertices): each hit's barycentric weights


@dataclass
class ObjectSurfaces:
    """The objects' triangles as the rays need them: the combined caster holds the scene's faces first,
    then these (their vertex indices the objects' own)."""

    faces: NDArray[np.int64]            # (F, 3)
    n_vertices: int
    albedo: NDArray                     # (F, 3): what a hit reflects of an even surround
    diffuse: NDArray                    # (F, 3): what it scatters of the sun (a metal's is 0)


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
    hit_diffuse: NDArray
    hit_vertices: sp.csr_matrix


def trace(combined: RayCaster, n_scene_faces: int, nodes: Nodes, objects: ObjectSurfaces | None, points: NDArray,
          normals: NDArray, dirs: NDArray, owner: NDArray) -> RayEnds:
    """Cast rays ``dirs`` (R, 3) from ``points[owner]`` (moved off their surface along ``normals``) against
    ``combined``: the scene's faces first, then the ``objects``' (None: the scene alone)."""
    up = upper_bins()
    up_index = np.cumsum(up) - 1
    origins = combined.offset(points, normals)[owner]
    first = combined.cast(origins, dirs, barycentric=objects is not None)
    miss = np.flatnonzero(~first.hit)
    bins = sky_bin_index(dirs[miss])
    above = up[bins]
    site = np.flatnonzero(first.hit & (first.triangle < n_scene_faces))
    site_pos = origins[site] + dirs[site] * first.distance[site, None]
    site_nrm = first.normal[site].astype(np.float64)
    node = nodes.locate(site_pos, site_nrm)
    ok = node >= 0
    on_obj = np.flatnonzero(first.triangle >= n_scene_faces)
    tri = first.triangle[on_obj] - n_scene_faces
    if objects is None:
        albedo = diffuse = np.zeros((0, 3), np.float32)
        bary = sp.csr_matrix((0, 0))
    else:
        albedo, diffuse = objects.albedo[tri], objects.diffuse[tri]
        uv = first.barycentric[on_obj].astype(np.float64)
        w = np.stack([1.0 - uv.sum(axis=1), uv[:, 0], uv[:, 1]], axis=1)
        bary = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(len(tri)), 3), objects.faces[tri].ravel())),
                             shape=(len(tri), objects.n_vertices))
    return RayEnds(len(points), len(nodes), owner, miss[above], up_index[bins[above]], miss[~above], site[ok], node[ok],
                   site_pos[ok], site_nrm[ok], on_obj, origins[on_obj] + dirs[on_obj] * first.distance[on_obj, None],
                   first.normal[on_obj].astype(np.float64), albedo, diffuse, bary)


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
                          ends.hit_position, ends.hit_normal, ends.hit_albedo, ends.hit_diffuse, ends.hit_vertices)


def gather_rays(combined: RayCaster, n_scene_faces: int, nodes: Nodes, objects: ObjectSurfaces, points: NDArray,
                normals: NDArray, *, seed: int, n_rays: int = GATHER_RAYS,
                geometric: NDArray | None = None) -> HemisphereRays:
    """``n_rays`` stratified cosine rays about each point's shading normal, each weighing ``1 / n_rays``;
    with the points' ``geometric`` (face) normals, a ray into the surface weighs 0 (no light comes from
    inside an object: where a smooth normal tilts away from its face, part of its hemisphere is dark,
    as in a path tracer) and the rays leave from off the face."""
    dirs = stratified_cosine_directions(normals, n_rays, np.random.default_rng(seed)).reshape(-1, 3)
    owner = np.arange(len(dirs)) // n_rays
    weight = np.full(len(dirs), 1.0 / n_rays)
    off = normals
    if geometric is not None:
        outward = np.einsum("ij,ij->i", dirs, geometric[owner]) > 0
        dirs, owner, weight, off = dirs[outward], owner[outward], weight[outward], geometric
    return weighted(trace(combined, n_scene_faces, nodes, objects, points, off, dirs, owner), weight)


def contact_rays(combined: RayCaster, scene: RayCaster, n_scene_faces: int, nodes: Nodes, objects: ObjectSurfaces,
                 points: NDArray, normals: NDArray, *, seed: int, n_rays: int = CONTACT_RAYS) -> HemisphereRays:
    """Cosine rays from background points near the objects, those whose first hit is an object: that hit
    (``hit_*``), and where the plain scene would have sent the ray (``sky``, ``ground``, ``nodes``: the
    light the objects take away), each ray weighing ``1 / n_rays``."""
    n = len(points)
    dirs = stratified_cosine_directions(normals, n_rays, np.random.default_rng(seed)).reshape(-1, 3)
    owner = np.arange(len(dirs)) // n_rays
    first = trace(combined, n_scene_faces, nodes, objects, points, normals, dirs, owner)
    blocked = first.hit
    plain = trace(scene, scene.n_faces, nodes, None, points, normals, dirs[blocked], owner[blocked])
    w = 1.0 / n_rays
    rays = weighted(plain, np.full(len(blocked), w))
    hit_m = sp.csr_matrix((np.full(len(blocked), w), (owner[blocked], np.arange(len(blocked)))),
                          shape=(n, len(blocked)))
    none = np.zeros(0, np.int64)
    return HemisphereRays(rays.sky, rays.ground, rays.nodes, sp.csr_matrix((n, 0)), np.zeros((0, 3)),
                          np.zeros((0, 3)), none, hit_m, first.hit_position, first.hit_normal, first.hit_albedo,
                          first.hit_diffuse, first.hit_vertices)


def light_sets(light: LinearLight) -> NDArray:
    """A :class:`LinearLight`'s two parts side by side, (N, 6): one sparse product gives both."""
    return np.hstack([np.reshape(light.ambient, (-1, 3)), np.reshape(light.direct, (-1, 3))])


def back_light(c: HemisphereRays, folds: list, probe_sets: NDArray, sun: SunState,
               vertex_sun: NDArray) -> tuple[NDArray, NDArray]:
    """What rays that end on an object bring back, per unit Pa and Pd, (N, 3) each (``pi`` times their mean
    radiance): the hits' albedo times the probes' irradiance there (``folds``, :func:`fold_back`, times
    ``probe_sets``, the probes' SH sets as :func:`light_sets`, float32: a
    glossy hit taken as reflecting an even surround) and their diffuse albedo times the sun where it
    reaches them (a metal's reflection of the sun goes one way, seldom along the ray), that reach being
    the objects' vertices' sun visibility ``vertex_sun`` (V,) interpolated to each hit."""
    back = np.zeros((c.hit_matrix.shape[0], 6))
    for columns, scale, m in folds:
        back[:, columns] += matmul(m, probe_sets[:, columns]) * scale
    back_a, back_d = back[:, :3], back[:, 3:]
    if sun.sun_dir[2] > 0 and len(c.hit_normal):
        sun_term = np.maximum(c.hit_normal @ sun.sun_dir, 0.0) * (c.hit_vertices @ vertex_sun)
        back_d = back_d + c.hit_matrix @ (c.hit_diffuse * sun_term[:, None])
    return back_a, back_d


def fold_back(c: HemisphereRays, probes: Probes) -> list[tuple[NDArray, NDArray, sp.csr_matrix]]:
    """Static (the hits do not move): the light the objects send back along the rays is hit matrix x
    hit albedo x the probes' SH irradiance at the hits, folded into (points, probe coefficients)
    matrices that a sun move multiplies by the probe sets, instead of evaluating the irradiance at
    every hit.

    Each fold is (columns of the six Pa, Pd outputs it gives, their scale, matrix): objects of a
    few albedos get one per albedo, all six columns in one pass scaled by the albedo; others one
    per channel (its Pa and Pd columns) with the albedo inside. float32: a third less to read.
    """
    irr = probes.irradiance_operator(c.hit_position, c.hit_normal)
    albedos, group = unique_rows(c.hit_albedo)
    if len(albedos) <= CONTACT_ALBEDO_GROUPS:
        return [(np.arange(6), np.tile(a.astype(np.float64), 2),
                 (c.hit_matrix[:, group == g] @ irr[group == g]).tocsr().astype(np.float32))
                for g, a in enumerate(albedos)]
    return [(np.array([k, 3 + k]), np.ones(2),
             (c.hit_matrix @ sp.diags(c.hit_albedo[:, k].astype(np.float64)) @ irr)
             .tocsr().astype(np.float32)) for k in range(3)]


def smoothing_matrix(points: NDArray, normals: NDArray, radius: float | NDArray) -> sp.csr_matrix:
    """(N, N) row-normalised: each point's average over the points within ``radius`` (one for all, or
    (N,) each its own) whose normals are within ``arccos(SMOOTH_COS)`` of its own (itself included),
    weighted by ``1 - (d / radius)^2``."""
    n = len(points)
    radii = np.broadcast_to(np.asarray(radius, np.float64), (n,))
    if n == 0 or radii.max(initial=0.0) <= 0:
        return sp.identity(n, format="csr")
    tree = cKDTree(points)
    if np.ndim(radius) == 0:
        pairs = tree.query_pairs(float(radius), output_type="ndarray")
        i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
        j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    else:
        near = tree.query_ball_point(points, radii)
        i = np.repeat(np.arange(n), [len(k) for k in near])
        j = np.concatenate([np.asarray(k, np.int64) for k in near]) if n else np.zeros(0, np.int64)
    d2 = np.einsum("ij,ij->i", points[i] - points[j], points[i] - points[j])
    r2 = np.maximum(radii[i] ** 2, tol.tiny)
    w = np.maximum(1.0 - d2 / r2, 0.0) * (np.einsum("ij,ij->i", normals[i], normals[j]) >= SMOOTH_COS)
    w[i == j] = 1.0
    m = sp.csr_matrix((w, (i, j)), shape=(n, n))
    m.eliminate_zeros()
    return sp.diags(1.0 / np.maximum(np.asarray(m.sum(axis=1)).ravel(), tol.tiny)) @ m


def contact_smoothing(rays: HemisphereRays, points: NDArray, normals: NDArray, footprint: NDArray
                      ) -> sp.csr_matrix:
    """The average that takes the noise out of the contact occlusion (:func:`contact_rays`), (N, N).

    Each point's ``CONTACT_RAYS`` rays are drawn independently of its neighbours', so a point half
    occluded carries a binomial error of ~6 % of its light: dark speckles in a shadow, where nothing
    else changes (the path tracer converges to a smooth falloff). Each point is averaged over its
    neighbours on its surface within :data:`CONTACT_SMOOTH_PX` of its pixel's footprint, but no
    further than :data:`CONTACT_SMOOTH_SHARE` of its distance to the nearest object surface its rays
    hit: the occlusion changes on the scale of that distance, so the foot's contact line stays sharp."""
    n = len(points)
    nearest = np.full(n, np.inf)
    if len(rays.hit_position):
        owner = rays.hit_matrix.tocoo()
        d = np.linalg.norm(rays.hit_position[owner.col] - points[owner.row], axis=1)
        np.minimum.at(nearest, owner.row, d)
    radius = np.minimum(CONTACT_SMOOTH_PX * footprint, CONTACT_SMOOTH_SHARE * nearest)
    return smoothing_matrix(points, normals, radius)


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
        self._cell_pos, self._cell_nrm, self._cell_of = _cells(rays.site_position, rays.site_normal,
                                                               SHADOW_CELL * self.radius)
        self._rel = self._cell_pos - self.centre                  # static: the cells' offsets from the centre
        self._rel2 = np.einsum("ij,ij->i", self._rel, self._rel)

    def irradiance(self, sun: SunState, back: LinearLight, node_sets: NDArray) -> LinearLight:
        """Each sample's irradiance (N, 3) per unit ``Pa`` and ``Pd`` for this sun, without its own sun term
        (the compositor adds ``n.l`` times exact visibility); ``back`` is what the rays that end on an
        object bring (:func:`back_light`); ``node_sets``: :func:`light_sets` of the sun's nodes."""
        r = self.rays
        nodes_ad = matmul(r.nodes, node_sets)
        amb = np.pi * (r.sky @ sun.sky + nodes_ad[:, :3] + r.ground[:, None] * sun.ground.ambient[None, :])
        dirc = np.pi * (nodes_ad[:, 3:] + r.ground[:, None] * sun.ground.direct[None, :])
        dirc = dirc - r.site_matrix @ self._site_shadow(sun.sun_dir)
        amb, dirc = amb + back.ambient, dirc + back.direct
        return LinearLight(self.smooth @ amb, np.maximum(self.smooth @ dirc, 0.0))

    def _site_shadow(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """Per site hit, per unit Pd, ``pi`` times the sun radiance the objects take from it (R, 3):
        ``rho * n.l`` where the objects, and not the site, stand between the hit and the sun. The hits
        are tested by cells of ``SHADOW_CELL`` of the objects' radius (each cell at its hits' mean point
        and normal): the bounce light it corrects is smooth, the hits are many."""
        r = self.rays
        out = np.zeros((len(r.site_node), 3))
        if sun_dir[2] <= 0 or not len(out):
            return out
        along = self._rel @ sun_dir
        near = np.flatnonzero((self._rel2 - along * along <= self.radius ** 2) & (along <= self.radius))
        if not len(near):
            return out
        taken = np.zeros(len(self._cell_pos), bool)
        org = self.objects.offset(self._cell_pos[near], self._cell_nrm[near])
        rays = np.broadcast_to(sun_dir, (len(near), 3))
        hit = self.objects.occluded(org, rays)
        if hit.any():
            taken[near[hit]] = ~self.scene.occluded(org[hit], rays[: int(hit.sum())])
        shaded = np.flatnonzero(taken[self._cell_of])
        ndl = np.maximum(r.site_normal[shaded] @ sun_dir, 0.0)
        out[shaded] = self.node_albedo[r.site_node[shaded]] * ndl[:, None]
        return out


def _cells(points: NDArray, normals: NDArray, size: float) -> tuple[NDArray, NDArray, NDArray]:
    """Points binned into cubes of ``size``: each cell's mean point and mean (unit) normal, and each
    point's cell."""
    if not len(points):
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    key = np.floor(points / size).astype(np.int64)
    _, cell_of = unique_rows(key)
    n = int(cell_of.max()) + 1
    count = np.bincount(cell_of, minlength=n)[:, None]
    pos = np.stack([np.bincount(cell_of, points[:, k], minlength=n) for k in range(3)], axis=1) / count
    nrm = np.stack([np.bincount(cell_of, normals[:, k], minlength=n) for k in range(3)], axis=1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), tol.tiny)
    return pos, nrm, cell_of


# ---------------------------------------------------------------- glossy: glTF metallic-roughness, GGX

SPECULAR_RAYS = 64          # per glossy sample, from the GGX lobe around the mirror direction
DIELECTRIC_F0 = 0.04        # glTF: a non-metal's reflectance at normal incidence (IOR 1.5)


def smith_g1(cos: NDArray, alpha: NDArray) -> NDArray:
    """Smith's masking of GGX for a direction at ``cos`` to the normal."""
    cos = np.clip(cos, 0.0, 1.0)
    return 2.0 * cos / np.maximum(cos + np.sqrt(alpha ** 2 + (1.0 - alpha ** 2) * cos ** 2), tol.tiny)


def ggx_lobe(normals: NDArray, views: NDArray, alpha: NDArray, n_rays: int, rng: np.random.Generator
             ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Directions sampled from GGX's distribution of visible normals (Heitz 2018), reflected: per sample
    ``n_rays`` of them, (N * n_rays, 3), their owners, and the two weights whose sum ``F0 * wa + wb`` is
    the estimator's weight ``F(v.h) G1(l) / n_rays`` with Schlick's ``F = F0 (1 - s) + s``,
    ``s = (1 - v.h)^5``: a ray below the surface weighs 0."""
    n = len(normals)
    t, b = tangent_frames(normals)
    v = np.stack([np.einsum("ij,ij->i", views, t), np.einsum("ij,ij->i", views, b),
                  np.einsum("ij,ij->i", views, normals)], axis=1)
    side = int(np.ceil(np.sqrt(n_rays)))
    cells = (np.arange(n_rays) % side, np.arange(n_rays) // side)
    u1 = ((cells[0][None, :] + rng.random((n, n_rays))) / side).ravel()
    u2 = ((cells[1][None, :] + rng.random((n, n_rays))) / side).ravel()
    a = np.repeat(alpha, n_rays)
    vr = np.repeat(v, n_rays, axis=0)
    vh = np.stack([a * vr[:, 0], a * vr[:, 1], np.maximum(vr[:, 2], 1e-4)], axis=1)
    vh /= np.linalg.norm(vh, axis=1, keepdims=True)
    lensq = vh[:, 0] ** 2 + vh[:, 1] ** 2
    t1 = np.where(lensq[:, None] > 1e-12, np.stack([-vh[:, 1], vh[:, 0], np.zeros_like(lensq)], axis=1)
                  / np.sqrt(np.maximum(lensq, 1e-12))[:, None], [[1.0, 0.0, 0.0]])
    t2 = np.cross(vh, t1)
    r, phi = np.sqrt(u1), 2.0 * np.pi * u2
    p1, p2 = r * np.cos(phi), r * np.sin(phi)
    s = 0.5 * (1.0 + vh[:, 2])
    p2 = (1.0 - s) * np.sqrt(np.maximum(1.0 - p1 ** 2, 0.0)) + s * p2
    nh = p1[:, None] * t1 + p2[:, None] * t2 + np.sqrt(np.maximum(1.0 - p1 ** 2 - p2 ** 2, 0.0))[:, None] * vh
    h = np.stack([a * nh[:, 0], a * nh[:, 1], np.maximum(nh[:, 2], 1e-6)], axis=1)
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    vdh = np.einsum("ij,ij->i", vr, h)
    lr = 2.0 * vdh[:, None] * h - vr
    owner = np.repeat(np.arange(n), n_rays)
    world = lr[:, :1] * t[owner] + lr[:, 1:2] * b[owner] + lr[:, 2:3] * normals[owner]
    g = np.where(lr[:, 2] > 0, smith_g1(lr[:, 2], a), 0.0) / n_rays
    sch = (1.0 - np.clip(vdh, 0.0, 1.0)) ** 5
    return world, owner, g * (1.0 - sch), g * sch


def sun_highlight(normals: NDArray, views: NDArray, alpha: NDArray, f0: NDArray, sun_dir: NDArray) -> NDArray:
    """GGX's reflection of the sun per unit ``Pd``, radiance (N, 3): ``D G2 F / (4 n.v)`` (the ``n.l`` of
    the irradiance cancels the BRDF's); visibility is the caller's."""
    h = views + sun_dir
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), tol.tiny)
    ndh = np.clip(np.einsum("ij,ij->i", normals, h), 0.0, 1.0)
    ndv = np.clip(np.einsum("ij,ij->i", normals, views), 1e-4, 1.0)
    ndl = normals @ sun_dir
    a2 = alpha ** 2
    d = a2 / (np.pi * (ndh ** 2 * (a2 - 1.0) + 1.0) ** 2)
    g2 = smith_g1(ndv, alpha) * smith_g1(ndl, alpha)
    vdh = np.clip(np.einsum("ij,ij->i", views, h), 0.0, 1.0)
    f = f0 + (1.0 - f0) * ((1.0 - vdh) ** 5)[:, None]
    return np.where((ndl > 0)[:, None], (d * g2 / (4.0 * ndv))[:, None] * f, 0.0)


def material(albedo: NDArray, roughness: NDArray, metallic: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """glTF metallic-roughness at samples: the diffuse albedo, ``F0`` and GGX ``alpha = roughness^2``.

    Lambertian samples (roughness NaN) keep their albedo and get ``F0 = 0``. Glossy ones: diffuse
    ``albedo (1 - metallic)``, ``F0 = mix(0.04, albedo, metallic)``. The diffuse lobe is not dimmed by
    the specular one's Fresnel, as in Disney's principled BSDF and its descendants (Mitsuba's
    ``principled``, Blender's); glTF's ``fresnel_mix`` dims it by ``1 - F``, at most 4 % here.
    """
    glossy = np.isfinite(roughness)
    f0 = np.where(glossy[:, None], DIELECTRIC_F0 * (1.0 - metallic[:, None]) + albedo * metallic[:, None], 0.0)
    diffuse = np.where(glossy[:, None], albedo * (1.0 - metallic[:, None]), albedo)
    alpha = np.where(glossy, np.nan_to_num(roughness, nan=1.0) ** 2, np.nan)
    return diffuse, f0, alpha



class GlossySamples:
    """The specular part of the glossy objects' samples: GGX rays through the scene's transfer (the sky,
    the site's surfaces and the objects themselves as they reflect them, the objects' shadow on the site
    taken off as for the diffuse gather) and the sun's highlight where the sun reaches the sample.

    The estimator's weight is ``F0 * wa + wb`` per ray (:func:`ggx_lobe`), so each sample holds two
    :class:`ObjectLight` of the same rays, one per weight, each per unit ``Pa`` and ``Pd``.
    """

    def __init__(self, index: NDArray, position: NDArray, normal: NDArray, views: NDArray, f0: NDArray,
                 alpha: NDArray, parts: list[tuple[ObjectLight, HemisphereRays, list]]):
        self.index, self.position, self.normal, self.views = index, position, normal, views
        self.f0, self.alpha, self.parts = f0, alpha, parts

    @classmethod
    def build(cls, index: NDArray, position: NDArray, normal: NDArray, views: NDArray, f0: NDArray, alpha: NDArray,
              geometric: NDArray, *, combined: RayCaster, n_scene_faces: int, nodes: Nodes, objects: ObjectSurfaces,
              probes: Probes, light_args: dict, seed: int, n_rays: int = SPECULAR_RAYS,
              traced: dict | None = None) -> GlossySamples | None:
        """The glossy samples ``index`` (positions, shading normals, unit vectors to the camera, ``F0``,
        alpha, face normals); None when there are none. ``light_args``: :class:`ObjectLight`'s other
        arguments. Rays into the face weigh 0 (:func:`gather_rays`). ``traced``: the rays' ends, their two
        weights and the samples' smoothing, by name, when an earlier build left them there (else they are
        traced and left there)."""
        if not len(index):
            return None
        traced = {} if traced is None else traced
        if "ends" not in traced:
            dirs, owner, wa, wb = ggx_lobe(normal, views, alpha, n_rays, np.random.default_rng(seed))
            keep = np.flatnonzero((wa + wb > 0) & (np.einsum("ij,ij->i", dirs, geometric[owner]) > 0))
            traced["weights"] = [wa[keep] / np.pi, wb[keep] / np.pi]   # ObjectLight's pi x mean: the sum itself
            traced["smooth"] = smoothing_matrix(position, normal, light_args["radius"] * SMOOTH_RADIUS)
            traced["ends"] = trace(combined, n_scene_faces, nodes, objects, position, geometric, dirs[keep],
                                   owner[keep])
        parts = []
        for w in traced["weights"]:
            rays = weighted(traced["ends"], w)
            parts.append((ObjectLight(rays, traced["smooth"], **light_args), rays, fold_back(rays, probes)))
        return cls(index, position, normal, views, f0, alpha, parts)

    def radiance(self, sun: SunState, probe_sets: NDArray, node_sets: NDArray, vertex_sun: NDArray,
                 visible: NDArray) -> LinearLight:
        """Each glossy sample's specular radiance toward the camera (n, 3) per unit ``Pa`` and ``Pd``;
        ``visible``: whether the sun reaches each sample; the rest as :func:`back_light` and
        :meth:`ObjectLight.irradiance` take them."""
        la, lb = (light.irradiance(sun, LinearLight(*back_light(rays, folds, probe_sets, sun, vertex_sun)), node_sets)
                  for light, rays, folds in self.parts)
        highlight = sun_highlight(self.normal, self.views, self.alpha, self.f0, sun.sun_dir) * visible[:, None]
        return LinearLight(self.f0 * la.ambient + lb.ambient, self.f0 * la.direct + lb.direct + highlight)


__all__ = ["GATHER_RAYS", "light_sets", "ObjectSurfaces", "HemisphereRays", "RayEnds", "trace", "weighted", "gather_rays", "contact_rays", "back_light",
           "fold_back", "smoothing_matrix", "ObjectLight", "ggx_lobe", "sun_highlight", "material", "GlossySamples"]
