"""The offline stage on the Mitsuba courtyard fixture (ground truth from the path tracer)."""

import json

import numpy as np
import pytest

from sunlit.io.images import read_exr_channels, read_hdr
from sunlit.prepare import MAP_NAMES, prepare, replace_sun, sky_bin_radiance
from sunlit.scene import load_scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def prepared(courtyard, tmp_path_factory):
    scene = load_scene(courtyard)
    cache = tmp_path_factory.mktemp("cache")
    prep, reused = prepare(scene, cache_dir=cache, progress=False)
    assert not reused
    return scene, prep, cache


def test_recovered_panorama_albedo_within_5_percent(prepared):
    scene, prep, _ = prepared
    truth = read_hdr(scene.root / "truth" / "envmap_albedo.exr")
    albedo = prep.envmap.albedo
    use = scene.envmap.diffuse_mask & np.all(np.isfinite(albedo), -1) & (truth.min(-1) > 0.02)
    rel = np.abs(albedo[use] - truth[use]) / truth[use]
    median = float(np.median(rel))
    print(f"panorama albedo: median relative error {median:.4f} over {use.sum()} diffuse pixels "
          f"(per channel {np.round(np.median(rel, axis=0), 4).tolist()})")
    assert use.sum() > 0.3 * np.isfinite(prep.envmap.depth).sum()
    assert median <= 0.05


def test_estimated_sun_irradiance_within_5_percent(prepared):
    scene, prep, cache = prepared
    truth = np.array(json.loads((scene.root / "truth.json").read_text())["envmap_sun_irradiance"])
    assert prep.sun_irradiance_source in ("regions", "pairs")
    rel = np.abs(prep.sun_irradiance - truth) / truth
    methods = prep.info["sun_measurement"]["sun_irradiance_methods"]
    print(f"sun irradiance: measured {np.round(prep.sun_irradiance, 4).tolist()} by {prep.sun_irradiance_source}, "
          f"truth {truth.tolist()}, relative error {np.round(rel, 4).tolist()}; "
          + "; ".join(f"{k}: {np.round(v['value'], 4).tolist()} from {v[k]}" for k, v in methods.items()
                      if "value" in v))
    assert np.all(rel <= 0.05)
    record = json.loads((cache / "prepare.json").read_text())
    np.testing.assert_allclose(record["sun_irradiance"], prep.sun_irradiance)
    assert record["sun_irradiance_method"] == prep.sun_irradiance_source
    assert len(record["sun_irradiance_spread"]) == 3 and all(0 <= x < 0.5 for x in record["sun_irradiance_spread"])


def test_camera_albedo_from_the_panorama(prepared):
    scene, prep, _ = prepared
    truth = read_hdr(scene.root / "truth" / "camera_albedo.exr")
    albedo = prep.camera.albedo
    use = scene.camera.diffuse_mask & np.all(np.isfinite(albedo), -1) & (truth.min(-1) > 0.02)
    median = float(np.median(np.abs(albedo[use] - truth[use]) / truth[use]))
    print(f"camera albedo: median relative error {median:.4f} "
          f"({prep.info['camera_albedo_from_panorama']:.0%} of pixels seen by the panorama)")
    assert median <= 0.08   # measured 0.052: the part the panorama does not see is filled from neighbours


def test_maps_on_disk_follow_the_conventions(prepared):
    scene, prep, cache = prepared
    maps = cache / "maps"
    for view, (h, w) in (("envmap", (256, 512)), ("camera", (240, 320))):
        for name in MAP_NAMES:
            ch = read_exr_channels(maps / f"{view}_{name}.exr")
            expect = {"Y"} if name in ("sky_visibility", "sun_visibility") else {"R", "G", "B"}
            assert set(ch) == expect, (view, name)
            for a in ch.values():
                assert a.shape == (h, w) and a.dtype == np.float32
        sky = ~np.isfinite(read_exr_channels(maps / f"{view}_position.exr")["R"])
        assert sky.any() and (~sky).any()
        for name in MAP_NAMES:
            for a in read_exr_channels(maps / f"{view}_{name}.exr").values():
                assert np.all(np.isnan(a[sky])), (view, name)
        normal = read_hdr(maps / f"{view}_normal.exr")[~sky]
        np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-4)
        c = read_exr_channels(maps / f"{view}_sky_visibility.exr")["Y"][~sky]
        assert c.min() >= 0.0 and c.max() <= 1.0
    record = json.loads((cache / "prepare.json").read_text())
    assert {"total", "hemisphere rays: camera", "albedo by inverse GI"} <= set(record["seconds"])
    for png in ("envmap_albedo.png", "camera_sky_visibility.png", "shadow_over_frame0.png", "camera_maps.png"):
        assert (cache / "report" / png).is_file()


def test_open_ground_far_from_buildings_sees_the_whole_sky(prepared):
    _, prep, _ = prepared
    pos, c = prep.envmap.position, prep.envmap.sky_visibility
    far = np.isfinite(c) & (prep.envmap.normal[..., 2] > 0.99) & (np.hypot(pos[..., 0], pos[..., 1]) > 30)
    assert far.sum() > 100
    assert np.median(c[far]) > 0.98


def test_nodes_are_those_light_takes_to_the_views(prepared):
    # issue #14: a 200 m ground plane and four blocks made 137k nodes and a 289 MB cache; nodes now
    # follow what light can take to the views, and the cache stores ray counts, compressed
    _, prep, cache = prepared
    t = prep.transfer
    reached = np.zeros(len(prep.nodes), bool)
    for view in (prep.envmap, prep.camera):
        reached[view.node[view.node >= 0]] = True
    for name in ("envmap", "camera"):
        reached[t[name].hits.indices] = True
    second = np.zeros_like(reached)
    second[t["nodes"].hits[np.flatnonzero(reached)].indices] = True
    assert (reached | second).all()
    assert second[~reached].sum() > 0.05 * len(reached)      # light two bounces from the views is kept
    on_ground = np.abs(prep.nodes.position[:, 2]) < 0.05
    assert (prep.nodes.normal[on_ground, 2] > 0.9).sum() > 10_000
    assert not (prep.nodes.normal[on_ground, 2] < -0.9).any()    # nothing reaches the ground's underside
    for name, tr in t.items():                                 # every ray ends in the sky, on a node or is lost
        total = np.asarray(tr.sky.sum(axis=1)).ravel() + np.asarray(tr.hits.sum(axis=1)).ravel() + tr.lost
        np.testing.assert_allclose(total, 1.0, atol=1e-5, err_msg=name)
    assert (cache / "cache" / "prepared.npz").stat().st_size < 50e6


def test_the_cache_gives_the_transfer_back_exactly(prepared):
    from sunlit.prepare.cache import load_prepared

    _, prep, cache = prepared
    again = load_prepared(cache)
    assert len(again.nodes) == len(prep.nodes) and np.array_equal(again.nodes.keys, prep.nodes.keys)
    for name, tr in prep.transfer.items():
        back = again.transfer[name]
        for kind in ("sky", "hits"):
            a, b = getattr(tr, kind), getattr(back, kind)
            assert a.shape == b.shape and a.dtype == b.dtype == np.float32
            assert (a != b).nnz == 0, (name, kind)
        assert np.array_equal(tr.lost, back.lost)


def test_camera_shadow_map_matches_the_rendered_frame(prepared):
    # the computed sun visibility at frame 0's time against the path-traced frame: shadowed
    # pixels of the same surface are darker than lit ones
    from sunlit.geometry import RayCaster, sun_visibility
    from sunlit.io.images import read_ldr_codes
    from sunlit.solar import sun_direction

    scene, prep, _ = prepared
    f0 = scene.frames.frames[0]
    sun = sun_direction([f0.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    cam = prep.camera
    surf = np.isfinite(cam.depth)
    s = np.full(surf.shape, np.nan)
    s[surf] = sun_visibility(RayCaster(scene.mesh.vertices, scene.mesh.faces), cam.position[surf], cam.normal[surf], sun)
    lin = scene.camera.tone_curve.decode(read_ldr_codes(f0.file))
    ground = surf & (cam.normal[..., 2] > 0.99) & scene.camera.diffuse_mask & np.all(np.isfinite(cam.albedo), -1)
    ratio = lin / np.maximum(cam.albedo, 1e-3)
    lit = np.median(ratio[ground & (s == 1)], axis=0)
    shadow = np.median(ratio[ground & (s == 0)], axis=0)
    assert np.all(lit > 3 * shadow)


def test_cache_is_reused_and_invalidated(bundle_copy):
    text = (bundle_copy / "scene.toml").read_text()
    (bundle_copy / "scene.toml").write_text(text + "\n[prepare]\nsky_rays = 16\n")
    scene = load_scene(bundle_copy)
    _, reused = prepare(scene, progress=False, report=False)
    assert not reused and (bundle_copy / ".sunlit" / "prepare.json").is_file()
    again, reused = prepare(load_scene(bundle_copy), progress=False, report=False)
    assert reused
    assert again.envmap.albedo.shape == (256, 512, 3)
    # a changed input invalidates the cache
    (bundle_copy / "scene.toml").write_text(text + "\n[prepare]\nsky_rays = 16\nseed = 3\n")
    _, reused = prepare(load_scene(bundle_copy), progress=False, report=False)
    assert not reused


def test_given_sun_irradiance_is_used(bundle_copy):
    text = (bundle_copy / "scene.toml").read_text()
    text = text.replace('diffuse_mask = "envmap_diffuse.png"',
                        'diffuse_mask = "envmap_diffuse.png"\nsun_irradiance = [3.0, 2.85, 2.6]')
    (bundle_copy / "scene.toml").write_text(text + "\n[prepare]\nsky_rays = 16\n")
    prep, _ = prepare(load_scene(bundle_copy), progress=False, report=False)
    assert prep.sun_irradiance_source == "given"
    np.testing.assert_allclose(prep.sun_irradiance, [3.0, 2.85, 2.6])


def test_replace_sun_fills_the_clipped_disc_from_its_rim():
    from sunlit.conventions import equirect_directions, sun_vector

    h = 64
    dirs = equirect_directions(h)
    sun = sun_vector(200.0, 40.0)
    sky = np.ones((h, 2 * h), bool)
    radiance = (0.1 + 0.05 * dirs[..., 2:3]).repeat(3, -1).astype(np.float32)
    truth = radiance.copy()
    disc = dirs @ sun > np.cos(np.radians(5.0))
    radiance[disc] = 9.0
    fixed, replaced, clipped = replace_sun(radiance, sky, sun)
    assert replaced[disc].all() and clipped[disc].all()
    np.testing.assert_allclose(fixed[disc], truth[disc], rtol=0.05)
    bins, seen = sky_bin_radiance(fixed, sky)
    assert np.all(np.isfinite(bins)) and bins.max() < 0.2
    assert seen.all()   # a panorama of sky only: every bin is measured



def test_a_mesh_that_cannot_be_metres_is_warned_of(bundle_copy):
    from sunlit.io.meshes import Mesh, load_mesh, save_mesh
    from sunlit.prepare import scale_warnings

    assert scale_warnings(load_scene(bundle_copy)) == []
    mesh = load_mesh(bundle_copy / "geometry.ply")
    save_mesh(bundle_copy / "geometry.ply", Mesh(mesh.vertices * 1000.0, mesh.faces))   # modelled in millimetres
    warnings = scale_warnings(load_scene(bundle_copy))
    assert len(warnings) == 1 and "spans 2.83e+05 m" in warnings[0] and "metres" in warnings[0]


def test_a_panorama_inside_the_geometry_is_exit_2(bundle_copy, capsys):
    """Captured from inside a building (no sky seen): nothing measures the sky, so prepare says so."""
    from sunlit.cli import main

    toml = (bundle_copy / "scene.toml").read_text()
    (bundle_copy / "scene.toml").write_text(toml.replace("position = [1.5, 6.0, 1.6]", "position = [7.0, 0.5, 2.0]"))
    assert main(["prepare", str(bundle_copy), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "envmap.position" in err[0] and "sky" in err[0]
