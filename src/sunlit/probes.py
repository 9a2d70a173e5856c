"""Irradiance probes (SPEC §7.2): a bi-level grid of order-2 spherical-harmonic irradiance.

The thesis's irradiance volume (Greger et al. 1998): probes on a coarse grid
over the region the virtual objects may occupy, with every coarse cell that
contains scene geometry subdivided once more. Each probe stores the
irradiance for any normal as 9 spherical-harmonic coefficients per channel
(Ramamoorthi & Hanrahan 2001: ``E(n) = sum A_l L_lm Y_lm(n)``, with
``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_2 = pi / 4``).

What each probe direction sees is found once by ray casting: the sky bin it
escapes into, or the surface node it hits. The radiance arriving from a node
is ``rho/pi * (its irradiance)``, linear in ``Pa`` and ``Pd``; so each probe
keeps two coefficient sets, per unit ``Pa`` and per unit ``Pd`` (the latter,
and the sky's shape, refreshed when the sun moves), and a frame's update is
``S_a * Pa + S_d * Pd``. The sun itself is not in the probes: shading adds it
analytically with exact visibility.

References
----------
Greger, G., Shirley, P., Hubbard, P. M., Greenberg, D. P. (1998), The irradiance volume.
Ramamoorthi, R., Hanrahan, P. (2001), An efficient representation for irradiance environment maps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from .geometry import RayCaster
from .lighting import LinearLight, SunState
from .tolerances import tol
from .transfer import SKY_BINS_COLS, SKY_BINS_ROWS, Nodes, sky_bin_index, upper_bins

# irradiance convolution per band (Ramamoorthi & Hanrahan 2001, eq. 8)
SH_BAND = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
SH_CONVOLUTION = np.array([np.pi, 2 * np.pi / 3, np.pi / 4])[SH_BAND]
BACK_FACE_LIMIT = 0.25   # a probe whose rays hit more back faces than this is inside geometry


def sh_basis(directions: NDArray) -> NDArray[np.float64]:
    """Real spherical harmonics up to order 2 at unit directions, (..., 9).

    Order: Y00, Y1-1 (y), Y10 (z), Y11 (x), Y2-2 (xy), Y2-1 (yz), Y20 (3z^2-1), Y21 (xz), Y22 (x^2-y^2);
    orthonormal over the sphere.
    """
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([
        np.full_like(x, 0.282095),
        0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3.0 * z * z - 1.0), 1.092548 * x * z,
        0.546274 * (x * x - y * y),
    ], axis=-1)


def sphere_directions(n: int) -> NDArray[np.float64]:
    """``n`` near-uniform unit directions (a Fibonacci spiral), (n, 3); each stands for 4 pi / n sr."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5 ** 0.5) * k
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def project_radiance(radiance: NDArray, directions: NDArray) -> NDArray[np.float64]:
    """Irradiance SH coefficients (9, C) of radiance sampled at uniform ``directions`` (D, C)."""
    y = sh_basis(directions)
    lm = y.T @ np.asarray(radiance, dtype=np.float64) * (4.0 * np.pi / len(directions))
    return lm * SH_CONVOLUTION[:, None]


def sh_irradiance(coefficients: NDArray, normals: NDArray) -> NDArray[np.float64]:
    """Irradiance for unit normals from irradiance SH coefficients: (..., 9, C), (..., 3) -> (..., C)."""
    return np.einsum("...k,...kc->...c", sh_basis(normals), coefficients)


# ---------------------------------------------------------------- the grid


@dataclass
class ProbeGrid:
    """Probe positions on a bi-level lattice and how a point finds its eight corners.

    The lattice has spacing ``spacing/2``; coarse probes sit on its even
    points, the refined cells (those that contain geometry) hold all 27 of
    theirs. A query inside a refined cell interpolates between the fine
    probes of its fine sub-cell, elsewhere between the coarse corners.

    Attributes
    ----------
    origin : (3,) float64
    spacing : float
        Coarse cell size, metres.
    cells : (3,) int
        Coarse cells per axis.
    refined : (cx, cy, cz) bool
    index : (2cx+1, 2cy+1, 2cz+1) int64
        Probe index per lattice point, -1 where there is none.
    positions : (P, 3) float64
    """

    origin: NDArray[np.float64]
    spacing: float
    cells: NDArray[np.int64]
    refined: NDArray[np.bool_]
    index: NDArray[np.int64]
    positions: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.positions)

    @property
    def bounds(self) -> NDArray[np.float64]:
        return np.stack([self.origin, self.origin + self.cells * self.spacing])

    def contains(self, points: NDArray) -> NDArray[np.bool_]:
        lo, hi = self.bounds
        p = np.asarray(points, dtype=np.float64)
        return np.all((p >= lo - tol.grid_slack) & (p <= hi + tol.grid_slack), axis=-1)

    def weights(self, points: NDArray) -> sp.csr_matrix:
        """Trilinear interpolation weights, (N, P) sparse; points outside are clamped to the grid."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        u = (p - self.origin) / self.spacing
        u = np.clip(u, 0.0, self.cells - tol.grid_slack)
        cell = np.floor(u).astype(np.int64)
        refined = self.refined[cell[:, 0], cell[:, 1], cell[:, 2]]
        # lattice units (half a coarse cell): fine cells in refined coarse cells, coarse elsewhere
        step = np.where(refined, 1, 2)[:, None]
        base = np.where(refined[:, None], np.floor(2.0 * u).astype(np.int64), 2 * cell)
        base = np.minimum(base, 2 * self.cells - step)
        frac = (2.0 * u - base) / step
        rows, cols, vals = [], [], []
        n = len(p)
        for corner in range(8):
            off = np.array([(corner >> a) & 1 for a in range(3)])
            lat = base + off[None, :] * step
            w = np.prod(np.where(off[None, :] == 1, frac, 1.0 - frac), axis=1)
            idx = self.index[lat[:, 0], lat[:, 1], lat[:, 2]]
            rows.append(np.arange(n))
            cols.append(idx)
            vals.append(w)
        rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        keep = vals > 0
        return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, len(self)))


def build_grid(bounds: NDArray, spacing: float, caster: RayCaster | None, *,
               refine: bool = True) -> ProbeGrid:
    """A bi-level probe grid over ``bounds`` (2, 3): coarse ``spacing``, cells with geometry halved."""
    lo, hi = np.asarray(bounds, dtype=np.float64)
    cells = np.maximum(1, np.ceil((hi - lo) / spacing - tol.grid_slack)).astype(np.int64)
    refined = np.zeros(tuple(cells), bool)
    if refine and caster is not None:
        refined = _cells_with_geometry(caster, lo, spacing, cells)
    index = np.full(tuple(2 * cells + 1), -1, dtype=np.int64)
    index[::2, ::2, ::2] = 0                      # coarse probes
    for c in np.argwhere(refined):
        index[2 * c[0]:2 * c[0] + 3, 2 * c[1]:2 * c[1] + 3, 2 * c[2]:2 * c[2] + 3] = 0
    lattice = np.argwhere(index == 0)
    index[tuple(lattice.T)] = np.arange(len(lattice))
    positions = lo + lattice * (spacing / 2.0)
    return ProbeGrid(lo, float(spacing), cells, refined, index, positions)


def _cells_with_geometry(caster: RayCaster, lo: NDArray, spacing: float, cells: NDArray) -> NDArray[np.bool_]:
    """Coarse cells that scene triangles pass through (probed by rays along each cell's edges and diagonals)."""
    out = np.zeros(tuple(cells), bool)
    corners = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], float)
    pairs = [(a, b) for a in range(8) for b in range(a + 1, 8)]      # edges, face and body diagonals
    cell_idx = np.argwhere(np.ones(tuple(cells), bool))
    org, dirs, lengths, owner = [], [], [], []
    for a, b in pairs:
        p0 = lo + (cell_idx + corners[a]) * spacing
        p1 = lo + (cell_idx + corners[b]) * spacing
        v = p1 - p0
        length = np.linalg.norm(v, axis=1)
        org.append(p0)
        dirs.append(v / length[:, None])
        lengths.append(length)
        owner.append(np.arange(len(cell_idx)))
    org, dirs, lengths, owner = map(np.concatenate, (org, dirs, lengths, owner))
    hit = caster.occluded(org, dirs, lengths)
    flat = np.zeros(len(cell_idx), bool)
    np.logical_or.at(flat, owner, hit)
    out[tuple(cell_idx.T)] = flat
    return out


# ---------------------------------------------------------------- what the probes see


@dataclass
class ProbeTransfer:
    """Where each probe's uniform sphere rays end, projected onto the SH basis.

    ``sky`` (P*9, bins), ``hits`` (P*9, nodes) and ``ground`` (P*9,) are
    projection matrices: ``sky @ L_bins + hits @ L_nodes + ground * L_ground``
    gives the (P*9, C) irradiance coefficients for radiance ``L`` per sky bin,
    per node and of the distant ground below the horizon.
    """

    sky: sp.csr_matrix
    hits: sp.csr_matrix
    ground: NDArray[np.float64]
    valid: NDArray[np.bool_]


def gather_probes(caster: RayCaster, positions: NDArray, nodes: Nodes, *, n_rays: int = 256,
                  face_normals: NDArray | None = None) -> ProbeTransfer:
    """Cast ``n_rays`` uniform sphere directions from each probe and build the projection matrices.

    A probe whose rays hit more than ``BACK_FACE_LIMIT`` back faces (by the
    triangles' winding, ``face_normals``) is inside geometry: it is marked
    invalid and later takes its valid neighbours' values.
    """
    p = np.asarray(positions, dtype=np.float64)
    dirs = sphere_directions(n_rays)
    y = sh_basis(dirs) * (4.0 * np.pi / n_rays) * SH_CONVOLUTION[None, :]    # (D, 9)
    n_p = len(p)
    origins = np.repeat(p, n_rays, axis=0)
    d = np.tile(dirs, (n_p, 1))
    hits = caster.cast(origins, d)
    hit = hits.hit
    ray_probe = np.repeat(np.arange(n_p), n_rays)
    ray_dir = np.tile(np.arange(n_rays), n_p)
    valid = np.ones(n_p, bool)
    if face_normals is not None and hit.any():
        back = np.zeros(len(d), bool)
        back[hit] = np.einsum("ij,ij->i", face_normals[hits.triangle[hit]], d[hit]) > 0
        valid = np.bincount(ray_probe, weights=back, minlength=n_p) <= BACK_FACE_LIMIT * n_rays
    n_bins = SKY_BINS_ROWS * SKY_BINS_COLS
    up = upper_bins()

    def projection(mask: NDArray[np.bool_], columns: NDArray, width: int) -> sp.csr_matrix:
        rp, rd = ray_probe[mask], ray_dir[mask]
        rows = (rp[:, None] * 9 + np.arange(9)[None, :]).ravel()
        cols = np.repeat(columns, 9)
        vals = y[rd].ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(n_p * 9, width))

    miss = ~hit
    bins = sky_bin_index(d[miss])
    sky = projection(miss, bins, n_bins)
    below = miss.copy()
    below[miss] = ~up[bins]
    ground = np.asarray(projection(below, np.zeros(int(below.sum()), np.int64), 1).todense()).ravel()
    sky = sky[:, np.flatnonzero(up)].tocsr()   # below-horizon escapes are the distant ground
    hp = origins[hit] + d[hit] * hits.distance[hit][:, None]
    node = nodes.locate(hp, hits.normal[hit])
    ok = node >= 0
    on_node = np.zeros(len(d), bool)
    on_node[np.flatnonzero(hit)[ok]] = True        # in ray order, as projection() reads its mask
    hits_m = projection(on_node, node[ok], len(nodes))
    return ProbeTransfer(sky, hits_m, ground, valid)


# ---------------------------------------------------------------- per sun position and frame


class Probes:
    """A probe grid with its two coefficient sets ``S_a`` (per unit Pa) and ``S_d`` (per unit Pd).

    Parameters
    ----------
    grid : ProbeGrid
    transfer : ProbeTransfer
    """

    def __init__(self, grid: ProbeGrid, transfer: ProbeTransfer):
        self.grid = grid
        self.transfer = transfer
        self.sh = LinearLight(np.zeros((len(grid), 9, 3)), np.zeros((len(grid), 9, 3)))   # S_a, S_d
        self.fill = self._fill_operator()
        self.sun_dir: NDArray | None = None        # the sun of S_d

    def _fill_operator(self) -> sp.csr_matrix:
        """(P, P): valid probes keep their own values, invalid ones take the mean of the nearest valid ones."""
        valid = self.transfer.valid
        n = len(valid)
        if valid.all() or not valid.any():
            return sp.identity(n, format="csr")
        tree = cKDTree(self.grid.positions[valid])
        k = min(4, int(valid.sum()))
        dist, idx = tree.query(self.grid.positions[~valid], k=k)
        dist, idx = dist.reshape(-1, k), idx.reshape(-1, k)
        near = dist <= dist[:, :1] + 1e-6                 # the nearest ones (ties kept)
        w = near / near.sum(axis=1, keepdims=True)
        valid_idx = np.flatnonzero(valid)
        rows = np.concatenate([valid_idx, np.repeat(np.flatnonzero(~valid), k)])
        cols = np.concatenate([valid_idx, valid_idx[idx].ravel()])
        vals = np.concatenate([np.ones(len(valid_idx)), w.ravel()])
        keep = vals > 0
        return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, n))

    def update_sun(self, sun: SunState) -> None:
        """Refresh ``S_a``, ``S_d`` from the sun state's radiance per unit Pa / Pd of the sky, the
        surface nodes and the distant ground."""
        t = self.transfer
        n = len(self.grid)
        nodes, ground = sun.nodes, sun.ground
        hits = t.hits @ np.hstack([nodes.ambient, nodes.direct])     # one pass over the matrix for both
        s_a = t.sky @ sun.sky + hits[:, :3] + t.ground[:, None] * ground.ambient[None, :]
        s_d = hits[:, 3:] + t.ground[:, None] * ground.direct[None, :]
        filled = self.fill @ np.hstack([np.asarray(s_a).reshape(n, 27), np.asarray(s_d).reshape(n, 27)])
        self.sh = LinearLight(filled[:, :27].reshape(n, 9, 3), filled[:, 27:].reshape(n, 9, 3))
        self.sun_dir = sun.sun_dir

    def coefficients(self, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
        """A frame's probe coefficients ``S_a * Pa + S_d * Pd``, (P, 9, 3)."""
        return self.sh.at(ambient, direct)

    def irradiance_operator(self, points: NDArray, normals: NDArray) -> sp.csr_matrix:
        """(N, P * 9) sparse: the trilinear probe weights of each point times the SH basis at its
        normal, ``weights[n, p] * Y_k(normal_n)`` at column ``9 p + k``, so that
        ``operator @ coefficients.reshape(P * 9, C)`` is the interpolated irradiance (N, C)."""
        w = self.grid.weights(points)               # canonical CSR: each of its entries becomes 9 in a row
        y = sh_basis(normals)
        row = np.repeat(np.arange(len(points)), np.diff(w.indptr))
        cols = (w.indices[:, None].astype(np.int64) * 9 + np.arange(9)[None, :]).ravel()
        vals = (w.data[:, None] * y[row]).ravel()
        return sp.csr_matrix((vals, cols, w.indptr.astype(np.int64) * 9), shape=(len(points), len(self.grid) * 9))

    def irradiance(self, coefficients: NDArray, points: NDArray, normals: NDArray) -> NDArray[np.float64]:
        """Trilinearly interpolated SH irradiance at points for normals, (N, 3)."""
        return self.irradiance_operator(points, normals) @ coefficients.reshape(len(self.grid) * 9, 3)


def default_bounds(objects_bounds: NDArray, *, margin_m: float = 0.5) -> NDArray[np.float64]:
    """The objects' bounding box grown by ``margin_m`` (its floor 2 cm above their lowest point)."""
    lo, hi = np.asarray(objects_bounds, dtype=np.float64)
    lo2 = lo - margin_m
    lo2[2] = lo[2] + 0.02      # just above the ground the objects stand on, not in it
    return np.stack([lo2, hi + margin_m])


def default_spacing(bounds: NDArray, *, cells: int = 4) -> float:
    """Coarse spacing giving about ``cells`` cells along the longest side (at least 0.25 m)."""
    ext = np.diff(np.asarray(bounds, dtype=np.float64), axis=0).ravel()
    return max(0.25, float(ext.max()) / cells)


__all__ = ["sh_basis", "sphere_directions", "project_radiance", "sh_irradiance", "ProbeGrid", "build_grid",
           "ProbeTransfer", "gather_probes", "Probes", "default_bounds", "default_spacing"]
