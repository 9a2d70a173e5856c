"""The light-transport cache of SPEC §2: surface nodes, sky bins and, per
point, where its cosine-weighted hemisphere rays end.

Every point set (panorama pixels, camera pixels, the nodes themselves) gets
two sparse matrices with rows summing to at most 1:

- ``sky``  (points x bins): fraction of the point's cosine-weighted rays that
  escape the scene into each direction bin of the whole sphere.
- ``hits`` (points x nodes): fraction that end on each surface node.

Then the irradiance a point receives from distant radiance ``L_bins`` and
node radiance ``L_nodes`` is ``pi * (sky @ L_bins + hits @ L_nodes)``, and the
multi-bounce transfer terms ``b_a``, ``b_d`` are a few sparse products
(:func:`bounce_terms`). A sun move changes only the nodes' direct term.

Nodes are surfels: mesh-surface samples binned into voxels whose size grows
with distance from the viewpoints, one node per voxel and facing side. A ray
hit is snapped to its node by the same voxel key, so no nearest-neighbour
search is needed on the hot path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .conventions import equirect_directions
from .geometry import RayCaster, hemisphere_gather
from .io.meshes import Mesh
from .linalg import matmul

SKY_BINS_ROWS = 44          # ~4 degree bins over the whole sphere; even, so a row edge is the horizon
SKY_BINS_COLS = 2 * SKY_BINS_ROWS   # an equirect grid (SPEC §3, heading 0)


# ---------------------------------------------------------------- sky bins


def sky_bin_coordinates(directions: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each world direction's place in the sky-bin grid, in bins: (row, column), (N,) each, bin ``r``'s
    rows in ``[r, r + 1)`` and bin ``c``'s columns in ``[c, c + 1)`` (columns in ``[0, cols]``).

    Bins are an equirect grid with heading 0: row ``r`` spans polar angles
    ``[r, r+1) * pi/rows`` from the zenith, column ``c`` spans azimuths
    ``[c, c+1) * 2pi/cols - pi`` clockwise from north.
    """
    d = np.asarray(directions)
    theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    az = np.arctan2(d[:, 0], d[:, 1])
    return theta * (SKY_BINS_ROWS / np.pi), ((az / (2 * np.pi)) + 0.5) * SKY_BINS_COLS


def sky_bin_index(directions: NDArray) -> NDArray[np.int64]:
    """Bin of each world direction, (N,) int64 in ``[0, rows*cols)`` (:func:`sky_bin_coordinates`)."""
    row_f, col_f = sky_bin_coordinates(directions)
    row = np.minimum(row_f.astype(np.int64), SKY_BINS_ROWS - 1)
    col = col_f.astype(np.int64) % SKY_BINS_COLS
    return row * SKY_BINS_COLS + col


def sky_bin_directions() -> NDArray[np.float64]:
    """Centre direction of every bin, (rows*cols, 3) world ENU (the equirect pixel centres)."""
    return equirect_directions(SKY_BINS_ROWS).reshape(-1, 3)


def upper_bins() -> NDArray[np.bool_]:
    """(rows*cols,) True for bins above the horizon (the sky proper)."""
    rows = np.repeat(np.arange(SKY_BINS_ROWS), SKY_BINS_COLS)
    return (rows + 0.5) < SKY_BINS_ROWS / 2


# ---------------------------------------------------------------- nodes


@dataclass
class NodeLayout:
    """How surface points map to node keys (voxel level, voxel, facing side).

    Voxel size is ``spacing_m * 2**level`` where ``level`` grows by one each
    time the distance to the nearest viewpoint doubles past ``near_m``.
    """

    spacing_m: float
    near_m: float
    viewpoints: NDArray[np.float64]      # (K, 3)
    max_level: int = 12

    def distance(self, points: NDArray) -> NDArray[np.float64]:
        """Distance of each point to the nearest viewpoint, (N,) metres."""
        p = np.asarray(points, dtype=np.float64)
        dist = np.full(len(p), np.inf)
        for v in self.viewpoints:
            dist = np.minimum(dist, np.linalg.norm(p - v, axis=1))
        return dist

    def level(self, distance: NDArray) -> NDArray[np.int64]:
        return np.clip(np.floor(np.log2(np.maximum(distance / self.near_m, 1.0))), 0,
                       self.max_level).astype(np.int64)

    def voxel_size(self, distance: NDArray) -> NDArray[np.float64]:
        return self.spacing_m * np.exp2(self.level(distance))

    def keys(self, points: NDArray, normals: NDArray) -> NDArray[np.int64]:
        """Node key of surface points with normals facing the side of interest.

        Parameters
        ----------
        points, normals : (N, 3) float
            World ENU; normals unit, turned towards the side the point is seen from.

        Returns
        -------
        (N,) int64
            ``tag`` (level*6 + facing side, 7 bits) and the voxel (19 bits per axis).
        """
        p = np.asarray(points, dtype=np.float64)
        level = self.level(self.distance(p))
        size = self.spacing_m * np.exp2(level)
        half = 1 << 18
        cell = np.clip(np.floor(p / size[:, None]).astype(np.int64) + half, 0, 2 * half - 1)
        n = np.asarray(normals)
        axis = np.argmax(np.abs(n), axis=1)
        side = axis * 2 + (n[np.arange(len(n)), axis] < 0)
        tag = level * 6 + side
        return (tag << 57) | (cell[:, 0] << 38) | (cell[:, 1] << 19) | cell[:, 2]


@dataclass
class Nodes:
    """Surface nodes (surfels).

    Attributes
    ----------
    keys : (K,) int64, sorted
    position : (K, 3) float64
        Mean position of the node's samples, world ENU.
    normal : (K, 3) float64
        Unit normal of the node's facing side.
    area : (K,) float64
        Surface area the node stands for, m^2.
    """

    layout: NodeLayout
    keys: NDArray[np.int64]
    position: NDArray[np.float64]
    normal: NDArray[np.float64]
    area: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.keys)

    def tree(self):
        """A k-d tree over the node positions (built once)."""
        if getattr(self, "_tree", None) is None:
            self._tree = cKDTree(self.position)
        return self._tree

    def nearest(self, points: NDArray, normals: NDArray, *, k: int = 8) -> NDArray[np.int64]:
        """Nearest node facing the same way (normal within ~45 degrees) within
        two voxels, else -1: the fallback when a point's own voxel holds no node."""
        k = min(k, len(self))
        dist, idx = self.tree().query(points, k=k, workers=1)
        dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
        limit = 2.0 * np.sqrt(3.0) * self.layout.voxel_size(self.layout.distance(points))
        agree = (np.einsum("ikj,ij->ik", self.normal[idx], normals) > 0.7) & (dist < limit[:, None])
        first = np.argmax(agree, axis=1)
        return np.where(agree.any(axis=1), idx[np.arange(len(points)), first], -1)

    def locate(self, points: NDArray, normals: NDArray) -> NDArray[np.int64]:
        """Node of each surface point: its voxel's node, else (a sliver of surface whose voxel
        holds no node) the nearest node facing the same way; -1 where there is none."""
        idx = self.lookup(self.layout.keys(points, normals))
        lost = idx < 0
        if lost.any():
            idx[lost] = self.nearest(points[lost], normals[lost])
        return idx

    def lookup(self, keys: NDArray[np.int64]) -> NDArray[np.int64]:
        """Node index of each key, -1 where no node has it."""
        idx = np.searchsorted(self.keys, keys)
        idx = np.minimum(idx, len(self.keys) - 1)
        found = self.keys[idx] == keys
        return np.where(found, idx, -1)


def build_nodes(mesh: Mesh, layout: NodeLayout, *, samples_per_node: float = 4.0,
                max_samples: int = 4_000_000, rng: np.random.Generator) -> Nodes:
    """Sample the mesh surface area-uniformly (denser near the viewpoints) and bin into nodes.

    Both faces of every triangle get nodes: meshes need not be closed or
    consistently wound, and a node nobody sees costs only its own rays.
    """
    tri = mesh.triangles
    areas = mesh.face_areas()
    normals = mesh.face_normals()
    good = areas > 0
    tri, areas, normals = tri[good], areas[good], normals[good]
    # density for the finest voxel the triangle reaches (its nearest point to a viewpoint,
    # bounded by the circumscribing sphere), then thinned to each sample's own voxel size
    centroid = tri.mean(axis=1)
    radius = np.max(np.linalg.norm(tri - centroid[:, None, :], axis=2), axis=1)
    near = np.maximum(layout.distance(centroid) - radius, 0.0)
    size_min = layout.voxel_size(near)
    want = areas / size_min ** 2 * samples_per_node
    total = want.sum()
    if total > max_samples:
        want *= max_samples / total
    count = np.maximum(1, np.floor(want + rng.random(len(want)))).astype(np.int64)
    face = np.repeat(np.arange(len(tri)), count)
    u, v = rng.random(len(face)), rng.random(len(face))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    keep = rng.random(len(face)) < (size_min[face] / layout.voxel_size(layout.distance(pts))) ** 2
    keep |= np.r_[True, face[1:] != face[:-1]]          # every triangle keeps one sample
    face, pts = face[keep], pts[keep]
    kept = np.bincount(face, minlength=len(tri))
    nrm = normals[face]
    sample_area = (areas / np.maximum(kept, 1))[face]
    pts2 = np.concatenate([pts, pts])
    nrm2 = np.concatenate([nrm, -nrm])
    area2 = np.concatenate([sample_area, sample_area])
    keys = layout.keys(pts2, nrm2)
    uniq, inverse = np.unique(keys, return_inverse=True)
    k = len(uniq)
    weight = np.bincount(inverse, weights=area2, minlength=k)
    pos = np.stack([np.bincount(inverse, weights=pts2[:, i] * area2, minlength=k) for i in range(3)], 1)
    pos /= weight[:, None]
    nsum = np.stack([np.bincount(inverse, weights=nrm2[:, i] * area2, minlength=k) for i in range(3)], 1)
    nlen = np.linalg.norm(nsum, axis=1, keepdims=True)
    nrm_out = np.divide(nsum, nlen, out=np.zeros_like(nsum), where=nlen > 0)
    # pull each node's position onto a sample of it (the mean of a curved patch floats off)
    return Nodes(layout, uniq, pos, nrm_out, weight)


# ---------------------------------------------------------------- gathering


@dataclass
class LightTransport:
    """Where the hemisphere rays of one point set end (rows sum to <= 1).

    Attributes
    ----------
    sky : (P, bins) csr float32
        Fraction of cosine-weighted rays escaping into each sky bin.
    hits : (P, nodes) csr float32
        Fraction ending on each node.
    lost : (P,) float32
        Fraction ending on a surface with no node (snapped to nothing).
    rays : int
        Rays per point: every entry of ``sky`` and ``hits`` is a whole number of ``1/rays`` (how the
        cache stores them); 0 where not known.
    """

    sky: sp.csr_matrix
    hits: sp.csr_matrix
    lost: NDArray[np.float32]
    rays: int = 0

    def sky_visibility(self) -> NDArray[np.float32]:
        """Cosine-weighted fraction of the hemisphere that sees the sky (upper bins)."""
        return np.asarray(self.sky[:, upper_bins()].sum(axis=1), dtype=np.float32).ravel()


def gather(caster: RayCaster, points: NDArray, normals: NDArray, nodes: Nodes, n_rays: int,
           rng: np.random.Generator, *, progress: Callable[[int], None] | None = None) -> LightTransport:
    """Cast ``n_rays`` cosine rays per point; bin misses by direction and snap hits to nodes.

    Parameters
    ----------
    points, normals : (P, 3) float
        Surface points and unit normals facing the side to integrate over.
    """
    n_bins = SKY_BINS_ROWS * SKY_BINS_COLS
    weight = np.float32(1.0 / n_rays)
    nodes.tree()   # build the fallback search tree once, before the threads share it

    def consume(index, dirs, hit_points, hits):
        s, e = int(index[0]), int(index[-1]) + 1
        local = index - s
        miss = ~hits.hit
        sky = sp.csr_matrix((np.full(int(miss.sum()), weight), (local[miss], sky_bin_index(dirs[miss]))),
                            shape=(e - s, n_bins), dtype=np.float32)
        hp, hn = hit_points[~miss], hits.normal[~miss]
        node = nodes.locate(hp, hn)
        ok = node >= 0
        rows_hit = local[~miss]
        hit = sp.csr_matrix((np.full(int(ok.sum()), weight), (rows_hit[ok], node[ok])),
                            shape=(e - s, len(nodes)), dtype=np.float32)
        lost = np.bincount(rows_hit[~ok], minlength=e - s).astype(np.float32) * weight
        return sky, hit, lost

    parts = hemisphere_gather(caster, np.asarray(points, dtype=np.float64), np.asarray(normals, dtype=np.float64),
                              n_rays, rng, consume, progress=progress)
    if not parts:
        return LightTransport(sp.csr_matrix((0, n_bins), dtype=np.float32),
                              sp.csr_matrix((0, len(nodes)), dtype=np.float32), np.zeros(0, np.float32), n_rays)
    sky, hits = (sp.vstack([p[i] for p in parts], format="csr") for i in (0, 1))
    for m in (sky, hits):   # k rays summed one by one -> k/n exactly as the cache will give it back
        m.data = np.rint(m.data * np.float32(n_rays)).astype(np.float32) * weight
    return LightTransport(sky, hits, np.concatenate([p[2] for p in parts]), n_rays)


# ---------------------------------------------------------------- light transport


def _per_source(node_albedo: NDArray, sources: NDArray) -> NDArray[np.float32]:
    """The (K, 3) albedo repeated for each RGB source side by side in ``sources`` (K, 3 m)."""
    rho = np.asarray(node_albedo, dtype=np.float32)
    reps = sources.shape[1] // rho.shape[1]
    return rho if reps == 1 else np.tile(rho, (1, reps))


def node_bounce(node_transfer: LightTransport, node_albedo: NDArray, node_source: NDArray, *,
                bounces: int) -> NDArray[np.float32]:
    """Irradiance per unit of a source that reaches nodes via other surfaces.

    Solves ``B = T (rho * (S + B))`` by ``bounces`` Jacobi steps, where ``T`` is
    the nodes' hit matrix, ``rho`` the node albedo and ``S`` the nodes' own
    irradiance from the source (per unit of the source's strength).

    Parameters
    ----------
    node_albedo : (K, 3) float
    node_source : (K, 3 m) float
        ``m`` sources side by side (RGB each): the hit matrix is read once for
        all of them (its traversal, not the columns, is the cost).
    bounces : int
        Number of inter-reflections beyond the first (0 = one bounce).

    Returns
    -------
    (K, 3 m) float32
        ``B``, the bounce irradiance per unit source.
    """
    src = np.asarray(node_source, dtype=np.float32)
    rho = _per_source(node_albedo, src)
    b = matmul(node_transfer.hits, rho * src)
    for _ in range(bounces):
        b = matmul(node_transfer.hits, rho * (src + b))
    return np.asarray(b, dtype=np.float32)


def gather_bounce(point_transfer: LightTransport, node_albedo: NDArray, node_source: NDArray,
                  node_bounce_irr: NDArray) -> NDArray[np.float32]:
    """Bounce irradiance at points: ``hits @ (rho * (S + B))`` (SPEC §2 ``b_a``/``b_d``), (P, 3 m)
    for ``m`` sources side by side in ``node_source`` and ``node_bounce_irr`` (K, 3 m)."""
    rho = _per_source(node_albedo, node_source)
    return np.asarray(matmul(point_transfer.hits, rho * (node_source + node_bounce_irr)), dtype=np.float32)
