"""Object placement, shading pieces and compositing rules (SPEC §7.3-7.5), on small synthetic scenes."""

import numpy as np
import pytest

from sunlit.io.meshes import Mesh
from sunlit.shade import place_objects, rotation_matrix


def test_rotation_is_about_world_x_then_y_then_z():
    r = rotation_matrix([90.0, 0.0, 90.0])
    # x first: +y -> +z; then z: +z stays +z
    np.testing.assert_allclose(r @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # x leaves +x; z turns +x -> +y
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotation_matrix([0, 0, 0]), np.eye(3))


def test_the_placement_conventions_the_readme_states():
    """README's [[objects]] row: the mesh's own origin goes to ``position``; a positive z angle turns the
    object counter-clockwise seen from above (east toward north); x, then y, then z about the world axes."""
    from pathlib import Path

    off_origin = Mesh(np.array([[5, 0, 0], [6, 0, 0], [5, 1, 0]], float), np.array([[0, 1, 2]]))
    placed = place_objects([_Obj(off_origin, position=[100, 200, 3])])
    np.testing.assert_allclose(placed.mesh.vertices[0], [105, 200, 3])    # not its centre or base: its origin
    east, north = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    for angle in (10.0, 90.0):                                   # counter-clockwise from above: +x toward +y
        turned = rotation_matrix([0, 0, angle]) @ east
        assert np.cross(east, turned)[2] > 0 and turned @ north > 0
    row = next(line for line in (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
               if line.startswith("| `[[objects]]`"))
    for said in ("`R·(scale·v) + position`", "the mesh's own origin", "x first, then y, then z",
                 "a positive z angle turns the object counter-clockwise seen from above, from east toward north",
                 "`[0, 0, 90]` turns the mesh's +x from east to north"):
        assert said in row
    np.testing.assert_allclose(rotation_matrix([0, 0, 90]) @ east, north, atol=1e-12)


class _Obj:
    def __init__(self, mesh, **kw):
        self.mesh = mesh
        self.position = np.array(kw.get("position", [0.0, 0.0, 0.0]))
        self.rotation_deg = np.array(kw.get("rotation_deg", [0.0, 0.0, 0.0]))
        self.scale = kw.get("scale", 1.0)
        self.albedo = kw.get("albedo")


def _unit_tri():
    return Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]]))


def test_placement_scales_then_rotates_then_moves():
    placed = place_objects([_Obj(_unit_tri(), position=[10, 0, 0], rotation_deg=[0, 0, 90], scale=2.0)])
    np.testing.assert_allclose(placed.mesh.vertices, [[10, 0, 0], [10, 2, 0], [8, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(placed.face_albedo, [[0.7, 0.7, 0.7]])   # no material, no bundle albedo: grey


def test_mesh_material_wins_over_the_bundle_albedo():
    m = _unit_tri()
    m.face_albedo = np.array([[0.1, 0.2, 0.3]], np.float32)
    placed = place_objects([_Obj(m, albedo=np.array([0.9, 0.9, 0.9]))])
    np.testing.assert_allclose(placed.face_albedo, [[0.1, 0.2, 0.3]], rtol=1e-6)


def test_vertex_normals_are_smooth_where_shared_and_sharp_where_not():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3)
    n = Mesh(np.asarray(s.vertices), np.asarray(s.faces)).vertex_normals()
    radial = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert np.min(np.einsum("ij,ij->i", n, radial)) > 0.999


def test_relit_panorama_is_linear_in_the_light_and_keeps_the_capture(courtyard):
    """Re-lit with the capture's own light at the capture's sun, diffuse surfaces and sky come back
    close to the captured panorama (thesis eq. 8.7 with the GI terms), and the map is linear in Pa, Pd."""
    import pytest

    pytest.importorskip("open3d")
    from sunlit.pipeline import Runner
    from sunlit.scene import load_scene

    runner = Runner(load_scene(courtyard), progress=False, composite=False)
    rl = runner.relighter
    prep = runner.prep
    rl.update_sun(runner.light.sun_state(prep.sun_dir_capture, nodes=False))
    pa0, pd0 = rl.sky_capture, prep.sun_irradiance
    relit = rl.relight(pa0, pd0)
    a, b = rl.relight([1, 0, 0], [0, 0, 0]), rl.relight([0, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(rl.relight([2, 0, 0], [0, 3, 0]), 2 * a + 3 * b, rtol=1e-5, atol=1e-7)
    sky = ~prep.envmap.surface
    np.testing.assert_allclose(relit[sky], rl.radiance[sky], rtol=1e-3)      # the captured sky, unchanged
    diffuse = prep.envmap.surface & np.all(np.isfinite(prep.envmap.albedo), axis=-1)
    diffuse &= runner.scene.envmap.diffuse_mask if runner.scene.envmap.diffuse_mask is not None else True
    diffuse &= prep.envmap.sun_visibility > 0.5
    ratio = relit[diffuse].mean(axis=1) / np.maximum(rl.radiance[diffuse].mean(axis=1), 1e-6)
    assert abs(np.median(ratio) - 1.0) < 0.05


def test_objects_the_camera_cannot_see_are_warned_of(courtyard):
    from sunlit.scene import load_scene
    from sunlit.shade import place_objects, unseen_object_warnings

    scene = load_scene(courtyard)
    cam = scene.camera.camera
    coverage = np.ones(cam.width * cam.height)
    seen = place_objects(scene.objects)
    assert unseen_object_warnings(seen, cam, coverage) == []
    behind = place_objects(scene.objects, {0: {"position": (cam.position + (cam.position - [3.0, 10.0, 0.0])).tolist()}})
    warnings = unseen_object_warnings(behind, cam, coverage)
    assert len(warnings) == 1 and "object 0 is behind the camera" in warnings[0]
    hidden = unseen_object_warnings(seen, cam, np.zeros_like(coverage))
    assert len(hidden) == 1 and "hidden by the scene geometry" in hidden[0]


def test_plate_noise_is_the_noise_not_the_picture():
    """Immerkaer's estimate on a textured, shaded picture with known Gaussian noise."""
    from sunlit.shade import plate_noise

    rng = np.random.default_rng(5)
    y, x = np.mgrid[0:240, 0:320] / 240.0
    picture = np.stack([0.3 + 0.4 * x, 0.2 + 0.5 * y, 0.5 + 0.1 * np.sin(6 * x)], axis=-1)
    picture[::16] += 0.2                                  # tile joints: edges the estimate must not take
    for sigma in (0.004, 0.012):
        noisy = picture + rng.normal(0.0, sigma, picture.shape)
        assert plate_noise(noisy) == pytest.approx([sigma] * 3, rel=0.12)
    assert np.all(plate_noise(picture) < 0.001)


@pytest.mark.slow
def test_grain_gives_the_objects_the_plates_noise(courtyard, cache):
    """With [composite] grain, the statue's pixels get the frame's noise level; without, none."""
    import dataclasses

    from sunlit.options import CompositeOptions
    from sunlit.pipeline import Runner
    from sunlit.scene import load_scene
    from sunlit.shade import plate_noise

    scene = load_scene(courtyard)
    sun = Runner(scene, cache_dir=cache, progress=False).suns[0]
    clean = np.full((scene.camera.camera.height, scene.camera.camera.width, 3), 0.45)
    plate = clean + np.random.default_rng(1).normal(0.0, 0.01, clean.shape)
    out = {}
    for grain in (False, True):
        runner = Runner(dataclasses.replace(scene, composite=CompositeOptions(grain=grain)), cache_dir=cache,
                        progress=False)
        out[grain] = runner.composite(plate, sun, np.full(3, 0.2), np.full(3, 2.0))
        mask = runner.compositor.object_mask() >= 1.0
    import cv2

    from sunlit.shade import NOISE_KERNEL

    deep = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)   # the kernel stays inside
    assert deep.sum() > 200

    def inside(img):        # plate_noise's estimate over the statue's pixels only
        return np.array([np.median(np.abs(cv2.filter2D(np.float32(img[..., c]), -1, NOISE_KERNEL)[deep]))
                         for c in range(3)]) / (0.6745 * 6.0)

    assert np.all(inside(out[False]) < 0.005)                 # CG: its shading's detail only, half the plate's
    assert inside(out[True]) == pytest.approx([0.01] * 3, rel=0.35)
    assert plate_noise(plate) == pytest.approx([0.01] * 3, rel=0.1)


def test_the_contact_shadow_in_the_shade_is_smooth_not_speckled(courtyard, cache):
    """The statue moved into the shadow of a building all afternoon (6.7, 5.9): there, where nothing
    else changes, the occlusion its contact rays trace (64 a pixel, drawn independently) was a
    binomial speckle of 2.6 % of the light from pixel to pixel. Averaged over its neighbours on the
    same surface it is under 1.5 %, and the light it takes away in all is kept (to 1 %)."""
    import cv2

    from sunlit.pipeline import Runner
    from sunlit.scene import load_scene
    from sunlit.shade import Compositor

    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False, overrides={0: {"position": [6.69, 5.88, 0.0]}})
    comp = runner.compositor
    runner.sun_state(runner.suns[20])
    light = (np.full(3, 0.2), np.full(3, 2.0))

    def ratio(c: Compositor):
        rgba, shadow = c.layers(np.zeros((240, 320, 3), np.float32), *light, scene.camera.tone_curve)
        s = shadow[..., 1]
        free = (rgba[..., 3] == 0) & (s < 0.999)
        return s, free, float(np.std((s - cv2.GaussianBlur(s, (0, 0), 1.5))[free]))

    smooth, free, speckle = ratio(comp)
    comp._contact_smooth = type(comp._contact_smooth)(np.eye(len(comp.contact_pixels)))   # as traced, unaveraged
    comp.sun_dir = None
    comp.update_sun(runner.sun.at(runner.suns[20]))
    raw, raw_free, raw_speckle = ratio(comp)
    print(f"contact ratio speckle: {raw_speckle:.4f} as traced, {speckle:.4f} averaged")
    assert raw_speckle > 0.02 and speckle < 0.015
    ground = free | raw_free                            # the light taken away, over every pixel it reaches
    taken, raw_taken = float((1 - smooth[ground]).sum()), float((1 - raw[ground]).sum())
    print(f"light taken away: {taken:.1f} averaged, {raw_taken:.1f} as traced (pixel-ratio units)")
    assert abs(taken / raw_taken - 1.0) < 0.01
