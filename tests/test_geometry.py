import numpy as np
import pytest

from sunlit.geometry import (RayCaster, cast_view, denoise_map, sky_visibility, stratified_cosine_directions,
                             sun_visibility, tangent_frames, visible_from)


def wall_scene(h: float = 3.0, half_length: float = 2000.0) -> RayCaster:
    """Open ground with one long, thin wall of height h along the y axis at x = 0."""
    L = half_length
    v = np.array([[-L, -L, 0], [L, -L, 0], [L, L, 0], [-L, L, 0],
                  [0, -L, 0], [0, L, 0], [0, L, h], [0, -L, h]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return RayCaster(v, f)


def test_sky_visibility_next_to_a_long_wall(rng):
    # SPEC §2: c = (1 + d/sqrt(d^2 + h^2)) / 2 for ground at distance d from a long wall of height h.
    # A map of ground pixels 2 cm apart (as prepare makes them), 128 rays each, denoised over
    # the surface; every pixel at d = 0, h and 3h within 0.02 of the formula.
    h, spacing = 3.0, 0.02
    caster = wall_scene(h)
    cols = {0.0: 0, h: int(round(h / spacing)), 3 * h: int(round(3 * h / spacing))}
    width = max(cols.values()) + 4
    rows = 9
    x = np.maximum(np.arange(width) * spacing, 1e-3)
    pos = np.stack(np.broadcast_arrays(x[None, :], (np.arange(rows) * spacing)[:, None], 0.0), -1)
    nrm = np.broadcast_to([0.0, 0.0, 1.0], pos.shape)
    raw = sky_visibility(caster, pos.reshape(-1, 3), nrm.reshape(-1, 3), n_rays=128, rng=rng).reshape(rows, width)
    c = denoise_map(raw, pos, nrm, spacing)
    assert c.shape == (rows, width) and c.dtype == np.float32
    for d, col in cols.items():
        expected = (1 + d / np.hypot(d, h)) / 2
        assert np.abs(c[:, col] - expected).max() <= 0.02, (d, c[:, col], expected)
    # the raw estimate is unbiased: its mean over a column matches too
    assert abs(raw[:, cols[h]].mean() - (1 + 1 / np.sqrt(2)) / 2) < 0.01


def test_denoise_keeps_surfaces_apart():
    # two planes meeting at an edge: values do not bleed across the normal change or onto sky
    pos = np.zeros((4, 6, 3))
    pos[..., 0] = np.arange(6) * 0.1
    nrm = np.zeros((4, 6, 3))
    nrm[:, :3] = [0, 0, 1]
    nrm[:, 3:] = [1, 0, 0]
    vals = np.where(np.arange(6) < 3, 0.2, 0.8)[None, :].repeat(4, 0)
    pos[0, 0] = np.nan
    out = denoise_map(vals, pos, nrm, 0.1)
    np.testing.assert_allclose(out[1:, :3], 0.2, atol=1e-6)
    np.testing.assert_allclose(out[:, 3:], 0.8, atol=1e-6)
    assert np.isnan(out[0, 0])


def test_open_ground_sees_the_whole_sky(rng):
    caster = wall_scene()
    c = sky_visibility(caster, np.array([[500.0, 0, 0]]), np.array([[0, 0, 1.0]]), n_rays=64, rng=rng)
    assert c[0] == 1.0


def test_cosine_directions_are_unit_and_in_the_hemisphere(rng):
    n = rng.normal(size=(20, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = stratified_cosine_directions(n, 128, rng)
    assert d.shape == (20, 128, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
    cos = np.einsum("pkj,pj->pk", d, n)
    assert cos.min() >= -1e-6
    # the mean of cos(theta) under a cosine pdf is 2/3
    assert cos.mean() == pytest.approx(2 / 3, abs=0.01)


def test_tangent_frames_are_orthonormal(rng):
    n = rng.normal(size=(100, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n[0] = [0, 0, -1]
    t, b = tangent_frames(n)
    for a, c in ((t, b), (t, n), (b, n)):
        np.testing.assert_allclose(np.einsum("ij,ij->i", a, c), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(t, b), n, atol=1e-12)


def test_sun_visibility_shadow_of_the_wall_and_no_self_shadowing():
    caster = wall_scene(3.0)
    sun = np.array([-np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))])  # from the west, 45 deg up
    pts = np.array([[1.0, 0, 0], [2.9, 0, 0], [3.1, 0, 0], [-1.0, 0, 0], [0.0, 0.0, 1.5]])
    nrm = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [-1, 0, 0]], float)
    s = sun_visibility(caster, pts, nrm, sun)
    # east of the wall the shadow reaches d = h / tan(45) = 3 m; west of it all is lit;
    # the wall's sunny face does not shadow itself
    np.testing.assert_array_equal(s, [0, 0, 1, 1, 1])
    # a surface facing away from the sun is in its own shadow
    assert sun_visibility(caster, pts[:1], -nrm[:1], sun)[0] == 0


def test_visible_from_and_cast_view():
    caster = wall_scene(3.0)
    eye = np.array([-5.0, 0.0, 1.0])
    pts = np.array([[-2.0, 0, 0], [2.0, 0, 0], [np.nan, 0, 0]])
    np.testing.assert_array_equal(visible_from(caster, eye, pts), [True, False, False])
    dirs = np.array([[[1.0, 0, 0], [0, 0, 1.0]]])
    pos, nrm, depth = cast_view(caster, eye, dirs)
    assert pos.shape == (1, 2, 3) and depth.shape == (1, 2)
    np.testing.assert_allclose(pos[0, 0], [0, 0, 1], atol=1e-5)
    np.testing.assert_allclose(nrm[0, 0], [-1, 0, 0], atol=1e-6)   # faces the viewer
    assert np.isinf(depth[0, 1]) and np.all(np.isnan(pos[0, 1]))


def test_a_thread_that_runs_alone_casts_in_small_chunks_with_the_same_results(rng):
    # the live loop's sun worker (sunlit.linalg.run_alone): one core, chunks that let the GIL go to the
    # frames often; the answers are those of the usual call on every core
    import threading

    import scipy.sparse as sp

    from sunlit.geometry import ALONE_CHUNK_RAYS, _threads
    from sunlit.linalg import matmul, run_alone, runs_alone

    caster = wall_scene()
    n = 3 * ALONE_CHUNK_RAYS + 17                 # several chunks, the last one short
    pts = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-6, 6, n), np.zeros(n)])
    pts[::97] = np.nan                            # sky pixels among them
    nrm = np.broadcast_to([0.0, 0.0, 1.0], pts.shape)
    sun = np.array([-0.6, 0.0, 0.8])
    m = sp.random(4000, 3000, density=0.2, format="csr", random_state=1, dtype=np.float32)
    x = rng.random((3000, 3)).astype(np.float32)
    got = {}

    def alone():
        run_alone()
        got["threads"], got["alone"] = _threads(), runs_alone()
        got["vis"] = sun_visibility(caster, pts, nrm, sun)
        got["product"] = matmul(m, x)

    t = threading.Thread(target=alone)
    t.start()
    t.join()
    assert got["alone"] and got["threads"] == (1, ALONE_CHUNK_RAYS)
    assert not runs_alone() and _threads()[0] == 0          # the caller's own threads are untouched
    usual = sun_visibility(caster, pts, nrm, sun)
    np.testing.assert_array_equal(got["vis"], usual)
    shadow_m = 3.0 * 0.6 / 0.8                   # the 3 m wall's shadow on the ground behind it (x > 0)
    assert np.isnan(usual[::97]).all() and abs((1 - np.nanmean(usual)) - shadow_m / 12.0) < 0.01
    np.testing.assert_array_equal(got["product"], matmul(m, x))
