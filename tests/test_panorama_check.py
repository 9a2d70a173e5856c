"""The panorama checked against the model (sunlit.prepare.panorama_check): every wrong reading of the image
is named before anything is derived from it.

Fixtures: the courtyard, and the plaza (``tools/render_fixture.py --layout plaza --texture-seed 11 --seed 3``:
another site, textures and sampler draw, which the checks were not developed on). Each wrong panorama is the
fixture's Mitsuba panorama as a broken export or a mistaken user would leave it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.geometry import RayCaster
from sunlit.io.images import read_hdr, write_exr
from sunlit.prepare.panorama_check import check_panorama, image_steps, model_skyline, skyline_fit
from sunlit.scene import load_scene
from sunlit.validate import InputError

REPO = Path(__file__).resolve().parents[1]
SITES = [REPO / "examples" / "courtyard", REPO / "examples" / "plaza"]


def _reshaped(radiance):
    """Transposed and re-shaped by a broken export: two half-size copies side by side, turned 90 deg."""
    h = radiance.shape[0]
    turned = np.transpose(radiance[::2, ::2], (1, 0, 2))
    return np.ascontiguousarray(np.repeat(np.concatenate([turned, turned], axis=1), 2, axis=1)[:, :2 * h])


WRONG = {
    "mirrored": (lambda r: r[:, ::-1], "envmap.image", "mirrored left-right"),
    "upside down": (lambda r: r[::-1], "envmap.image", "upside down"),
    "reshaped": (_reshaped, "envmap.image", "does not match the model at any heading"),
    "turned 90 deg, heading unset": (lambda r: np.roll(r, r.shape[0] // 2, axis=1), "envmap.heading_deg",
                                     "unset (0, north)"),
}


@pytest.fixture(scope="module", params=SITES, ids=lambda p: p.name)
def site(request):
    scene = load_scene(request.param)
    return scene, RayCaster(scene.mesh.vertices, scene.mesh.faces)


def test_the_right_panorama_passes_and_its_skyline_fits_its_heading(site):
    scene, caster = site
    record = check_panorama(scene, caster)
    print(f"{scene.file.parent.name}: {record}")
    assert record["skyline_score"] > 0.8 and record["skyline_lead"] > 0.3
    assert abs(record["skyline_heading_deg"] - scene.envmap.heading_deg) <= 1.0
    for name in ("mirrored", "upside", "turned"):
        assert record[f"skyline_score_{name}"] < record["skyline_score"] - 0.1


@pytest.mark.parametrize("wrong", sorted(WRONG))
def test_a_wrong_panorama_is_an_input_error_naming_the_key(site, wrong):
    scene, caster = site
    make, key, said = WRONG[wrong]
    original = scene.envmap.radiance
    scene.envmap.radiance = np.ascontiguousarray(make(original))
    try:
        with pytest.raises(InputError) as err:
            check_panorama(scene, caster)
    finally:
        scene.envmap.radiance = original
    print(f"{scene.file.parent.name}, {wrong}: {err.value}")
    assert err.value.key == key and said in str(err.value)


def test_a_capture_point_a_metre_off_is_named(site):
    scene, caster = site
    true = scene.envmap.position.copy()
    scene.envmap.position = true + np.array([1.0, 0.0, 0.0])
    try:
        with pytest.raises(InputError) as err:
            check_panorama(scene, caster)
    finally:
        scene.envmap.position = true
    print(err.value)
    assert err.value.key == "envmap.position"
    assert str(np.round(true, 2).tolist()) in str(err.value)     # where it does fit


def test_skyline_score_of_an_image_of_its_own_skyline_is_one_at_its_heading():
    """Property: an image that is exactly the mask (sky 1, site 0.01) puts its largest steps on the skyline."""
    scene = load_scene(SITES[0])
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    sky = model_skyline(caster, scene.envmap.position, 64)
    image = np.repeat(np.where(sky, 1.0, 0.01)[..., None], 3, axis=-1).astype(np.float32)
    rolled = np.roll(image, -16, axis=1)                # the image seen at heading 16 columns = 45 deg
    fit = skyline_fit(image_steps(rolled), sky)
    assert fit.best_deg == pytest.approx(45.0)
    assert fit.best > 0.99 and fit.lead > 0.3


def test_cli_prepare_of_a_mirrored_panorama_exits_2_naming_the_image(bundle_copy):
    exr = bundle_copy / "envmap.exr"
    write_exr(exr, np.ascontiguousarray(read_hdr(exr)[:, ::-1]))
    result = subprocess.run([sys.executable, "-m", "sunlit", "prepare", str(bundle_copy), "--quiet", "--no-report"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "envmap.image" in lines[0] and "mirrored" in lines[0]
    assert "Traceback" not in result.stderr
    assert not (bundle_copy / ".sunlit" / "prepare.json").exists()
