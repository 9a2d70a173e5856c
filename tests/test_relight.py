"""The re-lit panorama (SPEC §7.1) on test_lighting's synthetic scene, with black surroundings
(no bounce light): an 8 x 16 panorama from (0, 0, 1.5) whose upper half sees a uniform sky and
whose lower half open ground (the wall 30 m away and the roof hide less than 1 % of its sky)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sunlit.lighting import LightModel
from sunlit.relight import Relighter
from test_lighting import SKY_RADIANCE, SUN, SUN_IRRADIANCE, build_scene

pytest.importorskip("open3d")

ALBEDO = 0.4
SUN_30 = np.array([0.0, -np.sqrt(0.75), 0.5])          # due south, 30 degrees up
E_SKY = np.pi * SKY_RADIANCE                           # a uniform sky's irradiance on open ground


@pytest.fixture(scope="module")
def setup():
    """A relighter whose panorama has known albedo on its left half of the ground, unknown on the right."""
    scene = build_scene(albedo=0.0)
    env = scene.prep.envmap
    surface = np.isfinite(env.depth)
    assert surface[4:].all() and not surface[:4].any()          # the layout the tests rely on
    albedo = np.full(env.albedo.shape, np.nan, np.float32)
    known = surface.copy()
    known[:, 8:] = False
    albedo[known] = ALBEDO
    prep = dataclasses.replace(scene.prep, envmap=dataclasses.replace(env, albedo=albedo))
    light = LightModel(prep, scene.caster)
    rng = np.random.default_rng(3)
    radiance = np.zeros(env.position.shape, np.float32)
    radiance[~surface] = SKY_RADIANCE * rng.uniform(0.5, 1.5, (int((~surface).sum()), 1))   # any sky is kept
    # Lambertian open ground at the capture: rho/pi * (E_sky + Pd n.l), n.l = sqrt(3)/2
    radiance[known] = ALBEDO / np.pi * (E_SKY + SUN_IRRADIANCE * np.sqrt(3) / 2)
    radiance[surface & ~known] = rng.uniform(0.5, 2.0, (int((surface & ~known).sum()), 3))   # not Lambertian
    return dict(rl=Relighter(light, prep, radiance), light=light, radiance=radiance, surface=surface, known=known)


def _at_sun(rl: Relighter, light: LightModel, sun) -> Relighter:
    rl.update_sun(light.sun_state(sun, views=("envmap",), nodes=False))
    return rl


def test_maps_and_result_shapes(setup):
    rl = _at_sun(setup["rl"], setup["light"], SUN)
    assert rl.shape == (8, 16)
    assert rl.maps.ambient.shape == rl.maps.direct.shape == (8, 16, 3)
    assert rl.maps.ambient.dtype == rl.maps.direct.dtype == np.float32
    out = rl.relight(E_SKY, SUN_IRRADIANCE)
    assert out.shape == (8, 16, 3) and out.dtype == np.float32 and np.all(np.isfinite(out))
    buf = np.full((8, 16, 3), -1.0, np.float32)
    assert rl.relight(E_SKY, SUN_IRRADIANCE, out=buf) is buf
    np.testing.assert_array_equal(buf, out)
    np.testing.assert_array_equal(rl.sun_dir, SUN)


def test_relit_panorama_is_linear_in_pa_and_pd(setup, rng):
    rl = _at_sun(setup["rl"], setup["light"], SUN_30)
    pa1, pa2, pd1, pd2 = (rng.uniform(1, 50, 3) for _ in range(4))
    # doubling is exact in floating point: every product and sum doubles
    np.testing.assert_array_equal(rl.relight(2 * pa1, 2 * pd1), 2 * rl.relight(pa1, pd1))
    np.testing.assert_allclose(rl.relight(pa1 + pa2, pd1 + pd2), rl.relight(pa1, pd1) + rl.relight(pa2, pd2),
                               rtol=1e-5)
    np.testing.assert_allclose(rl.relight(pa1, pd1), rl.maps.at(pa1, pd1), rtol=1e-5)
    np.testing.assert_array_equal(rl.relight(np.zeros(3), np.zeros(3)), 0.0)


def test_capture_light_gives_back_the_captured_panorama(setup):
    rl = _at_sun(setup["rl"], setup["light"], SUN)
    radiance, surface, known = setup["radiance"], setup["surface"], setup["known"]
    relit = rl.relight(rl.sky_capture, SUN_IRRADIANCE)
    # sky and surfaces without albedo: captured radiance times (irradiance now / at capture) = 1, by design
    np.testing.assert_allclose(relit[~surface], radiance[~surface], rtol=1e-5)
    np.testing.assert_allclose(relit[surface & ~known], radiance[surface & ~known], rtol=1e-5)
    # Lambertian surfaces: rho/pi * (w Pa + s n.l Pd) from the model; w is 0.98 to 1 on this ground (the roof
    # hides up to 2 % of the sky of the ground in front of it)
    np.testing.assert_allclose(relit[known], radiance[known], rtol=0.03)


def test_sky_is_the_captured_sky_per_unit_of_its_irradiance(setup):
    rl = _at_sun(setup["rl"], setup["light"], SUN)
    sky = ~setup["surface"]
    # SPEC §7.1: sky pixels are the captured sky scaled by Pa / E_sky,capture; E_sky of a uniform sky is pi L
    np.testing.assert_allclose(rl.sky_capture, E_SKY, rtol=2e-3)
    np.testing.assert_allclose(rl.maps.ambient[sky], setup["radiance"][sky] / rl.sky_capture.astype(np.float32),
                               rtol=1e-6)
    np.testing.assert_array_equal(rl.maps.direct[sky], 0.0)       # the sun is not drawn in


def test_a_lower_sun_dims_the_ground_by_its_irradiance(setup):
    rl = _at_sun(setup["rl"], setup["light"], SUN_30)
    radiance, surface, known = setup["radiance"], setup["surface"], setup["known"]
    relit = rl.relight(E_SKY, SUN_IRRADIANCE)
    # open ground's irradiance goes from E_sky + Pd sin 60 to E_sky + Pd sin 30
    ratio = (E_SKY + SUN_IRRADIANCE * 0.5) / (E_SKY + SUN_IRRADIANCE * np.sqrt(3) / 2)
    np.testing.assert_allclose(relit[surface & ~known] / radiance[surface & ~known],
                               np.broadcast_to(ratio, (32, 3)), rtol=0.01)
    np.testing.assert_allclose(relit[known], np.broadcast_to(ALBEDO / np.pi * (E_SKY + SUN_IRRADIANCE * 0.5), (32, 3)),
                               rtol=0.03)


def test_sun_below_the_horizon_leaves_only_the_sky(setup):
    rl = _at_sun(setup["rl"], setup["light"], np.array([0.0, -0.8, -0.6]))
    np.testing.assert_array_equal(rl.maps.direct, 0.0)
    pa = E_SKY
    np.testing.assert_array_equal(rl.relight(pa, SUN_IRRADIANCE), rl.relight(pa, np.zeros(3)))
    known = setup["known"]
    # Lambertian ground: rho/pi * w * Pa, w ~ 1
    np.testing.assert_allclose(rl.relight(pa, np.zeros(3))[known], np.broadcast_to(ALBEDO / np.pi * E_SKY, (32, 3)),
                               rtol=0.03)
