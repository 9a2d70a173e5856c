import numpy as np
import pytest
import trimesh

from sunlit.geometry import RayCaster
from sunlit.io.meshes import Mesh
from sunlit.transfer import (SKY_BINS_COLS, SKY_BINS_ROWS, NodeLayout, build_nodes, gather, node_bounce,
                             sky_bin_directions, sky_bin_index, upper_bins)


def box_mesh(size=4.0) -> Mesh:
    b = trimesh.creation.box(extents=[size, size, size])
    return Mesh(np.asarray(b.vertices), np.asarray(b.faces, dtype=np.int64))


def test_sky_bins_round_trip():
    d = sky_bin_directions()
    assert d.shape == (SKY_BINS_ROWS * SKY_BINS_COLS, 3)
    np.testing.assert_array_equal(sky_bin_index(d), np.arange(len(d)))
    up = upper_bins()
    assert up.sum() == len(d) // 2 and np.all(d[up, 2] > 0) and np.all(d[~up, 2] < 0)
    # north at the horizon is in the middle column
    assert sky_bin_index(np.array([[0.0, 1.0, 1e-3]]))[0] % SKY_BINS_COLS == SKY_BINS_COLS // 2


def test_node_keys_and_lookup(rng):
    layout = NodeLayout(0.5, 10.0, np.zeros((1, 3)))
    nodes = build_nodes(box_mesh(), layout, rng=rng)
    assert len(nodes) > 0 and np.all(np.diff(nodes.keys) > 0)
    # both faces of every triangle: the inside and outside of the box
    total = box_mesh().face_areas().sum()
    assert nodes.area.sum() == pytest.approx(2 * total, rel=1e-9)
    np.testing.assert_allclose(np.linalg.norm(nodes.normal, axis=1), 1.0, atol=1e-9)
    # a node's own position and normal find it again
    idx = nodes.lookup(layout.keys(nodes.position, nodes.normal))
    assert np.mean(idx == np.arange(len(nodes))) > 0.99
    assert nodes.lookup(np.array([12345], dtype=np.int64))[0] == -1
    # voxels grow with distance: a far point's voxel is larger than a near one's
    assert layout.voxel_size(np.array([100.0]))[0] == 0.5 * 2 ** 3


def test_gather_inside_a_closed_box_sees_no_sky(rng):
    mesh = box_mesh()
    caster = RayCaster(mesh.vertices, mesh.faces)
    layout = NodeLayout(0.5, 10.0, np.zeros((1, 3)))
    nodes = build_nodes(mesh, layout, rng=rng)
    pts = np.array([[0.0, 0.0, -1.99], [0.5, -0.5, -1.99]])
    nrm = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t = gather(caster, pts, nrm, nodes, 64, rng)
    assert t.sky.shape == (2, SKY_BINS_ROWS * SKY_BINS_COLS) and t.hits.shape == (2, len(nodes))
    np.testing.assert_allclose(np.asarray(t.sky.sum(axis=1)).ravel(), 0.0)
    np.testing.assert_allclose(np.asarray(t.hits.sum(axis=1)).ravel() + t.lost, 1.0, atol=1e-6)
    assert t.lost.max() < 0.02
    # every hit lands on an inward-facing node
    used = np.unique(t.hits.indices)
    inward = np.einsum("ij,ij->i", nodes.normal[used], -nodes.position[used]) > 0
    assert inward.all()


def test_open_ground_escapes_to_the_upper_bins(rng):
    ground = trimesh.creation.box(extents=[50, 50, 0.1])
    mesh = Mesh(np.asarray(ground.vertices), np.asarray(ground.faces, dtype=np.int64))
    caster = RayCaster(mesh.vertices, mesh.faces)
    nodes = build_nodes(mesh, NodeLayout(1.0, 10.0, np.zeros((1, 3))), rng=rng)
    t = gather(caster, np.array([[0.0, 0.0, 0.05]]), np.array([[0.0, 0.0, 1.0]]), nodes, 128, rng)
    assert t.sky_visibility()[0] == pytest.approx(1.0)
    assert t.hits.nnz == 0


@pytest.mark.parametrize("albedo", [0.3, 0.7])
def test_bounces_in_a_closed_box_follow_the_geometric_series(albedo, rng):
    # inside a closed box every ray ends on the box: with a uniform source S = 1 and albedo rho,
    # B = T rho (S + B) after k extra bounces is rho + rho^2 + ... + rho^(k+1)
    mesh = box_mesh()
    caster = RayCaster(mesh.vertices, mesh.faces)
    nodes = build_nodes(mesh, NodeLayout(0.5, 10.0, np.zeros((1, 3))), rng=rng)
    inward = np.einsum("ij,ij->i", nodes.normal, -nodes.position) > 0
    t = gather(caster, nodes.position, nodes.normal, nodes, 64, rng)
    rho = np.full((len(nodes), 3), albedo, np.float32)
    src = np.ones((len(nodes), 3), np.float32)
    b = node_bounce(t, rho, src, bounces=4)
    expected = sum(albedo ** k for k in range(1, 6))
    np.testing.assert_allclose(np.median(b[inward], axis=0), expected, rtol=0.02)
