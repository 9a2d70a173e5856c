"""The light model (SPEC §2) on a tiny synthetic scene: open ground, a roof and a long wall.

The scene is built here with the ray caster and the transfer cache (no prepare, no Mitsuba):

- ground: a 200 m square at z = 0;
- a roof: a 10 m square at z = 3 over x in [-5, 5], y in [15, 25];
- a wall: 200 m long, 5 m high, in the plane y = -30.

The "camera" view is a row of hand-placed pixels (below); the "envmap" view an 8 x 16
panorama from (0, 0, 1.5) (its upper half sees sky, its lower half ground). The capture's
sky is uniform, so the fitted sky distribution is (close to) uniform and the sky weight ``w``
is the cosine-weighted sky visibility ``c`` (SPEC §2: "w = c for a uniform sky").
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sunlit.conventions import equirect_directions
from sunlit.geometry import RayCaster, cast_view, sun_visibility
from sunlit.io.meshes import Mesh
from sunlit.lighting import MODELS, LightModel, LightTerms, LinearLight
from sunlit.prepare import Prepared, ViewMaps
from sunlit.sky import open_ground_weights
from sunlit.transfer import SKY_BINS_COLS, SKY_BINS_ROWS, NodeLayout, build_nodes, gather, upper_bins

pytest.importorskip("open3d")

# the sun of the capture: due south, 60 degrees up
SUN = np.array([0.0, -0.5, np.sqrt(3.0) / 2.0])
PANORAMA_AT = np.array([0.0, 0.0, 1.5])
SKY_RADIANCE = np.array([1.0, 2.0, 4.0])           # uniform capture sky, panorama units
SUN_IRRADIANCE = np.array([30.0, 40.0, 50.0])      # capture's Pd, panorama units

# the camera's pixels: (position, normal); pixel CAMERA_SKY sees sky
OPEN, UNDER_ROOF, CAMERA_SKY, WALL, NEAR_WALL, ROOF_TOP = range(6)
CAMERA_PIXELS = [
    ((-40.0, 60.0, 0.0), (0.0, 0.0, 1.0)),         # open ground, far from the roof and the wall
    ((0.0, 20.0, 0.0), (0.0, 0.0, 1.0)),           # under the middle of the roof: in its shadow for SUN
    ((np.nan,) * 3, (np.nan,) * 3),
    ((0.0, -30.0, 2.5), (0.0, -1.0, 0.0)),         # the wall's south face
    ((0.0, -32.0, 0.0), (0.0, 0.0, 1.0)),          # ground 2 m south of the 5 m wall
    ((0.0, 20.0, 3.0), (0.0, 0.0, 1.0)),           # on the roof
]


def _quad(vertices: list, faces: list, corners) -> None:
    b = len(vertices)
    vertices.extend(corners)
    faces.extend([[b, b + 1, b + 2], [b, b + 2, b + 3]])


def scene_mesh() -> Mesh:
    v: list = []
    f: list = []
    _quad(v, f, [[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]])
    _quad(v, f, [[-5, 15, 3], [5, 15, 3], [5, 25, 3], [-5, 25, 3]])
    _quad(v, f, [[-100, -30, 0], [100, -30, 0], [100, -30, 5], [-100, -30, 5]])
    return Mesh(np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64))


def _view(caster: RayCaster, position, normal, transfer, albedo: float) -> ViewMaps:
    """ViewMaps of an (H, W) view from its hit positions and normals (NaN for sky)."""
    position = np.asarray(position, np.float32)
    normal = np.asarray(normal, np.float32)
    surface = np.all(np.isfinite(position), axis=-1)
    depth = np.where(surface, 1.0, np.inf).astype(np.float32)
    c = np.full(surface.shape, np.nan, np.float32)
    c[surface] = transfer.sky_visibility()
    s = np.full(surface.shape, np.nan, np.float32)
    s[surface] = sun_visibility(caster, position[surface], normal[surface], SUN)
    alb = np.where(surface[..., None], np.float32(albedo), np.float32(np.nan))
    return ViewMaps(position, normal, depth, c, s, alb, np.where(surface, 0, -1))


def build_scene(*, albedo: float = 0.0, rays: int = 256, seed: int = 0) -> SimpleNamespace:
    """A :class:`Prepared` of the synthetic scene with every surface of ``albedo``, and its caster."""
    rng = np.random.default_rng(seed)
    mesh = scene_mesh()
    caster = RayCaster(mesh.vertices, mesh.faces)
    nodes = build_nodes(mesh, NodeLayout(2.0, 10.0, PANORAMA_AT[None, :]), rng=rng)

    env_pos, env_nrm, env_depth = cast_view(caster, PANORAMA_AT, equirect_directions(8))
    cam_pos = np.array([[p for p, _ in CAMERA_PIXELS]])
    cam_nrm = np.array([[n for _, n in CAMERA_PIXELS]])
    transfer = {}
    for name, pos, nrm in (("envmap", env_pos, env_nrm), ("camera", cam_pos, cam_nrm)):
        surf = np.all(np.isfinite(pos), axis=-1)
        transfer[name] = gather(caster, pos[surf], nrm[surf], nodes, rays, rng)
    transfer["nodes"] = gather(caster, nodes.position, nodes.normal, nodes, rays, rng)
    envmap = _view(caster, env_pos, env_nrm, transfer["envmap"], albedo)
    envmap.depth = env_depth
    camera = _view(caster, cam_pos, cam_nrm, transfer["camera"], albedo)

    bins = np.empty((SKY_BINS_ROWS * SKY_BINS_COLS, 3), np.float32)
    up = upper_bins()
    bins[up] = SKY_RADIANCE
    bins[~up] = 0.05
    node_s = sun_visibility(caster, nodes.position, nodes.normal, SUN)
    prep = Prepared(envmap, camera, nodes, np.full((len(nodes), 3), albedo, np.float32), np.ones(len(nodes), bool),
                    node_s, transfer, bins, up.copy(), SUN.copy(), SUN_IRRADIANCE.copy(), "given")
    return SimpleNamespace(prep=prep, caster=caster)


@pytest.fixture(scope="module")
def black():
    """The scene with black surfaces: no bounce light, so ``ambient = w`` and ``direct = s n.l``."""
    return build_scene(albedo=0.0)


@pytest.fixture(scope="module")
def grey():
    return build_scene(albedo=0.5)


def _camera_terms(scene, sun=SUN, **kw) -> LightTerms:
    return LightModel(scene.prep, scene.caster, **kw).terms(sun)["camera"]


# ---------------------------------------------------------------- construction, shapes


def test_unknown_model_is_a_value_error(black):
    assert MODELS == ("gi", "thesis")
    with pytest.raises(ValueError, match="model must be one of"):
        LightModel(black.prep, black.caster, model="GI")


@pytest.mark.parametrize("model", MODELS)
def test_terms_of_each_view_have_a_row_per_surface_pixel(black, model):
    light = LightModel(black.prep, black.caster, model=model)
    out = light.terms(SUN, views=("camera", "envmap"))
    assert set(out) == {"camera", "envmap"}
    for name, view in (("camera", black.prep.camera), ("envmap", black.prep.envmap)):
        t = out[name]
        p = int(np.isfinite(view.depth).sum())
        assert t.ambient.shape == t.direct.shape == (p, 3) and t.ambient.dtype == t.direct.dtype == np.float32
        assert t.sun_visibility.shape == (p,) and t.sun_visibility.dtype == np.float32
        assert t.table.shape == (p, 12) and t.table.dtype == np.float32
        assert np.shares_memory(t.ambient, t.table) and np.shares_memory(t.direct, t.table)
        np.testing.assert_array_equal(t.sun_dir, SUN)
        assert np.all(np.isfinite(t.table))
        if model == "gi":
            assert t.ambient_bounce.shape == t.direct_bounce.shape == (p, 3)
        else:
            assert t.ambient_bounce is None and t.direct_bounce is None
    assert out["camera"].ambient.shape == (5, 3)             # 6 pixels, one of them sky
    assert light.terms(SUN)["camera"].ambient.shape == (5, 3)   # views default to the camera


# ---------------------------------------------------------------- the sky weight


def _camera_row(pixel: int) -> int:
    """Row of a camera pixel in the terms (the sky pixel has none)."""
    return pixel - (pixel > CAMERA_SKY)


def test_open_ground_has_sky_weight_one(black):
    t = _camera_terms(black)
    # SPEC §2: w is 1 on open horizontal ground (normalised by the open ground's own sky irradiance)
    np.testing.assert_allclose(t.ambient[_camera_row(OPEN)], 1.0, rtol=0.01)
    np.testing.assert_allclose(t.ambient[_camera_row(ROOF_TOP)], 1.0, rtol=0.02)


def test_sky_weight_next_to_a_long_wall_and_on_it(black):
    t = _camera_terms(black)
    # SPEC §2: ground at distance d from a long wall of height h sees c = (1 + d / sqrt(d^2 + h^2)) / 2;
    # d = 2, h = 5: 0.6857. A uniform sky gives w = c.
    c = (1 + 2 / np.sqrt(2 ** 2 + 5 ** 2)) / 2
    np.testing.assert_allclose(t.ambient[_camera_row(NEAR_WALL)], c, atol=0.02)
    # a vertical wall sees half of the sky's cosine-weighted hemisphere (view factor (1 + cos 90) / 2);
    # its lower half sees the black ground
    np.testing.assert_allclose(t.ambient[_camera_row(WALL)], 0.5, atol=0.02)
    # under the roof most of the sky is hidden
    assert t.ambient[_camera_row(UNDER_ROOF)].max() < 0.5


def test_thesis_ambient_is_the_views_sky_visibility(black):
    t = _camera_terms(black, model="thesis")
    c = black.prep.camera.sky_visibility[np.isfinite(black.prep.camera.depth)]
    np.testing.assert_array_equal(t.ambient, np.repeat(c[:, None], 3, axis=1))


def test_sky_distribution_is_normalised_to_open_ground(black):
    """``sum(l cos(theta) omega) = 1`` over the upper bins: what makes w = 1 on open ground."""
    for model in MODELS:
        light = LightModel(black.prep, black.caster, model=model)
        for sun in (SUN, np.array([0.6, 0.0, 0.8])):
            dist = light.sky_distribution(sun)
            assert dist.shape == (int(upper_bins().sum()), 3) and dist.dtype == np.float64
            np.testing.assert_allclose(open_ground_weights() @ dist, 1.0, rtol=1e-12)
    thesis = LightModel(black.prep, black.caster, model="thesis").sky_distribution(SUN)
    np.testing.assert_allclose(thesis, thesis[0, 0])                 # uniform


def test_capture_sky_irradiance_of_a_uniform_sky_is_pi_l(black):
    # a uniform sky of radiance L puts pi L on horizontal ground (the binned sum is a midpoint rule)
    e = LightModel(black.prep, black.caster).capture_sky_irradiance()
    assert e.shape == (3,) and e.dtype == np.float64
    np.testing.assert_allclose(e, np.pi * SKY_RADIANCE, rtol=2e-3)


# ---------------------------------------------------------------- the sun


@pytest.mark.parametrize("model", MODELS)
def test_sunlit_points_get_n_dot_l_and_shadowed_ones_nothing(black, model):
    t = _camera_terms(black, model=model)
    s = t.sun_visibility
    assert s[_camera_row(UNDER_ROOF)] == 0.0
    assert s[_camera_row(OPEN)] == s[_camera_row(WALL)] == s[_camera_row(NEAR_WALL)] == 1.0
    # black surroundings: direct = s max(0, n.l) exactly; n.l by hand for the sun (0, -1/2, sqrt(3)/2)
    np.testing.assert_array_equal(t.direct[_camera_row(UNDER_ROOF)], 0.0)
    np.testing.assert_allclose(t.direct[_camera_row(OPEN)], np.sqrt(3) / 2, rtol=1e-6)
    np.testing.assert_allclose(t.direct[_camera_row(ROOF_TOP)], np.sqrt(3) / 2, rtol=1e-6)
    np.testing.assert_allclose(t.direct[_camera_row(WALL)], 0.5, rtol=1e-6)     # normal (0, -1, 0)


def test_a_surface_facing_away_from_the_sun_is_in_its_own_shadow(black):
    north = np.array([0.0, 0.5, np.sqrt(3.0) / 2.0])               # behind the south-facing wall
    t = _camera_terms(black, sun=north)
    assert t.sun_visibility[_camera_row(WALL)] == 0.0
    np.testing.assert_array_equal(t.direct[_camera_row(WALL)], 0.0)
    assert t.sun_visibility[_camera_row(UNDER_ROOF)] == 0.0          # the roof still shades its middle


@pytest.mark.parametrize("albedo", [0.0, 0.5])
def test_sun_below_the_horizon_gives_no_direct_light(black, grey, albedo):
    scene = black if albedo == 0.0 else grey
    t = LightModel(scene.prep, scene.caster).terms(np.array([0.0, -0.8, -0.6]), views=("camera", "envmap"))
    for terms in t.values():
        np.testing.assert_array_equal(terms.sun_visibility, 0.0)
        np.testing.assert_array_equal(terms.direct, 0.0)
        assert np.all(terms.ambient > 0)                            # the sky still lights them


# ---------------------------------------------------------------- bounce light


def test_black_surroundings_reflect_nothing(black):
    t = _camera_terms(black)
    np.testing.assert_array_equal(t.ambient_bounce, 0.0)
    np.testing.assert_array_equal(t.direct_bounce, 0.0)


def test_bounce_light_where_a_point_sees_lit_surfaces(grey, black):
    t = _camera_terms(grey)
    t0 = _camera_terms(black)
    # under the roof: the roof's underside, lit by the sunlit ground around, lights the shadowed point
    assert np.all(t.direct_bounce[_camera_row(UNDER_ROOF)] > 0.01)
    assert np.all(t.direct[_camera_row(UNDER_ROOF)] > 0.01)          # shadowed, yet some light per unit Pd
    # the wall's lower half-hemisphere (view factor 1/2) sees sunlit ground of radiance rho/pi * n.l per
    # unit Pd: b_d = rho * sin(60 deg) / 2 = 0.2165 (one bounce; the next ones add under 3 %)
    np.testing.assert_allclose(t.direct_bounce[_camera_row(WALL)], 0.5 * np.sqrt(3) / 2 / 2, rtol=0.04)
    # open ground sees (almost) only sky: its coefficients barely change with the albedo
    np.testing.assert_allclose(t.ambient[_camera_row(OPEN)], t0.ambient[_camera_row(OPEN)], rtol=0.01)
    np.testing.assert_allclose(t.direct[_camera_row(OPEN)], t0.direct[_camera_row(OPEN)], rtol=0.01)
    # the parts add up: direct = s n.l + b_d
    sun_term = t.sun_visibility * np.maximum(np.array([n for _, n in CAMERA_PIXELS])[[0, 1, 3, 4, 5]] @ SUN, 0)
    np.testing.assert_allclose(t.direct, sun_term[:, None] + t.direct_bounce, rtol=1e-6, atol=1e-7)


def test_more_bounces_add_light(grey):
    one = _camera_terms(grey, bounces=0)
    more = _camera_terms(grey, bounces=3)
    assert np.all(more.ambient_bounce >= one.ambient_bounce) and np.all(more.direct_bounce >= one.direct_bounce)
    assert more.direct_bounce[_camera_row(UNDER_ROOF)].sum() > one.direct_bounce[_camera_row(UNDER_ROOF)].sum()


def test_node_radiance_of_open_ground_is_rho_over_pi_times_its_irradiance(grey):
    light = LightModel(grey.prep, grey.caster)
    radiance = light.node_radiance(SUN)
    per_a, per_d = radiance.ambient, radiance.direct
    nodes = grey.prep.nodes
    assert per_a.shape == per_d.shape == (len(nodes), 3)
    far = (nodes.normal[:, 2] > 0.99) & (nodes.position[:, 2] < 0.1) & (np.abs(nodes.position[:, 0]) < 70) \
        & (nodes.position[:, 1] > 40) & (nodes.position[:, 1] < 80)
    assert far.sum() > 5
    # Lambertian: radiance rho/pi * E; open ground has E = 1 per unit Pa and n.l = sqrt(3)/2 per unit Pd
    np.testing.assert_allclose(np.median(per_a[far], axis=0), 0.5 / np.pi, rtol=0.03)
    np.testing.assert_allclose(np.median(per_d[far], axis=0), 0.5 / np.pi * np.sqrt(3) / 2, rtol=0.01)


# ---------------------------------------------------------------- linear in the light


def test_linear_light_at_by_hand():
    t = LightTerms(np.array([[1.0, 2.0, 3.0]], np.float32), np.array([[0.5, 0.0, 1.0]], np.float32),
                   np.ones(1, np.float32), SUN)
    assert isinstance(t, LinearLight)
    # (1, 2, 3) * (2, 2, 2) + (0.5, 0, 1) * (10, 20, 30) = (7, 4, 36)
    np.testing.assert_array_equal(t.at([2, 2, 2], [10, 20, 30]), [[7.0, 4.0, 36.0]])
    # the distant ground's radiance of a sun state is a (3,) pair
    g = LinearLight(np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(g.at([10, 10, 10], [2, 4, 6]), [1.0, 4.0, 9.0], rtol=1e-15)


def test_irradiance_is_linear_in_pa_and_pd(grey, rng):
    t = _camera_terms(grey)
    pa1, pa2, pd1, pd2 = (rng.random(3) * 10 for _ in range(4))
    both = t.at(pa1 + pa2, pd1 + pd2)
    np.testing.assert_allclose(both, t.at(pa1, pd1) + t.at(pa2, pd2), rtol=1e-5)
    np.testing.assert_allclose(t.at(2 * pa1, 2 * pd1), 2 * t.at(pa1, pd1), rtol=1e-6)
    np.testing.assert_array_equal(t.at(np.zeros(3), np.zeros(3)), 0.0)


# ---------------------------------------------------------------- what does not change the result


def test_terms_do_not_depend_on_what_was_asked_before(grey):
    light = LightModel(grey.prep, grey.caster)
    first = light.terms(SUN)["camera"]
    other = np.array([0.5, 0.5, np.sqrt(0.5)])
    light.terms(other, views=("envmap",))
    again = light.terms(SUN)["camera"]
    np.testing.assert_array_equal(again.table, first.table)
    fresh = LightModel(grey.prep, grey.caster).terms(other)["camera"]
    np.testing.assert_array_equal(light.terms(other)["camera"].table, fresh.table)


def test_anticipated_suns_give_the_exact_terms(grey):
    """The sky weight through the anticipated suns' basis matches the exact product (lighting.anticipate)."""
    az = np.radians(np.linspace(150, 210, 12))
    suns = np.stack([np.sin(az) * 0.5, np.cos(az) * 0.5, np.full_like(az, np.sqrt(0.75))], axis=1)
    exact = [LightModel(grey.prep, grey.caster).terms(s, views=("camera", "envmap")) for s in suns[[0, 5, 11]]]
    light = LightModel(grey.prep, grey.caster)
    light.anticipate(suns)
    for s, ex in zip(suns[[0, 5, 11]], exact):
        got = light.terms(s, views=("camera", "envmap"))
        for name in ("camera", "envmap"):
            np.testing.assert_allclose(got[name].ambient, ex[name].ambient, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(got[name].direct, ex[name].direct)
