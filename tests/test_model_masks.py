"""Diffuse masks from the model (issue #18, item 5): ``[geometry] non_diffuse`` (the mesh's part names) and
``non_diffuse_boxes``, rendered into both views by ``prepare``, against the fixtures' hand-made masks.

The fixtures' ``envmap_diffuse.png`` and ``camera_diffuse.png`` were rendered by Mitsuba (a window AOV at 64
rays a pixel, white where no ray met a window: ``tools/render_fixture.py``), so they are the masks a careful
hand would paint. Their windows are the panels of ``tools/fixture_scene.py``, 2 cm in front of the walls.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.conventions import camera_rays, equirect_directions
from sunlit.geometry import RayCaster
from sunlit.io.images import read_hdr, read_mask
from sunlit.io.meshes import load_mesh
from sunlit.masks import on_non_diffuse
from sunlit.prepare import cache_key, load_prepared, prepare
from sunlit.prepare.views import diffuse_masks, view_hits
from sunlit.scene import load_scene
from sunlit.validate import InputError

REPO = Path(__file__).resolve().parents[1]
# the window panels of tools/fixture_scene.py, 1 cm either side of their plane (short of the wall behind,
# which a box reaching it would mark where the panel's edge reveals it)
WINDOWS = {
    "courtyard": [[3.97, -1.6, 1.5, 3.99, 0.0, 3.2],      # window_b, on house B's west wall
                  [-7.0, 4.97, 2.0, -5.0, 4.99, 4.0]],    # window_a, on house A's south wall (in neither view)
    "plaza": [[-6.0, 7.97, 2.0, -3.0, 7.99, 4.5],         # window_hall
              [7.97, 3.0, 4.0, 7.99, 5.0, 7.0]],          # window_tower
}
MIN_IOU = 0.9          # of the non-diffuse pixels, model against hand-made (measured 0.997-1.0)
HAND_MASKS = ('diffuse_mask = "envmap_diffuse.png"\n', 'diffuse_mask = "camera_diffuse.png"\n')


def site_copy(site: str, dst: Path, geometry: str, *, hand_masks: bool = False) -> Path:
    """A writable copy of ``examples/<site>`` (without its cache) with ``geometry`` added to its ``[geometry]``
    table, and without its hand-made masks unless ``hand_masks``."""
    shutil.copytree(REPO / "examples" / site, dst, ignore=shutil.ignore_patterns(".sunlit"))
    text = (dst / "scene.toml").read_text()
    text = text.replace('mesh = "geometry.ply"\n', f'mesh = "geometry.ply"\n{geometry}\n')
    if not hand_masks:
        for line in HAND_MASKS:
            text = text.replace(line, "")
    (dst / "scene.toml").write_text(text)
    return dst


def boxes_toml(site: str) -> str:
    return f"non_diffuse_boxes = {json.dumps(WINDOWS[site])}"


def view_masks(scene):
    """The panorama's and the camera's diffuse masks, as ``prepare`` makes them (no prepare run)."""
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    env = view_hits(caster, scene.envmap.position, equirect_directions(scene.envmap.height, scene.envmap.heading_deg))
    cam = view_hits(caster, scene.camera.camera.position, camera_rays(scene.camera.camera))
    return diffuse_masks(scene, caster, scene.camera.camera, env, cam)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else 1.0


def agreement(site: str, masks) -> dict[str, float]:
    """IoU of the non-diffuse pixels of each view against the hand-made PNGs, asserted over ``MIN_IOU``."""
    out = {}
    for view, mask in zip(("envmap", "camera"), masks):
        hand = ~read_mask(REPO / "examples" / site / f"{view}_diffuse.png")
        out[view] = iou(~mask, hand)
        print(f"{site} {view}: {int((~mask).sum())} non-diffuse pixels from the model, {int(hand.sum())} by hand, "
              f"IoU {out[view]:.3f}")
        assert mask.shape == hand.shape and mask.dtype == bool
        assert out[view] > MIN_IOU, (site, view)
    return out


def write_named_obj(src: Path, dst: Path, windows: list[list[float]]) -> None:
    """``src``'s triangles as an OBJ: the faces inside ``windows`` (boxes) in the group ``window_b`` with the
    material ``glass``, the rest in ``walls`` with ``stone``, all in the object ``courtyard``."""
    mesh = load_mesh(src)
    centroid = mesh.triangles.mean(axis=1)
    boxes = np.asarray(windows, float).reshape(-1, 2, 3)
    glass = np.zeros(len(mesh.faces), bool)
    for lo, hi in boxes:
        glass |= np.all((centroid >= lo) & (centroid <= hi), axis=-1)
    assert glass.any() and not glass.all()
    lines = ["o courtyard"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist()]
    for group, material, faces in (("walls", "stone", mesh.faces[~glass]), ("window_b", "glass", mesh.faces[glass])):
        lines += [f"g {group}", f"usemtl {material}"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    dst.write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- the per-ray test


def test_on_non_diffuse_boxes_named_faces_and_misses():
    boxes = np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    points = np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5], [np.nan] * 3, [2.0, 2.0, 2.0]])
    faces = np.array([0, 1, -1, 2])
    named = np.array([False, False, True])          # the last face named: a miss (-1) must not read it
    got = on_non_diffuse(points, faces, named, boxes)
    assert got.dtype == bool and got.shape == (4,)
    assert got.tolist() == [True, False, False, True]
    assert on_non_diffuse(points, None, None, boxes).tolist() == [True, False, False, False]
    assert not on_non_diffuse(points, None, None, np.zeros((0, 2, 3))).any()


# ---------------------------------------------------------------- against the hand-made masks


@pytest.mark.parametrize("site", ["courtyard", "plaza"])
def test_boxes_around_the_windows_agree_with_the_hand_made_masks(site, tmp_path):
    scene = load_scene(site_copy(site, tmp_path / site, boxes_toml(site)))
    assert scene.envmap.diffuse_mask is None and scene.camera.diffuse_mask is None
    assert scene.non_diffuse.boxes.shape == (2, 2, 3) and scene.non_diffuse.faces is None
    agreement(site, view_masks(scene))


def test_boxes_and_a_hand_made_mask_combine(tmp_path):
    """Both given, a pixel is diffuse where the PNG and the model say so (AND): the plaza's hand-made masks
    (its windows) and a box around its kiosk (``tools/fixture_scene.py``), as if the kiosk were glass."""
    kiosk = "non_diffuse_boxes = [[-4.01, -1.01, 0.01, -1.49, 1.51, 3.01]]"
    hand = load_scene(REPO / "examples" / "plaza")
    both = view_masks(load_scene(site_copy("plaza", tmp_path / "both", kiosk, hand_masks=True)))
    model = view_masks(load_scene(site_copy("plaza", tmp_path / "model", kiosk)))
    for got, png, box in zip(both, (hand.envmap.diffuse_mask, hand.camera.diffuse_mask), model):
        np.testing.assert_array_equal(got, png & box)
        assert (~got).sum() > max((~png).sum(), (~box).sum())       # each adds pixels the other lacks


def test_a_named_obj_group_is_masked(tmp_path):
    """The courtyard's geometry as an OBJ whose window is the group ``window_b`` with the material ``glass``:
    either name masks it as the hand-made PNGs do; a glob matches; the object's name takes every face."""
    bundle = site_copy("courtyard", tmp_path / "courtyard", 'non_diffuse = ["glass"]')
    write_named_obj(bundle / "geometry.ply", bundle / "geometry.obj", WINDOWS["courtyard"])
    toml = bundle / "scene.toml"
    toml.write_text(toml.read_text().replace('mesh = "geometry.ply"', 'mesh = "geometry.obj"'))
    scene = load_scene(bundle)
    assert scene.mesh.names() == ["courtyard", "glass", "stone", "walls", "window_b"]
    assert len(scene.mesh.faces) == len(load_mesh(bundle / "geometry.ply").faces)
    by_material = view_masks(scene)
    agreement("courtyard", by_material)
    text = toml.read_text()
    for patterns in ('["window_b"]', '["win*"]'):
        toml.write_text(text.replace('non_diffuse = ["glass"]', f"non_diffuse = {patterns}"))
        for got, want in zip(view_masks(load_scene(bundle)), by_material):
            np.testing.assert_array_equal(got, want)
    assert load_mesh(bundle / "geometry.obj").named_faces("court*").all()


def test_gltf_node_mesh_and_material_names(tmp_path):
    import trimesh

    wall, pane = trimesh.creation.box(), trimesh.creation.box()
    pane.apply_translation([3.0, 0.0, 0.0])
    pane.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
        name="Glass", baseColorFactor=[200, 200, 255, 255]))
    scene = trimesh.Scene()
    scene.add_geometry(wall, geom_name="wall_mesh", node_name="Wall")
    scene.add_geometry(pane, geom_name="pane_mesh", node_name="Window.001")
    scene.export(tmp_path / "site.glb")
    mesh = load_mesh(tmp_path / "site.glb")
    assert {"Wall", "wall_mesh", "Window.001", "pane_mesh", "Glass"} <= set(mesh.names())
    for pattern in ("Glass", "Window.*", "pane_*"):
        named = mesh.named_faces(pattern)
        assert named.sum() == 12 and np.all(mesh.triangles[named][..., 0] > 2.0), pattern
    assert not mesh.named_faces("glass").any()                # case-sensitive, as the file spells it


# ---------------------------------------------------------------- bad input: exit 2


def _prepare_cli(bundle: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sunlit", "prepare", str(bundle), "--quiet"],
                          capture_output=True, text=True, timeout=300)


def test_a_pattern_matching_nothing_is_exit_2_naming_the_key_and_the_names(tmp_path):
    bundle = site_copy("courtyard", tmp_path / "courtyard", 'non_diffuse = ["glass", "windw*"]')
    write_named_obj(bundle / "geometry.ply", bundle / "geometry.obj", WINDOWS["courtyard"])
    toml = bundle / "scene.toml"
    toml.write_text(toml.read_text().replace('mesh = "geometry.ply"', 'mesh = "geometry.obj"'))
    with pytest.raises(InputError, match=r"scene\.toml: geometry\.non_diffuse\[1\]: 'windw\*' matches no part of "
                       r"geometry\.obj \(its parts are named: courtyard, glass, stone, walls, window_b\)"):
        load_scene(bundle)
    result = _prepare_cli(bundle)
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert result.returncode == 2 and len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert "scene.toml" in lines[0] and "geometry.non_diffuse[1]" in lines[0] and "window_b" in lines[0]
    assert not (bundle / ".sunlit").exists()


@pytest.mark.parametrize("value,key,message", [
    ('non_diffuse = ["glass"]', "geometry.non_diffuse[0]", "geometry.ply names none of its parts"),   # a PLY
    ('non_diffuse = "glass"', "geometry.non_diffuse", "expected a list"),
    ('non_diffuse = [""]', "geometry.non_diffuse[0]", "empty"),
    ("non_diffuse_boxes = [[0, 0, 0, 1, 1]]", "geometry.non_diffuse_boxes[0]", "list of 6 numbers"),
    ("non_diffuse_boxes = [[0, 0, 2, 1, 1, 1]]", "geometry.non_diffuse_boxes[0]", "max > min"),
    ("non_diffuse_boxes = [0, 0, 0, 1, 1, 1]", "geometry.non_diffuse_boxes[0]", "list of 6 numbers"),
])
def test_bad_non_diffuse_values_name_the_file_and_key(value, key, message, tmp_path):
    bundle = site_copy("courtyard", tmp_path / "courtyard", value)
    with pytest.raises(InputError) as info:
        load_scene(bundle)
    assert f"scene.toml: {key}: " in str(info.value) and message in str(info.value), str(info.value)


def test_the_cache_key_follows_the_non_diffuse_spec(tmp_path):
    plain = cache_key(load_scene(site_copy("courtyard", tmp_path / "a", "")))
    boxed = cache_key(load_scene(site_copy("courtyard", tmp_path / "b", boxes_toml("courtyard"))))
    moved = [[3.97, -1.6, 1.5, 3.99, 0.1, 3.2]] + WINDOWS["courtyard"][1:]
    other = cache_key(load_scene(site_copy("courtyard", tmp_path / "c", f"non_diffuse_boxes = {json.dumps(moved)}")))
    assert len({plain, boxed, other}) == 3


# ---------------------------------------------------------------- prepare with the model's masks


@pytest.fixture(scope="module")
def prepared_with_boxes(tmp_path_factory):
    """The courtyard prepared with the windows' boxes and without its hand-made masks (with its report)."""
    bundle = site_copy("courtyard", tmp_path_factory.mktemp("boxes") / "courtyard", boxes_toml("courtyard"))
    scene = load_scene(bundle)
    prep, reused = prepare(scene, progress=False)
    assert not reused
    return scene, prep


@pytest.mark.slow
def test_prepare_uses_writes_and_caches_the_model_masks(prepared_with_boxes):
    scene, prep = prepared_with_boxes
    agreement("courtyard", (prep.envmap_diffuse, prep.camera_diffuse))
    # the estimator's psi reads the scene's masks: prepare set them (adopt), as it does from the cache
    assert scene.envmap.diffuse_mask is prep.envmap_diffuse and scene.camera.diffuse_mask is prep.camera_diffuse
    report = scene.root / ".sunlit" / "report"
    for view in ("envmap", "camera"):
        np.testing.assert_array_equal(read_mask(report / f"{view}_diffuse.png"), getattr(prep, f"{view}_diffuse"))
    record = json.loads((scene.root / ".sunlit" / "prepare.json").read_text())
    assert record["info"]["non_diffuse_pixels"] == {"envmap": 142, "camera": 0}
    # window_a is in neither view: said once, by its index
    assert [w for w in record["info"]["warnings"] if "non_diffuse_boxes [1]:" in w]
    again = load_scene(scene.root)
    cached, reused = prepare(again, progress=False)
    assert reused
    np.testing.assert_array_equal(again.envmap.diffuse_mask, prep.envmap_diffuse)
    np.testing.assert_array_equal(cached.camera_diffuse, prep.camera_diffuse)


@pytest.mark.slow
def test_the_model_masks_give_the_albedo_of_the_hand_made_ones(prepared_with_boxes, cache):
    """Prepared with the boxes and no PNGs, the panorama's and the camera's albedo are as good as with the
    hand-made PNGs (``cache``: the courtyard prepared as committed), over the diffuse pixels of the truth."""
    _, prep = prepared_with_boxes
    hand = load_prepared(cache)
    errors = {}
    for view in ("envmap", "camera"):
        truth = read_hdr(REPO / "examples" / "courtyard" / "truth" / f"{view}_albedo.exr")
        diffuse = read_mask(REPO / "examples" / "courtyard" / f"{view}_diffuse.png")     # the windows left out
        for name, p in (("model", prep), ("hand", hand)):
            albedo = getattr(p, view).albedo
            use = diffuse & np.all(np.isfinite(albedo), -1) & (truth.min(-1) > 0.02)
            errors[view, name] = float(np.median(np.abs(albedo[use] - truth[use]) / truth[use]))
        print(f"{view} albedo: median relative error {errors[view, 'model']:.4f} with the model's masks, "
              f"{errors[view, 'hand']:.4f} with the hand-made ones")
        assert errors[view, "model"] <= errors[view, "hand"] + 0.002
