"""``sunlit export``: lighting.json in three.js terms (SPEC §14), checked against closed forms, the
courtyard's truth and, with the ``clients`` marker, three.js itself in Node."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.export import enu_to_y_up_sh, irradiance_sh9, project_sh9, to_y_up
from sunlit.probes import SH_CONVOLUTION, sh_basis, sh_irradiance, sphere_directions


def test_y_up_axes_are_gltfs():
    east, north, up = np.eye(3)
    np.testing.assert_allclose(to_y_up(east), [1, 0, 0])
    np.testing.assert_allclose(to_y_up(up), [0, 1, 0])
    np.testing.assert_allclose(to_y_up(north), [0, 0, -1])          # glTF's forward is -z


def test_sh9_irradiance_of_closed_forms():
    d = sphere_directions(20000)
    omega = np.full(len(d), 4 * np.pi / len(d))
    # a uniform radiance of 1 gives irradiance pi facing anywhere
    sh = project_sh9(np.ones((len(d), 3)), d, omega)
    e = irradiance_sh9(sh, to_y_up(d[:50]))
    np.testing.assert_allclose(e, np.pi, rtol=1e-3)
    # radiance 1 over the upper hemisphere (a uniform sky): pi facing up, 0 facing down, pi/2 sideways;
    # order 2 keeps these to within the known truncation (Ramamoorthi & Hanrahan: < 3 % at up)
    sky = np.where(d[:, 2:] > 0, 1.0, 0.0) * np.ones((1, 3))
    sh = project_sh9(sky, d, omega)
    up, down, side = irradiance_sh9(sh, np.array([[0, 1.0, 0], [0, -1.0, 0], [1.0, 0, 0]]))[:, 0]
    assert up == pytest.approx(np.pi, rel=0.03) and abs(down) < 0.1 and side == pytest.approx(np.pi / 2, rel=0.02)
    # a lobe toward ENU east is three.js's +x: coefficient 3 (Y11 = 0.488603 x) carries it
    east = np.maximum(d[:, 0], 0)[:, None] ** 4 * np.ones((1, 3))
    sh = project_sh9(east, d, omega)
    assert sh[3, 0] > 0 and abs(sh[1, 0]) < 1e-3 and abs(sh[2, 0]) < 1e-3


def test_enu_coefficients_rotate_into_y_up_ones():
    """sunlit's probes keep SH over ENU directions; the export turns them into Y-up ones: the same
    function, whichever way it is evaluated."""
    rng = np.random.default_rng(4)
    c_enu = rng.normal(size=(9, 3))
    c_yup = enu_to_y_up_sh() @ c_enu
    d = sphere_directions(200)
    np.testing.assert_allclose(sh_basis(to_y_up(d)) @ c_yup, sh_basis(d) @ c_enu, atol=1e-9)


@pytest.fixture(scope="module")
def lighting(courtyard, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    r = subprocess.run([sys.executable, "-m", "sunlit", "export", str(courtyard), "--out", str(out), "--cache",
                        str(cache), "--format", "json,exr", "--quiet"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    return json.loads((out / "lighting.json").read_text()), out


@pytest.mark.slow
def test_lighting_json_on_the_courtyard(lighting, courtyard):
    from sunlit.solar import sun_position

    doc, _ = lighting
    truth = json.loads((courtyard / "truth.json").read_text())
    assert doc["format"] == "sunlit-lighting/1" and "sh9" in doc["conventions"] and "units" in doc["conventions"]
    frames = doc["frames"]
    assert [f["frame"] for f in frames] == list(range(36))
    sky_err, sun_err, angle = [], [], []
    for f, t in zip(frames, truth["frames"]):
        d = np.array(f["sun"]["direction_enu"])
        np.testing.assert_allclose(f["sun"]["direction_y_up"], [d[0], d[2], -d[1]], atol=1e-9)
        az, el = sun_position([f["time"]], 57.0488, 9.9217, 10.0)
        spa = np.array([np.sin(np.radians(az[0])) * np.cos(np.radians(el[0])),
                        np.cos(np.radians(az[0])) * np.cos(np.radians(el[0])), np.sin(np.radians(el[0]))])
        angle.append(np.degrees(np.arccos(np.clip(d @ spa, -1, 1))))
        up = irradiance_sh9(np.array(f["sky"]["sh9"]), np.array([[0.0, 1.0, 0.0]]))[0]
        sky_err.append(np.abs(up / np.array(t["ambient"]) - 1).max())
        sun_err.append(np.abs(np.array(f["sun"]["irradiance"]) / np.array(t["direct"]) - 1).max())
        assert len(f["environment"]["sh9"]) == 9 and len(f["probes"]["sh9"]) == len(doc["probes"]["positions_y_up"])
    print(f"sun direction vs SPA: max {max(angle):.2e} deg; sky irradiance at up vs truth Pa: median "
          f"{np.median(sky_err):.2%}; sun irradiance vs truth Pd: median {np.median(sun_err):.2%}")
    assert max(angle) < 0.01
    assert np.median(sky_err) < 0.05 and np.median(sun_err) < 0.05


@pytest.mark.slow
def test_exported_probes_give_sunlits_own_irradiance(lighting, courtyard, cache):
    """The probes' sh9, evaluated as three.js does (Y-up normals, radiance coefficients), equal sunlit's
    own irradiance at the probe (ENU normals, its irradiance coefficients) to 1e-4."""
    from sunlit.export import row_light
    from sunlit.pipeline import Runner, frame_suns, read_estimates
    from sunlit.scene import load_scene

    doc, out = lighting
    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False)
    row = read_estimates(out)[20]
    runner.sun_state(frame_suns(scene)[20])
    own = runner.probes.coefficients(*row_light(row))            # (P, 9, 3) irradiance SH over ENU
    normals = sphere_directions(10)
    for p in (0, len(own) // 2, len(own) - 1):
        exported = np.array(doc["frames"][20]["probes"]["sh9"][p])
        ours = sh_irradiance(own[p], normals)
        theirs = irradiance_sh9(exported, to_y_up(normals))
        np.testing.assert_allclose(theirs, ours, rtol=1e-4, atol=1e-6 * np.abs(ours).max())
    assert np.allclose(SH_CONVOLUTION[[0, 1, 4]], [np.pi, 2 * np.pi / 3, np.pi / 4])


@pytest.mark.slow
def test_exr_layers_rebuild_the_composite(lighting, courtyard, cache):
    """plate * shadow * (1 - A) + RGB, in linear light and encoded, is sunlit's own composite to 0.5 levels."""
    from sunlit.export import row_light
    from sunlit.io.images import read_exr_channels, read_ldr_codes
    from sunlit.pipeline import Runner, frame_suns, read_estimates
    from sunlit.scene import load_scene

    _, out = lighting
    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False)
    rows = read_estimates(out)
    tone = scene.camera.tone_curve
    assert len(list((out / "layers").glob("*.exr"))) == 36
    for i in (0, 14, 26):                                   # clear, cloud, car
        ch = read_exr_channels(out / "layers" / f"{i:04d}.exr")
        rgb = np.stack([ch[c] for c in "RGB"], -1)
        alpha = ch["A"][..., None]
        shadow = np.stack([ch[f"shadow.{c}"] for c in "RGB"], -1)
        np.testing.assert_array_equal(ch["mask"], ch["A"])
        plate_codes = read_ldr_codes(scene.frames.frames[i].file)
        rebuilt = tone.encode(np.maximum(tone.decode(plate_codes) * shadow * (1 - alpha) + rgb, 0.0)) * 255
        ours = runner.composite(plate_codes, frame_suns(scene)[i], *row_light(rows[i])) * 255
        assert np.abs(np.clip(rebuilt, 0, 255) - ours).max() <= 0.5
        assert alpha.max() == 1.0 and (shadow < 0.9).any()      # the statue and its shadow are in the layers


@pytest.mark.clients
def test_threejs_reads_the_sh9(lighting, tmp_path):
    """three.js in Node: SphericalHarmonics3.fromArray + getIrradianceAt at 10 normals equals the
    irradiance sunlit computes from the same coefficients, to 1e-4 (needs node, npm and the registry)."""
    if not (shutil.which("node") and shutil.which("npm")):
        pytest.skip("node and npm are not installed")
    doc, _ = lighting
    install = subprocess.run(["npm", "install", "--silent", "three"], cwd=tmp_path, capture_output=True, text=True,
                             timeout=300)
    if install.returncode != 0:
        pytest.skip(f"npm install three failed: {install.stderr.strip()[:200]}")
    normals = to_y_up(sphere_directions(10))
    sh = doc["frames"][7]["sky"]["sh9"]
    script = tmp_path / "check.mjs"
    script.write_text(
        "import { SphericalHarmonics3, Vector3 } from 'three';\n"
        f"const sh = new SphericalHarmonics3().fromArray({json.dumps(np.ravel(sh).tolist())});\n"
        f"const normals = {json.dumps(normals.tolist())};\n"
        "console.log(JSON.stringify(normals.map(n => sh.getIrradianceAt(new Vector3(...n), new Vector3()).toArray())));\n")
    r = subprocess.run(["node", str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    theirs = np.array(json.loads(r.stdout))
    ours = irradiance_sh9(np.array(sh), normals)
    np.testing.assert_allclose(theirs, ours, rtol=1e-4)


def _export(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sunlit", "export", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


def test_bad_export_input_is_exit_2(courtyard, tmp_path):
    r = _export(str(courtyard), "--out", str(tmp_path / "o"), "--format", "json,fbx", cwd=tmp_path)
    assert r.returncode == 2 and "--format" in r.stderr and "fbx" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "empty").mkdir()
    r = _export(str(courtyard), "--out", str(tmp_path / "o"), "--from", str(tmp_path / "empty"), cwd=tmp_path)
    assert r.returncode == 2 and "--from" in r.stderr and "estimates.jsonl" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_sun_orientation_turns_z_onto_the_sun():
    from scipy.spatial.transform import Rotation

    from sunlit.export_usd import sun_orientation

    for d in ([0.3, -0.5, 0.8], [0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0], [-0.2, 0.9, 0.01]):
        d = np.array(d) / np.linalg.norm(d)
        w, x, y, z = sun_orientation(d)
        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).apply([0, 0, 1.0]), d, atol=1e-12)


@pytest.mark.slow
def test_usd_stage_has_the_sun_at_every_time_code(lighting, courtyard, cache, tmp_path):
    """Read back with usd-core: the DistantLight's local +Z is the exported sun direction (and SPA's)
    within 0.05 degrees at every time code; Z up, metres; a dome texture per frame; meshes and camera."""
    from pxr import Gf, Usd, UsdGeom, UsdLux

    doc, out = lighting
    r = subprocess.run([sys.executable, "-m", "sunlit", "export", str(courtyard), "--out", str(tmp_path), "--from",
                        str(out), "--format", "usd", "--cache", str(cache), "--quiet"], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    stage = Usd.Stage.Open(str(tmp_path / "scene.usda"))
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    sun = stage.GetPrimAtPath("/World/Sun")
    assert sun.IsA(UsdLux.DistantLight)
    light = UsdLux.DistantLight(sun)
    worst = 0.0
    for f in doc["frames"]:
        t = Usd.TimeCode(f["frame"])
        m = UsdGeom.Xformable(sun).ComputeLocalToWorldTransform(t)
        z = np.array(m.TransformDir(Gf.Vec3d(0, 0, 1)))
        want = np.array(f["sun"]["direction_enu"])
        worst = max(worst, np.degrees(np.arccos(np.clip(z @ want / np.linalg.norm(z), -1, 1))))
        colour = np.array(light.GetColorAttr().Get(t)) * light.GetIntensityAttr().Get(t)
        np.testing.assert_allclose(colour, f["sun"]["irradiance"], rtol=1e-5)
        tex = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky")).GetTextureFileAttr().Get(t)
        assert (tmp_path / tex.path).is_file()
    print(f"USD DistantLight +Z vs the exported sun: max {worst:.2e} deg")
    assert worst < 0.05
    default = Usd.TimeCode.Default()          # for clients that read no time samples: the first frame's sun
    m = UsdGeom.Xformable(sun).GetLocalTransformation(default)
    np.testing.assert_allclose(np.array(m.TransformDir(Gf.Vec3d(0, 0, 1))), doc["frames"][0]["sun"]["direction_enu"],
                               atol=1e-5)
    assert light.GetIntensityAttr().Get(default) == pytest.approx(light.GetIntensityAttr().Get(0))
    assert sun.GetAttribute("inputs:normalize").Get() is True
    from sunlit.export_usd import dome_rotation
    from sunlit.scene import load_scene

    m = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Sky")).ComputeLocalToWorldTransform(Usd.TimeCode(0))
    turned = np.array([list(m.TransformDir(Gf.Vec3d(*e))) for e in np.eye(3)]).T        # columns: local axes
    np.testing.assert_allclose(turned, dome_rotation(load_scene(courtyard).envmap.heading_deg), atol=1e-9)
    assert stage.GetPrimAtPath("/World/Site").IsA(UsdGeom.Mesh)
    assert stage.GetPrimAtPath("/World/Objects/Object_0").IsA(UsdGeom.Mesh)
    assert stage.GetPrimAtPath("/World/Camera").IsA(UsdGeom.Camera)
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera")).GetCamera(Usd.TimeCode.Default())
    fov = 2 * np.degrees(np.arctan(cam.horizontalAperture / 2 / cam.focalLength))
    assert fov == pytest.approx(62.0, abs=0.01)
    eye = np.array(cam.transform.ExtractTranslation())
    np.testing.assert_allclose(eye, [10.0, 17.0, 4.5], atol=1e-6)
    forward = np.array(cam.transform.TransformDir(Gf.Vec3d(0, 0, -1)))
    look = np.array([-0.5, 3.0, 0.8]) - eye
    assert np.degrees(np.arccos(forward @ look / np.linalg.norm(forward) / np.linalg.norm(look))) < 0.01


@pytest.mark.parametrize("heading", [0.0, 37.5, -120.0])
def test_dome_rotation_puts_the_panorama_where_sunlit_has_it(heading):
    """OpenEXR's latlong directions (UsdLux's DomeLight convention), turned by the dome's rotation, are
    SPEC §3's equirect directions of the same pixels."""
    from sunlit.conventions import equirect_directions
    from sunlit.export_usd import dome_rotation

    h = 16
    rows, cols = np.meshgrid(np.arange(h), np.arange(2 * h), indexing="ij")
    lat = np.pi / 2 - np.pi * (rows + 0.5) / h
    lon = np.pi - 2 * np.pi * (cols + 0.5) / (2 * h)            # left edge +pi, right edge -pi
    local = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    r = dome_rotation(heading)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(local @ r.T, equirect_directions(h, heading), atol=1e-12)


@pytest.mark.slow
def test_gltf_sun_is_animated_toward_the_sun(lighting, courtyard, cache, tmp_path):
    """Read back with pygltflib: a KHR_lights_punctual directional light whose node's local +Z (the light
    shines along -Z) follows the exported sun in Y-up axes at every key; colour x intensity = Pd through
    KHR_animation_pointer; the site and the statue as meshes, Y up."""
    import pygltflib
    from scipy.spatial.transform import Rotation

    doc, out = lighting
    r = subprocess.run([sys.executable, "-m", "sunlit", "export", str(courtyard), "--out", str(tmp_path), "--from",
                        str(out), "--format", "gltf", "--cache", str(cache), "--quiet"], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    g = pygltflib.GLTF2().load(str(tmp_path / "scene.glb"))
    blob = g.binary_blob()

    def read(index, width):
        acc = g.accessors[index]
        view = g.bufferViews[acc.bufferView]
        dtype = np.uint32 if acc.componentType == pygltflib.UNSIGNED_INT else np.float32
        return np.frombuffer(blob, dtype, acc.count * width, view.byteOffset + (acc.byteOffset or 0)).reshape(
            acc.count, width)

    assert "KHR_lights_punctual" in g.extensionsUsed and "KHR_animation_pointer" in g.extensionsUsed
    assert g.extensions["KHR_lights_punctual"]["lights"][0]["type"] == "directional"
    sun = next(k for k, n in enumerate(g.nodes) if n.name == "Sun")
    anim = g.animations[0]
    by_path = {c.target.path if c.target.path != "pointer" else c.target.extensions["KHR_animation_pointer"]["pointer"]
               .rsplit("/", 1)[1]: anim.samplers[c.sampler] for c in anim.channels}
    assert next(c for c in anim.channels if c.target.path == "rotation").target.node == sun
    times = read(by_path["rotation"].input, 1).ravel()
    quats = read(by_path["rotation"].output, 4)
    colours, peaks = read(by_path["color"].output, 3), read(by_path["intensity"].output, 1).ravel()
    assert list(times) == [float(f["frame"]) for f in doc["frames"]]
    worst = 0.0
    for f, q, c, p in zip(doc["frames"], quats, colours, peaks):
        z = Rotation.from_quat(q).apply([0.0, 0.0, 1.0])
        want = np.array(f["sun"]["direction_y_up"])
        worst = max(worst, np.degrees(np.arccos(np.clip(z @ want, -1, 1))))
        np.testing.assert_allclose(c * p, f["sun"]["irradiance"], rtol=1e-5)
    print(f"glTF sun node +Z vs the exported sun: max {worst:.2e} deg")
    assert worst < 0.05
    site = next(n for n in g.nodes if n.name == "Site")
    pos = read(g.meshes[site.mesh].primitives[0].attributes.POSITION, 3)
    from sunlit.scene import load_scene

    from sunlit.export import site_face_albedo
    from sunlit.pipeline import Runner

    scene = load_scene(courtyard)
    v = scene.mesh.vertices[scene.mesh.faces.ravel()]              # per-face colours: each face its own corners
    np.testing.assert_allclose(pos, np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1), atol=1e-4)
    runner = Runner(scene, cache_dir=cache, progress=False, composite=False)
    albedo = site_face_albedo(scene.mesh, runner.prep.nodes, runner.prep.node_albedo)
    colour = read(g.meshes[site.mesh].primitives[0].attributes.COLOR_0, 3)
    np.testing.assert_allclose(colour, np.repeat(albedo, 3, axis=0), atol=1e-6)
    statue = next(n for n in g.nodes if n.name == "Object_0")
    material = g.materials[g.meshes[statue.mesh].primitives[0].material]
    assert material.pbrMetallicRoughness.baseColorFactor[:3] == pytest.approx([0.72, 0.7, 0.66])
    assert material.extensions == {"KHR_materials_ior": {"ior": 1.0}}           # Lambertian: no specular
    assert g.meshes[statue.mesh].primitives[0].attributes.NORMAL is not None


@pytest.mark.clients
def test_khronos_validator_accepts_the_glb(lighting, courtyard, cache, tmp_path):
    """The Khronos glTF validator (npm gltf-validator) finds no error and no warning in scene.glb."""
    if not (shutil.which("node") and shutil.which("npm")):
        pytest.skip("node and npm are not installed")
    doc, out = lighting
    r = subprocess.run([sys.executable, "-m", "sunlit", "export", str(courtyard), "--out", str(tmp_path / "x"),
                        "--from", str(out), "--format", "gltf", "--cache", str(cache), "--quiet"], capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    install = subprocess.run(["npm", "install", "--silent", "gltf-validator"], cwd=tmp_path, capture_output=True,
                             text=True, timeout=300)
    if install.returncode != 0:
        pytest.skip(f"npm install gltf-validator failed: {install.stderr.strip()[:200]}")
    script = tmp_path / "v.mjs"
    script.write_text("import validator from 'gltf-validator'; import fs from 'fs';\n"
                      "const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])));\n"
                      "console.log(JSON.stringify([r.issues.numErrors, r.issues.numWarnings]));\n")
    v = subprocess.run(["node", str(script), str(tmp_path / "x" / "scene.glb")], cwd=tmp_path, capture_output=True,
                       text=True, timeout=60)
    assert v.returncode == 0, v.stderr
    assert json.loads(v.stdout) == [0, 0]


def _bpy_python(request) -> str:
    """A Python with bpy: ``$SUNLIT_BPY_PYTHON``, else a venv in pytest's cache with ``pip install bpy`` (Blender
    as a module pins its own numpy, so it gets a venv of its own; about 370 MB, once)."""
    import os

    given = os.environ.get("SUNLIT_BPY_PYTHON")
    if given:
        return given
    venv = request.config.cache.mkdir("bpy-venv")
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    if subprocess.run([str(python), "-c", "import bpy"], capture_output=True).returncode != 0:
        install = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "bpy"], capture_output=True,
                                 text=True, timeout=1800)
        if install.returncode != 0:
            pytest.skip(f"pip install bpy failed: {install.stderr.strip()[-300:]}")
    return str(python)


@pytest.mark.clients
def test_blender_renders_the_usd_as_sunlit_composites(lighting, courtyard, cache, tmp_path, request):
    """Blender (bpy, Cycles) imports scene.usda with its own USD importer and renders the statue under the
    exported sun and dome (its ``sky`` variant, the one for a stage rendered with its site): the sun it imports
    points where SPA's does, the shadow it catches on the site is sunlit's, and the composite over the object
    matches sunlit's, with no colour cast (tools/blender_check.py; 128 spp here, its noise included)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import blender_check

    _, out = lighting
    r = _export(str(courtyard), "--out", str(out), "--from", str(out), "--format", "usd", "--cache", str(cache),
                "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    summary, _, _ = blender_check.check(courtyard, out, _bpy_python(request), [0, 26], 128, tmp_path / "blender",
                                        dome="sky")
    print(json.dumps({k: v for k, v in summary.items() if k != "frames"}))
    assert summary["imported_sun"]["normalize"] is True
    assert summary["max_sun_angle_deg"] < 0.05
    assert summary["median_shadow_iou"] > 0.95
    psnr = summary["median_psnr_sunlit_vs_blender"]
    assert psnr["object"] > 30.0 and psnr["shadow"] > 40.0
    for f in summary["frames"]:                       # no colour cast: within 3 % per channel over the object
        assert all(0.97 < r < 1.03 for r in f["object_level_ratio"])


def _with_camera_keys(bundle: Path, text: str) -> None:
    toml = bundle / "scene.toml"
    toml.write_text(toml.read_text().replace("[camera]\n", "[camera]\n" + text + "\n", 1))


def test_photometric_units_from_exposure_ev_and_from_a_reference_agree(lighting, bundle_copy, cache, tmp_path):
    """``[camera] exposure_ev = 12`` gives lux = 1.2 * 2^12 per camera unit (ISO 12232 saturation); a
    ``reference_luminance`` box whose cd/m^2 are what EV 12 implies for its pixels gives the same factor by
    the other path (the box's decoded luminance), and both reach lighting.json, the USD and the glTF."""
    from sunlit.export import LUMA
    from sunlit.io.images import read_ldr_codes
    from sunlit.scene import load_scene

    doc, out = lighting
    assert doc["units"]["photometric"] is None and "camera units" in doc["units"]["note"]
    ev = 12.0
    _with_camera_keys(bundle_copy, f"exposure_ev = {ev}")
    r = _export(str(bundle_copy), "--out", str(tmp_path / "ev"), "--from", str(out), "--format", "json,usd,gltf",
                "--cache", str(cache), "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    by_ev = json.loads((tmp_path / "ev" / "lighting.json").read_text())
    factor = 1.2 * 2.0 ** ev
    assert by_ev["units"]["photometric"]["source"] == "exposure_ev"
    for f in by_ev["frames"]:
        if f["sun"] is None:
            continue
        assert f["lux_per_unit"] == pytest.approx(factor)
        assert f["sun"]["illuminance_lux"] == pytest.approx(LUMA @ np.array(f["sun"]["irradiance"]) * factor, rel=1e-5)
        assert f["sky"]["illuminance_lux"] == pytest.approx(LUMA @ np.array(f["sky"]["irradiance_up"]) * factor,
                                                            rel=1e-5)
    from pxr import Usd

    stage = Usd.Stage.Open(str(tmp_path / "ev" / "scene.usda"))
    assert stage.GetRootLayer().customLayerData["sunlit:lux_per_unit_at_0_stops"] == pytest.approx(factor)
    lux = stage.GetPrimAtPath("/World/Sun").GetAttribute("sunlit:illuminanceLux")
    first = next(f for f in by_ev["frames"] if f["sun"] is not None)
    assert lux.Get(first["frame"]) == pytest.approx(first["sun"]["illuminance_lux"], rel=1e-5)
    import pygltflib

    light = pygltflib.GLTF2().load(str(tmp_path / "ev" / "scene.glb")).extensions["KHR_lights_punctual"]["lights"][0]
    assert light["extras"]["sunlit"]["lux_per_unit"][0] == pytest.approx(factor)

    scene = load_scene(bundle_copy)
    box = (100, 180, 140, 220)                                    # ground in front of the camera, frame 3
    codes = read_ldr_codes(scene.frames.frames[3].file)[box[1]:box[3], box[0]:box[2]]
    cd = float(np.mean(scene.camera.tone_curve.decode(codes) @ LUMA)) * factor
    toml = bundle_copy / "scene.toml"
    toml.write_text(toml.read_text().replace(f"exposure_ev = {ev}",
                                             f"reference_luminance = {{ frame = 3, box = {list(box)}, cd_m2 = {cd!r} }}"))
    r = _export(str(bundle_copy), "--out", str(tmp_path / "ref"), "--from", str(out), "--format", "json",
                "--cache", str(cache), "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    by_ref = json.loads((tmp_path / "ref" / "lighting.json").read_text())
    assert by_ref["units"]["photometric"]["source"] == "reference_luminance"
    assert [f.get("lux_per_unit") for f in by_ref["frames"]] == pytest.approx([f.get("lux_per_unit") for f in by_ev["frames"]],
                                                                              rel=1e-6)


@pytest.mark.parametrize("keys, where", [
    ("exposure_ev = 12\nreference_luminance = { frame = 0, box = [0, 0, 4, 4], cd_m2 = 100.0 }",
     "camera.reference_luminance"),
    ('exposure_ev = "bright"', "camera.exposure_ev"),
    ("reference_luminance = { frame = 0, box = [0, 0, 400, 4], cd_m2 = 100.0 }", "camera.reference_luminance.box"),
    ("reference_luminance = { frame = 99, box = [0, 0, 4, 4], cd_m2 = 100.0 }", "camera.reference_luminance.frame"),
    ("reference_luminance = { frame = 0, box = [0, 0, 4, 4], cd_m2 = -1.0 }", "camera.reference_luminance.cd_m2"),
    ("reference_luminance = { frame = 0, box = [0, 0, 4, 4], nits = 1.0 }", "camera.reference_luminance"),
])
def test_bad_photometry_is_exit_2(bundle_copy, tmp_path, keys, where):
    _with_camera_keys(bundle_copy, keys)
    r = _export(str(bundle_copy), "--out", str(tmp_path / "x"), "--format", "json", "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and where in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_sky_dome_gives_pa_and_keeps_the_ground(courtyard, cache):
    """The ``sky`` dome variant: its upper hemisphere's irradiance at up is ``Pa`` (the sky distribution is
    per unit ``Pa``; bilinear between bins), and below the horizon it is the re-lit panorama unchanged."""
    from sunlit.conventions import equirect_directions, equirect_solid_angle
    from sunlit.export_usd import sky_panorama
    from sunlit.pipeline import Runner, frame_suns
    from sunlit.scene import load_scene

    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False, composite=False)
    sun = frame_suns(scene)[5]
    pa, pd = np.array([0.15, 0.2, 0.3]), np.array([1.2, 1.1, 1.0])
    relit = runner.relit_panorama(sun, pa, pd)
    sky = sky_panorama(runner.sun_state(sun).sky, pa, relit, scene.envmap.heading_deg)
    h = relit.shape[0]
    d = equirect_directions(h, scene.envmap.heading_deg).reshape(-1, 3)
    omega = np.repeat(equirect_solid_angle(h), 2 * h)
    up = d[:, 2] > 0
    e_up = (sky.reshape(-1, 3)[up] * (d[up, 2] * omega[up])[:, None]).sum(axis=0)
    np.testing.assert_allclose(e_up, pa, rtol=0.01)
    np.testing.assert_array_equal(sky.reshape(-1, 3)[~up], relit.reshape(-1, 3)[~up])
    e_relit = (relit.reshape(-1, 3)[up] * (d[up, 2] * omega[up])[:, None]).sum(axis=0)
    assert np.all(e_relit < e_up)                # the panorama's walls hide part of the sky


def test_one_pass_export_equals_the_export_of_a_runs_rows(lighting, courtyard, cache, tmp_path):
    """Without --from, each frame is exported as soon as it is estimated (one sun state per frame for every
    format); from the same rows afterwards the files are the same."""
    from sunlit.io.images import read_exr_channels

    doc, out = lighting
    r = _export(str(courtyard), "--out", str(tmp_path), "--from", str(out), "--format", "json,exr", "--cache",
                str(cache), "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    again = json.loads((tmp_path / "lighting.json").read_text())
    assert again["frames"] == doc["frames"] and again["probes"] == doc["probes"]
    for i in (3, 26):
        a, b = read_exr_channels(out / "layers" / f"{i:04d}.exr"), read_exr_channels(tmp_path / "layers" / f"{i:04d}.exr")
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_filament_conversion_note_gives_filaments_shader_irradiance():
    """The conversion written into lighting.json for Filament: iblSH = FILAMENT_FACTORS * sh9, put through
    Filament's Irradiance_SphericalHarmonics polynomial (as its shader source writes it, returning E/pi),
    gives sunlit's irradiance over pi at any normal; ARCore's factors (their signs on 1, 3, 5, 7) applied to
    the Condon-Shortley coefficients give the same."""
    from sunlit.export import CONDON_SHORTLEY, CONVENTIONS, FILAMENT_FACTORS

    rng = np.random.default_rng(3)
    sh9 = rng.normal(size=(9, 3))
    ibl = np.array(FILAMENT_FACTORS)[:, None] * sh9
    n = to_y_up(sphere_directions(50))
    x, y, z = n[:, 0:1], n[:, 1:2], n[:, 2:3]
    filament = (ibl[0] + ibl[1] * y + ibl[2] * z + ibl[3] * x + ibl[4] * (y * x) + ibl[5] * (y * z)
                + ibl[6] * (3 * z * z - 1) + ibl[7] * (z * x) + ibl[8] * (x * x - y * y))
    np.testing.assert_allclose(filament, irradiance_sh9(sh9, n) / np.pi, atol=2e-6 * np.abs(sh9).max())
    arcore_factors = np.array(FILAMENT_FACTORS) * np.array(CONDON_SHORTLEY)   # Google's published table
    np.testing.assert_allclose(arcore_factors, [0.282095, -0.325735, 0.325735, -0.325735, 0.273137, -0.273137,
                                                0.078848, -0.273137, 0.136569])
    np.testing.assert_allclose(arcore_factors[:, None] * (np.array(CONDON_SHORTLEY)[:, None] * sh9), ibl)
    assert "0.325735" in CONVENTIONS["arcore_filament"]


def test_one_pass_export_keeps_the_estimates_through_an_unreadable_frame(bundle_copy, cache, tmp_path):
    """An unreadable frame: the one-pass export does no sun work for it (that would move the sun tracker the
    estimator reads), so its estimates equal `sunlit estimate`'s, and the frame has no light in the file."""
    (bundle_copy / "frames" / "0005.png").write_bytes(b"not a png")
    for cmd, out in (("estimate", tmp_path / "est"), ("export", tmp_path / "exp")):
        r = subprocess.run([sys.executable, "-m", "sunlit", cmd, str(bundle_copy), "--out", str(out), "--cache",
                            str(cache), "--quiet"] + (["--format", "json,usd"] if cmd == "export" else []),
                           capture_output=True, text=True, timeout=900, cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    assert (tmp_path / "est" / "estimates.csv").read_text() == (tmp_path / "exp" / "estimates.csv").read_text()
    frames = json.loads((tmp_path / "exp" / "lighting.json").read_text())["frames"]
    assert frames[5]["status"] == "unreadable" and frames[5]["sun"] is None and frames[6]["sun"] is not None


def test_from_a_run_of_another_scene_is_exit_2(lighting, bundle_copy, tmp_path):
    """--from rows that are not this scene's frames (a different frame count or times) or a damaged
    estimates.jsonl: exit 2 naming the file, before any work."""
    _, out = lighting
    run = tmp_path / "run"
    shutil.copytree(out, run, ignore=shutil.ignore_patterns("layers", "dome"))
    toml = bundle_copy / "scene.toml"
    toml.write_text(toml.read_text().replace('timestamps = "frames.csv"', 'timestamps = "frames.csv"\ncount = 20'))
    r = _export(str(bundle_copy), "--out", str(tmp_path / "x"), "--from", str(run), "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "estimates.jsonl" in r.stderr and "--from" in r.stderr and "20 frames" in r.stderr
    toml.write_text(toml.read_text().replace("count = 20\n", ""))
    lines = (run / "estimates.jsonl").read_text().splitlines()
    (run / "estimates.jsonl").write_text("\n".join(lines[:3] + ["{broken"] + lines[4:]) + "\n")
    r = _export(str(bundle_copy), "--out", str(tmp_path / "y"), "--from", str(run), "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "line 4" in r.stderr and "Traceback" not in r.stderr, r.stderr
