"""[envmap] heading_deg = "auto" (SPEC §12): the courtyard's panorama turned by a known angle (its
columns rolled: 360/W degrees per column, exact), with and without its sun disc; the heading found
must be within 0.5 degrees. Reference: the roll itself."""

import json
from dataclasses import replace

import numpy as np
import pytest

from sunlit.geometry import RayCaster
from sunlit.prepare import prepare, replace_sun
from sunlit.prepare.heading import find_heading
from sunlit.prepare.views import view_hits
from sunlit.conventions import equirect_directions
from sunlit.scene import load_scene
from sunlit.solar import sun_direction

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def site(courtyard):
    scene = load_scene(courtyard)
    env = scene.envmap
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    sun = sun_direction([env.captured_at], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    sky = ~view_hits(caster, env.position, equirect_directions(env.height, env.heading_deg)).surface
    no_disc, replaced, _ = replace_sun(env.radiance, sky, sun, heading_deg=env.heading_deg)
    assert replaced.sum() > 20                     # the fixture shows the sun: it was there to take out
    return env, caster, sun, no_disc


@pytest.mark.parametrize("disc", [True, False])
@pytest.mark.parametrize("columns", [10, -23])
def test_heading_of_a_turned_panorama(site, disc, columns):
    env, caster, sun, no_disc = site
    radiance = np.roll(env.radiance if disc else no_disc, columns, axis=1)
    truth = -columns * 360.0 / env.radiance.shape[1]          # content moved right: the centre looks further left
    found = find_heading(replace(env, radiance=radiance, heading_deg=0.0), caster, sun)
    print(f"disc={disc} turned {truth:+.2f} deg: found {found.heading_deg:+.2f} +- {found.uncertainty_deg:.2f} "
          f"(start {found.start_deg:+.2f}, contrast {found.contrast:.2f})")
    assert abs(found.heading_deg - truth) <= 0.5
    assert 0.1 <= found.uncertainty_deg <= 1.0


def test_prepare_writes_the_heading_it_found(bundle_copy, tmp_path):
    toml = bundle_copy / "scene.toml"
    toml.write_text(toml.read_text().replace('position = [1.5, 6.0, 1.6]', 'position = [1.5, 6.0, 1.6]\n'
                                             'heading_deg = "auto"', 1))
    scene = load_scene(bundle_copy)
    assert scene.envmap.heading_auto
    prepare(scene, cache_dir=tmp_path / "cache", progress=False, report=False)
    record = json.loads((tmp_path / "cache" / "prepare.json").read_text())
    assert abs(record["heading_deg"]) <= 0.5 and record["heading_uncertainty_deg"] > 0
    assert "panorama heading" in record["seconds"]
    assert scene.envmap.heading_deg == record["heading_deg"]
    again = load_scene(bundle_copy)                            # from the cache: the same heading
    prepare(again, cache_dir=tmp_path / "cache", progress=False, report=False)
    assert again.envmap.heading_deg == record["heading_deg"]
