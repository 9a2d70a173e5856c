"""Ray casting on Open3D's RaycastingScene (Embree): hits, sky and sun visibility.

All rays are cast in chunks; numpy ray generation is vectorised per chunk.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .linalg import runs_alone
from .tolerances import tol

CHUNK_RAYS = 1 << 20


@dataclass
class Hits:
    """First hits of a batch of rays.

    Attributes
    ----------
    distance : (N,) float32
        Hit distance in metres; ``inf`` for a miss.
    normal : (N, 3) float32
        Unit geometric normal at the hit, turned to face the ray origin; NaN
        for a miss.
    triangle : (N,) int64
        Index of the hit triangle, -1 for a miss.
    barycentric : (N, 2) float32 or None
        ``(u, v)`` of the hit in its triangle (the point is
        ``(1-u-v)*a + u*b + v*c``), when asked for.
    """

    distance: NDArray[np.float32]
    normal: NDArray[np.float32]
    triangle: NDArray[np.int64]
    barycentric: NDArray[np.float32] | None = None

    @property
    def hit(self) -> NDArray[np.bool_]:
        return np.isfinite(self.distance)


ALONE_CHUNK_RAYS = 1 << 16   # Open3D holds the GIL while it casts: ~11 ms of one core per chunk this size


def _threads() -> tuple[int, int]:
    """Embree's threads and the rays per call for this thread's ray queries: every core and
    :data:`CHUNK_RAYS`, or on a thread that runs alone (:func:`sunlit.linalg.run_alone`) one core and
    chunks small enough that the GIL, which Open3D holds while it casts, passes to the frames often."""
    return (1, ALONE_CHUNK_RAYS) if runs_alone() else (0, CHUNK_RAYS)


class RayCaster:
    """A static triangle scene for ray queries.

    Parameters
    ----------
    vertices : (V, 3) float
        World ENU metres.
    faces : (F, 3) int
    """

    def __init__(self, vertices: NDArray, faces: NDArray):
        import open3d as o3d

        self._o3c = o3d.core
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(faces, dtype=np.uint32)))
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.rays_cast = 0
        extent = np.abs(np.asarray(vertices)).max() if len(vertices) else 0.0
        self.offset_m = tol.ray_offset_m + tol.ray_offset_rel * float(extent)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def _rays(self, origins: NDArray, directions: NDArray):
        rays = np.empty((len(origins), 6), dtype=np.float32)
        rays[:, :3] = origins
        rays[:, 3:] = directions
        return self._o3c.Tensor(rays)

    def cast(self, origins: NDArray, directions: NDArray, *, barycentric: bool = False) -> Hits:
        """First hit of each ray; directions must be unit length.

        Parameters
        ----------
        origins, directions : (N, 3) float
        barycentric : bool
            Also return each hit's barycentric coordinates.
        """
        n = len(origins)
        distance = np.empty(n, dtype=np.float32)
        normal = np.empty((n, 3), dtype=np.float32)
        triangle = np.empty(n, dtype=np.int64)
        bary = np.empty((n, 2), dtype=np.float32) if barycentric else None
        threads, chunk = _threads()
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            d = np.asarray(directions[s:e], dtype=np.float32)
            ans = self.scene.cast_rays(self._rays(origins[s:e], d), nthreads=threads)
            t = ans["t_hit"].numpy()
            nn = ans["primitive_normals"].numpy()
            flip = np.einsum("ij,ij->i", nn, d) > 0
            nn[flip] *= -1.0
            miss = ~np.isfinite(t)
            nn[miss] = np.nan
            tri = ans["primitive_ids"].numpy().astype(np.int64)
            tri[miss] = -1
            distance[s:e], normal[s:e], triangle[s:e] = t, nn, tri
            if bary is not None:
                bary[s:e] = ans["primitive_uvs"].numpy()
        self.rays_cast += n
        return Hits(distance, normal, triangle, bary)

    def occluded(self, origins: NDArray, directions: NDArray,
                 max_distance: float | NDArray = np.inf) -> NDArray[np.bool_]:
        """Whether anything lies along each ray before ``max_distance``.

        Parameters
        ----------
        origins, directions : (N, 3) float
            Directions unit length.
        max_distance : float or (N,) float
            Metres; ``inf`` tests the whole ray.
        """
        n = len(origins)
        out = np.empty(n, dtype=bool)
        far = np.broadcast_to(np.asarray(max_distance, dtype=np.float64), (n,))
        threads, chunk = _threads()
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            rays = self._rays(origins[s:e], directions[s:e])
            fars = far[s:e]
            if np.all(np.isinf(fars)):
                out[s:e] = self.scene.test_occlusions(rays, nthreads=threads).numpy()
            else:
                t = self.scene.cast_rays(rays, nthreads=threads)["t_hit"].numpy()
                out[s:e] = t < fars
        self.rays_cast += n
        return out

    def offset(self, points: NDArray, normals: NDArray) -> NDArray[np.float64]:
        """Points pushed off their surface along the normal by the ray offset."""
        return np.asarray(points, dtype=np.float64) + self.offset_m * np.asarray(normals, dtype=np.float64)


def tangent_frames(normals: NDArray) -> tuple[NDArray, NDArray]:
    """Two unit tangents per normal, completing a right-handed frame.

    Parameters
    ----------
    normals : (N, 3) float, unit

    Returns
    -------
    tangent, bitangent : (N, 3) float64
        ``tangent x bitangent = normal`` (Duff et al. 2017, branchless ONB).
    """
    n = np.asarray(normals, dtype=np.float64)
    sign = np.where(n[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, bt


def stratified_cosine_directions(normals: NDArray, n_rays: int,
                                 rng: np.random.Generator) -> NDArray[np.float64]:
    """Cosine-distributed directions about each normal, stratified per point.

    The unit square is split into ``rows x cols`` strata (``rows*cols = n_rays``
    or the nearest factorisation); each point jitters within the strata
    independently, so the estimate is unbiased and its variance far below
    independent sampling.

    Parameters
    ----------
    normals : (N, 3) float, unit
    n_rays : int

    Returns
    -------
    (N, n_rays, 3) float64
        Unit world directions, pdf ``cos(theta)/pi``. Computed in place in two (N, n_rays) buffers and
        the result, not in whole-array temporaries: 1.1 s against 1.3-5 s for the 15 M contact rays of
        a 1080p frame's objects, the same values.
    """
    n = len(normals)
    rows = int(np.floor(np.sqrt(n_rays)))
    while n_rays % rows:
        rows -= 1
    cols = n_rays // rows
    i = np.arange(n_rays)
    u1 = rng.random((n, n_rays), dtype=np.float32).astype(np.float64)
    u1 += (i // cols)[None, :]
    u1 /= rows
    phi = rng.random((n, n_rays), dtype=np.float32).astype(np.float64)
    phi += (i % cols)[None, :]
    phi /= cols
    phi *= np.float32(2.0 * np.pi)
    r = np.sqrt(u1)
    z = np.sqrt(np.maximum(0.0, np.subtract(1.0, u1, out=u1), out=u1), out=u1)
    x = np.cos(phi)
    x *= r
    y = np.sin(phi, out=phi)
    y *= r
    t, b = tangent_frames(normals)
    frame = (t.astype(np.float32), b.astype(np.float32), np.asarray(normals, dtype=np.float32))
    out = np.empty((n, n_rays, 3))
    tmp = r                                         # its last use was y
    for k in range(3):                              # x t + y b + z n, one component at a time
        o = out[:, :, k]
        np.multiply(x, frame[0][:, k, None], out=o)
        o += np.multiply(y, frame[1][:, k, None], out=tmp)
        o += np.multiply(z, frame[2][:, k, None], out=tmp)
    return out


def hemisphere_gather(caster: RayCaster, points: NDArray, normals: NDArray, n_rays: int,
                      rng: np.random.Generator,
                      consume: Callable[[NDArray, NDArray, NDArray, Hits], Any],
                      *, progress: Callable[[int], None] | None = None, threads: int = 2) -> list[Any]:
    """Cast ``n_rays`` cosine-distributed rays from every point, in chunks.

    Each chunk is handed to ``consume(point_index, ray_dirs, hit_points,
    hits)`` with flat arrays over the chunk's rays: ``point_index`` (R,) the
    index of the ray's point; ``ray_dirs`` (R, 3); ``hit_points`` (R, 3)
    (NaN on a miss); ``hits`` the :class:`Hits`. Chunks run on ``threads``
    threads (numpy and Embree release the GIL, so ray generation overlaps
    tracing); the results of ``consume`` come back in chunk order. Each
    chunk has its own random stream spawned from ``rng``: the result does
    not depend on the thread count.

    Parameters
    ----------
    points, normals : (N, 3) float
        Surface points and unit normals facing the side to integrate over.
    """
    n = len(points)
    per_chunk = max(1, CHUNK_RAYS // n_rays)
    starts = list(range(0, n, per_chunk))
    streams = rng.spawn(len(starts)) if starts else []

    def work(k: int):
        s = starts[k]
        e = min(n, s + per_chunk)
        dirs = stratified_cosine_directions(normals[s:e], n_rays, streams[k]).reshape(-1, 3)
        origins = np.repeat(caster.offset(points[s:e], normals[s:e]).astype(np.float32), n_rays, axis=0)
        hits = caster.cast(origins, dirs)
        hit_points = origins + dirs * np.where(hits.hit, hits.distance, np.nan)[:, None]
        index = np.repeat(np.arange(s, e), n_rays)
        out = consume(index, dirs, hit_points, hits)
        if progress is not None:
            progress(e - s)
        return out

    if threads <= 1 or len(starts) <= 1:
        return [work(k) for k in range(len(starts))]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(work, range(len(starts))))


def sky_visibility(caster: RayCaster, points: NDArray, normals: NDArray, *, n_rays: int = 128,
                   rng: np.random.Generator | None = None) -> NDArray[np.float32]:
    """Cosine-weighted fraction of the hemisphere above each point that sees the sky.

    A ray counts as sky when it escapes the scene upwards (positive z): a
    ray escaping below the horizon sees the distant ground, not the sky.

    Parameters
    ----------
    points, normals : (N, 3) float
        Surface points and unit normals.

    Returns
    -------
    (N,) float32
        1 for open horizontal ground; ``(1 + d/sqrt(d^2+h^2))/2`` on the ground
        at distance ``d`` from a long wall of height ``h``.
    """
    rng = rng if rng is not None else np.random.default_rng(0)

    def consume(index, dirs, _hp, hits):
        sky = ~hits.hit & (dirs[:, 2] > 0)
        return np.bincount(index[sky], minlength=len(points))

    counts = sum(hemisphere_gather(caster, np.asarray(points, np.float64), np.asarray(normals, np.float64),
                                   n_rays, rng, consume), np.zeros(len(points), np.int64))
    return (counts / n_rays).astype(np.float32)


def sun_visibility(caster: RayCaster, points: NDArray, normals: NDArray,
                   sun_dir: NDArray) -> NDArray[np.float32]:
    """1 where the sun reaches a point, 0 where scene geometry shadows it.

    Points facing away from the sun (``n . l <= 0``) get 0: they are in their
    own shadow. NaN points (sky) get NaN.

    Parameters
    ----------
    points, normals : (N, 3) float
    sun_dir : (3,) float, unit, towards the sun
    """
    out = np.full(len(points), np.nan, dtype=np.float32)
    l = np.asarray(sun_dir, dtype=np.float64)
    _, chunk = _threads()
    # a chunk at a time, end to end: on a thread that runs alone no step holds the GIL for long
    for s in range(0, len(points), chunk):
        p = np.asarray(points[s:s + chunk], dtype=np.float64)
        n = np.asarray(normals[s:s + chunk], dtype=np.float64)
        valid = np.isfinite(p @ np.ones(3))        # all three coordinates finite (a product: 10x faster)
        facing = valid & (n @ l > 0)
        part = out[s:s + chunk]
        part[valid] = 0.0
        if facing.any() and l[2] > -1.0:
            idx = np.nonzero(facing)[0]
            origins = caster.offset(p[idx], n[idx])
            dirs = np.broadcast_to(l.astype(np.float32), (len(idx), 3))
            part[idx] = (~caster.occluded(origins, dirs)).astype(np.float32)
    return out


def visible_from(caster: RayCaster, viewpoint: NDArray, points: NDArray) -> NDArray[np.bool_]:
    """Whether each point is seen from ``viewpoint`` (first hit is the point itself).

    Parameters
    ----------
    viewpoint : (3,) float
    points : (N, 3) float, NaN allowed (-> False)
    """
    p = np.asarray(points, dtype=np.float64)
    out = np.zeros(len(p), dtype=bool)
    valid = np.all(np.isfinite(p), axis=1)
    if not valid.any():
        return out
    v = p[valid] - viewpoint
    dist = np.linalg.norm(v, axis=1)
    d = v / np.maximum(dist, tol.tiny)[:, None]
    origins = np.broadcast_to(np.asarray(viewpoint, dtype=np.float32), d.shape)
    t = caster.cast(origins, d).distance
    out[valid] = t >= dist * (1.0 - tol.visible_rel) - tol.visible_abs_m
    return out


def cast_view(caster: RayCaster, origin: NDArray, directions: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Hit position, normal and depth of the rays of a view (panorama or camera).

    Parameters
    ----------
    origin : (3,) float
    directions : (..., 3) float, unit

    Returns
    -------
    position : (..., 3) float32, NaN where the ray sees sky.
    normal : (..., 3) float32, facing the viewer, NaN where sky.
    depth : (...) float32, distance to the hit, ``inf`` where sky.
    """
    shape = directions.shape[:-1]
    d = directions.reshape(-1, 3).astype(np.float32)
    o = np.broadcast_to(np.asarray(origin, dtype=np.float32), d.shape)
    hits = caster.cast(o, d)
    pos = (o + d * np.where(hits.hit, hits.distance, np.nan)[:, None]).astype(np.float32)
    return pos.reshape(shape + (3,)), hits.normal.reshape(shape + (3,)), hits.distance.reshape(shape)


def denoise_operator(position: NDArray, normal: NDArray, footprint_m: NDArray | float, *, radius_px: int = 3,
                     wrap_columns: bool = False, normal_cos: float = 0.9) -> sp.csr_matrix:
    """The edge-aware smoothing of :func:`denoise_map` as a sparse matrix over the surface pixels.

    Row ``i`` holds the normalised weights of pixel ``i``'s window neighbours
    on the same surface: Gaussian in 3D distance (sigma = 2 pixel
    footprints), zero across a normal change or onto sky. Being linear, it
    can be applied to any per-pixel estimate at the cost of a sparse product.

    Parameters
    ----------
    position, normal : (H, W, 3) float
        World ENU; NaN where sky.
    footprint_m : (H, W) float or float
        Size of a pixel on the surface (distance times pixel angle), metres.
    wrap_columns : bool
        True for an equirect panorama (columns wrap around in azimuth).

    Returns
    -------
    (P, P) scipy.sparse.csr_matrix, float32
        Over the surface pixels in row-major order (``np.isfinite(position).all(-1)``).
    """
    h, w = position.shape[:2]
    valid = np.all(np.isfinite(position), axis=-1)
    order = np.full((h, w), -1, dtype=np.int64)
    order[valid] = np.arange(int(valid.sum()))
    pos = np.where(valid[..., None], position, 0.0).astype(np.float32)
    nrm = np.where(valid[..., None], normal, 0.0).astype(np.float32)
    fp = np.broadcast_to(np.asarray(footprint_m, dtype=np.float32), (h, w))
    inv2s2 = 1.0 / (2.0 * (2.0 * np.maximum(fp, tol.min_footprint_m)) ** 2)
    rr, cc = np.nonzero(valid)                      # the surface pixels: row i of the matrix is pixel i
    n, window = len(rr), (2 * radius_px + 1) ** 2
    # each pixel's window neighbours side by side (n, window): the rows of the matrix, built as CSR directly
    # (COO triples with int64 rows and columns, converted and then scaled by a diagonal product, made most of
    # the first 1080p frame's peak: its traced arrays peaked at 8.2 GB, 3.5 GB since, with the sky product's
    # copy gone too)
    other = np.empty((n, window), np.int64 if n >= 2 ** 31 else np.int32)
    ok = np.empty((n, window), bool)
    wgt = np.empty((n, window), np.float32)
    k = 0
    for dy in range(-radius_px, radius_px + 1):
        for dx in range(-radius_px, radius_px + 1):
            r2 = rr + dy
            c2 = (cc + dx) % w if wrap_columns else cc + dx
            inside = (r2 >= 0) & (r2 < h) & (c2 >= 0) & (c2 < w)
            r2c, c2c = np.clip(r2, 0, h - 1), np.clip(c2, 0, w - 1)
            other[:, k] = order[r2c, c2c]
            ok[:, k] = inside & (other[:, k] >= 0) & (np.sum(nrm[r2c, c2c] * nrm[rr, cc], axis=-1) > normal_cos)
            wgt[:, k] = np.exp(-np.sum((pos[r2c, c2c] - pos[rr, cc]) ** 2, axis=-1) * inv2s2[rr, cc])
            k += 1
    indptr = np.concatenate([[0], np.cumsum(ok.sum(axis=1))])
    m = sp.csr_matrix((wgt[ok], other[ok], indptr), shape=(n, n))
    del other, ok, wgt
    m.sum_duplicates()          # neighbours in column order: its product reads x in order (20 % faster)
    norm = np.asarray(m.sum(axis=1)).ravel()
    inv = np.where(norm > 0, 1.0 / np.maximum(norm, tol.min_weight_sum), 0.0).astype(np.float32)
    m.data *= np.repeat(inv, np.diff(m.indptr))
    m.eliminate_zeros()         # weights that underflow (a product of matrices keeps none)
    return m


def denoise_map(values: NDArray, position: NDArray, normal: NDArray, footprint_m: NDArray | float, *,
                radius_px: int = 3, wrap_columns: bool = False, normal_cos: float = 0.9) -> NDArray[np.float32]:
    """Edge-aware smoothing of a per-pixel Monte Carlo estimate over the same surface.

    Each pixel averages the pixels of a ``(2r+1)^2`` window that lie on the
    same surface (:func:`denoise_operator`). Sky visibility and irradiance
    vary slowly along a surface, so this trades a little blur for an
    effective sample count ~ the window's pixel count.

    Parameters
    ----------
    values : (H, W) or (H, W, C) float
        The noisy map; NaN where there is no surface.
    position, normal : (H, W, 3) float
        World ENU; NaN where sky.
    footprint_m : (H, W) float or float
        Size of a pixel on the surface (distance times pixel angle), metres.
    wrap_columns : bool
        True for an equirect panorama (columns wrap around in azimuth).

    Returns
    -------
    Same shape as ``values``, float32; NaN stays NaN.
    """
    v = np.asarray(values, dtype=np.float32)
    squeeze = v.ndim == 2
    if squeeze:
        v = v[..., None]
    valid = np.all(np.isfinite(position), axis=-1) & np.all(np.isfinite(v), axis=-1)
    pos = np.where(valid[..., None], position, np.nan)
    op = denoise_operator(pos, normal, footprint_m, radius_px=radius_px, wrap_columns=wrap_columns,
                          normal_cos=normal_cos)
    out = np.full(v.shape, np.nan, dtype=np.float32)
    out[valid] = op @ v[valid]
    return out[..., 0] if squeeze else out
