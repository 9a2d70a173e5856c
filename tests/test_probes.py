"""Spherical-harmonic irradiance and the probe grid (SPEC §7.2)."""

import numpy as np

from sunlit.conventions import equirect_directions, equirect_solid_angle
from sunlit.geometry import RayCaster
from sunlit.probes import build_grid, project_radiance, sh_basis, sh_irradiance, sphere_directions


def _uniform_normals(n, seed=0):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_sh_basis_is_orthonormal():
    # quadrature over a fine equirect grid: int Y_i Y_j dw = delta_ij
    h = 512
    d = equirect_directions(h).reshape(-1, 3)
    w = np.repeat(equirect_solid_angle(h), 2 * h)
    y = sh_basis(d)
    gram = (y * w[:, None]).T @ y
    assert np.allclose(gram, np.eye(9), atol=2e-3)


def test_constant_environment_gives_pi_l_for_every_normal():
    dirs = sphere_directions(1024)
    radiance = np.tile([0.5, 1.0, 2.0], (len(dirs), 1))
    coeff = project_radiance(radiance, dirs)
    e = sh_irradiance(coeff[None], _uniform_normals(500))
    assert np.allclose(e, np.pi * np.array([0.5, 1.0, 2.0]), rtol=1e-3)


def _sky_map(h):
    """An outdoor-like map without the sun: a blue sky bright near a glow, darker ground."""
    d = equirect_directions(h)
    sun = np.array([0.3, -0.6, 0.74])
    sun /= np.linalg.norm(sun)
    cos_g = np.clip(d @ sun, -1, 1)
    sky = np.array([0.2, 0.3, 0.5]) * (1.0 + 4.0 * np.exp(-3.0 * np.arccos(cos_g)))[..., None] \
        * (0.6 + 0.4 * (1 - np.clip(d[..., 2], 0, 1)))[..., None]
    ground = np.array([0.15, 0.13, 0.1]) * (1.0 + 0.3 * np.sin(3 * np.arctan2(d[..., 0], d[..., 1])))[..., None]
    return d, np.where((d[..., 2] > 0)[..., None], sky, ground)


def test_sh_irradiance_matches_brute_force_within_3_percent():
    h = 128
    d, radiance = _sky_map(h)
    w = np.repeat(equirect_solid_angle(h), 2 * h)
    flat_d, flat_l = d.reshape(-1, 3), radiance.reshape(-1, 3)
    normals = _uniform_normals(300, seed=1)
    brute = np.clip(normals @ flat_d.T, 0, None) @ (flat_l * w[:, None])   # (N, 3)
    # the probe's own sampling: uniform sphere directions, radiance looked up in the map
    dirs = sphere_directions(4096)
    from sunlit.conventions import direction_to_equirect

    row, col = direction_to_equirect(dirs, h)
    lookup = radiance[np.clip(row.astype(int), 0, h - 1), np.clip(col.astype(int), 0, 2 * h - 1)]
    e_sh = sh_irradiance(project_radiance(lookup, dirs)[None], normals)
    err = np.abs(e_sh - brute).mean() / brute.mean()
    print(f'SH irradiance vs brute force: mean |E_SH - E| / mean E = {err:.4f}')
    assert err <= 0.03, err


def test_grid_refines_cells_with_geometry_and_interpolates_exactly_linear_fields():
    # a ground plane at z = 0.6 passes through the lower cells of a 2 m box
    v = np.array([[-10, -10, 0.6], [10, -10, 0.6], [10, 10, 0.6], [-10, 10, 0.6]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    grid = build_grid(np.array([[0, 0, 0], [2, 2, 2.0]]), 1.0, RayCaster(v, f))
    assert grid.refined[:, :, 0].all() and not grid.refined[:, :, 1].any()
    # 3x3x3 coarse probes plus the lattice points of the four refined cells: 5x5x3 minus the coarse ones there
    assert len(grid) == 27 + (5 * 5 * 3 - 3 * 3 * 2)
    pts = np.random.default_rng(2).uniform(0, 2, size=(200, 3))
    field = grid.positions @ np.array([0.3, -0.2, 0.7]) + 1.0
    interp = grid.weights(pts) @ field
    assert np.allclose(interp, pts @ np.array([0.3, -0.2, 0.7]) + 1.0, atol=1e-9)
    assert np.allclose(np.asarray(grid.weights(pts).sum(axis=1)).ravel(), 1.0)


def test_probe_below_ground_is_marked_invalid():
    from sunlit.probes import gather_probes
    from sunlit.io.meshes import Mesh
    from sunlit.transfer import NodeLayout, build_nodes

    v = np.array([[-10, -10, 0.0], [10, -10, 0], [10, 10, 0], [-10, 10, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    mesh = Mesh(v, f)
    caster = RayCaster(v, f)
    nodes = build_nodes(mesh, NodeLayout(1.0, 5.0, np.zeros((1, 3))), rng=np.random.default_rng(0))
    t = gather_probes(caster, np.array([[0, 0, 1.0], [0, 0, -0.5]]), nodes, n_rays=128,
                      face_normals=mesh.face_normals())
    assert t.valid.tolist() == [True, False]
