"""Glossy objects (issue #17, item 4): the courtyard's statue in a rough metal and a rough plastic,
composited by sunlit and rendered by Mitsuba 3 (``tools/render_glossy.py``: ``roughconductor`` and
``principled`` at glTF roughness 0.2 and 0.5, 1024 samples per pixel, six frames of the time-lapse with
their plain frames rendered again at the same samples and seeds)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sunlit.evaluate import run_eval
from sunlit.object_light import ggx_lobe, material, smith_g1, sun_highlight
from sunlit.scene import load_scene
from sunlit.validate import InputError


def glossy_bundle(courtyard: Path, out: Path, name: str) -> Path:
    """A copy of the courtyard whose statue has material ``name`` of ``truth/glossy/glossy.json``, whose
    frames are that file's plain frames and whose truth composites are Mitsuba's glossy ones."""
    record = json.loads((courtyard / "truth" / "glossy" / "glossy.json").read_text())
    mat = record["materials"][name]
    def skip(folder, names):            # the cache, the courtyard's own frames and diffuse truth composites
        here = Path(folder).resolve()
        return [n for n in names if n == ".sunlit" or (here == courtyard.resolve() and n == "frames")
                or (here == (courtyard / "truth").resolve() and n == "composite")]

    shutil.copytree(courtyard, out, ignore=skip)
    toml = (out / "scene.toml").read_text()
    keys = "".join(f"\n{k} = {v}" for k, v in mat["object"].items())
    assert "albedo = [0.72, 0.7, 0.66]" in toml
    (out / "scene.toml").write_text(toml.replace("albedo = [0.72, 0.7, 0.66]", "albedo = [0.72, 0.7, 0.66]" + keys)
                                    .replace('images = "frames/*.png"', 'images = "truth/glossy/frames/*.png"'))
    truth = json.loads((courtyard / "truth.json").read_text())
    frames = [truth["frames"][i] for i in record["frames"]]
    for f, rel in zip(frames, record["plain_frames"]):
        f["file"] = rel
    (out / "frames.csv").write_text("file,time\n" + "".join(f"{f['file']},{f['time']}\n" for f in frames))
    truth.update(frames=frames, composites=mat["composites"])
    (out / "truth.json").write_text(json.dumps(truth))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["metal_r0.2", "plastic_r0.5"])
def test_glossy_statue_against_mitsuba(name, courtyard, cache, tmp_path):
    bundle = glossy_bundle(courtyard, tmp_path / "bundle", name)
    result = run_eval(load_scene(bundle), tmp_path / "out", cache_dir=cache, progress=False)
    comp = result["composite"]
    med, split = comp["median"], comp["error_split"]
    print(f"{name}: changed region {med['sunlit']['psnr_region']:.2f} dB (nothing: {med['baseline']['psnr_region']:.2f}"
          f" dB), worst {med['min_psnr_region']:.2f} dB; " + "; ".join(
              f"{k} {v['share']:.0%} RMS {v['rms_levels']:.2f}" for k, v in split.items()))
    assert comp["frames"] == 6
    assert med["sunlit"]["psnr_region"] >= 32.0 and med["min_psnr_region"] >= 30.0
    assert med["sunlit"]["psnr_region"] >= med["baseline"]["psnr_region"] + 8.0


def test_glossy_keys_are_checked(bundle_copy):
    toml = (bundle_copy / "scene.toml").read_text()
    for bad, key in (("roughness = 2.0", "roughness"), ("roughness = 0.0", "roughness"),
                     ("metallic = 0.5", "metallic"), ("roughness = 0.3\nmetallic = -1", "metallic")):
        (bundle_copy / "scene.toml").write_text(toml.replace("scale = 1.0", "scale = 1.0\n" + bad, 1))
        with pytest.raises(InputError, match=rf"objects\[0\]\.{key}"):
            load_scene(bundle_copy)


def _directional_albedo(alpha: float, theta: float) -> float:
    """GGX's single-scattering directional albedo with F = 1, integral of D G2 / (4 n.v) over the
    hemisphere of l, by brute-force quadrature (no sampling)."""
    v = np.array([np.sin(theta), 0.0, np.cos(theta)])
    t = np.linspace(0.0, np.pi / 2, 801)[1:]
    p = np.linspace(0.0, 2.0 * np.pi, 801)[:-1]
    tt, pp = np.meshgrid(t, p, indexing="ij")
    lv = np.stack([np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], -1).reshape(-1, 3)
    dw = (np.sin(tt) * (t[1] - t[0]) * (p[1] - p[0])).ravel()
    h = lv + v
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    d = alpha ** 2 / (np.pi * (h[:, 2] ** 2 * (alpha ** 2 - 1.0) + 1.0) ** 2)
    g2 = smith_g1(np.full(len(lv), v[2]), alpha) * smith_g1(lv[:, 2], alpha)
    return float((d * g2 / (4.0 * v[2]) * dw).sum())


@pytest.mark.parametrize("roughness", [0.2, 0.5, 0.9])
@pytest.mark.parametrize("theta", [0.0, 0.8])
def test_ggx_lobe_weights_integrate_the_brdf(roughness, theta):
    """The sampled lobe's weights (F0 = 1, so F = 1) sum to GGX's directional albedo, against quadrature
    (0.998 at roughness 0.2, 0.42 at 0.9 seen head-on: single scattering's energy loss)."""
    alpha = roughness ** 2
    n = np.tile([[0.0, 0.0, 1.0]], (4000, 1))
    v = np.tile([[np.sin(theta), 0.0, np.cos(theta)]], (4000, 1))
    dirs, owner, wa, wb = ggx_lobe(n, v, np.full(4000, alpha), 16, np.random.default_rng(3))
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0) and np.all(owner == np.repeat(np.arange(4000), 16))
    assert (wa + wb).sum() / 4000 == pytest.approx(_directional_albedo(alpha, theta), rel=0.01)


def test_a_smooth_lobe_points_at_the_mirror_direction():
    n = np.tile([[0.0, 0.0, 1.0]], (500, 1))
    v = np.tile([[np.sin(0.6), 0.0, np.cos(0.6)]], (500, 1))
    dirs, *_ = ggx_lobe(n, v, np.full(500, 0.05 ** 2), 4, np.random.default_rng(1))
    mirror = np.array([-np.sin(0.6), 0.0, np.cos(0.6)])
    assert np.degrees(np.arccos(np.clip(dirs @ mirror, -1, 1))).mean() < 2.0


def test_sun_highlight_peaks_at_the_mirror_direction_and_follows_f0():
    n = np.array([[0.0, 0.0, 1.0]])
    v = np.array([[np.sin(0.5), 0.0, np.cos(0.5)]])
    sun_mirror = np.array([-np.sin(0.5), 0.0, np.cos(0.5)])
    sun_off = np.array([-np.sin(0.9), 0.0, np.cos(0.9)])
    f0 = np.array([[0.04, 0.04, 0.04]])
    at = sun_highlight(n, v, np.array([0.04]), f0, sun_mirror)
    off = sun_highlight(n, v, np.array([0.04]), f0, sun_off)
    assert at[0, 0] > 50 * off[0, 0] > 0
    # D at the peak is 1 / (pi alpha^2): the value is F0 G2 / (4 n.v pi alpha^2)
    g2 = smith_g1(np.array([np.cos(0.5)]), 0.04) * smith_g1(np.array([np.cos(0.5)]), 0.04)
    vdh = np.cos(0.5)
    f = 0.04 + 0.96 * (1 - vdh) ** 5
    assert at[0, 0] == pytest.approx(f * g2[0] / (4 * np.cos(0.5) * np.pi * 0.04 ** 2), rel=1e-6)
    metal = sun_highlight(n, v, np.array([0.04]), np.array([[0.9, 0.5, 0.2]]), sun_mirror)
    assert metal[0, 0] > metal[0, 1] > metal[0, 2]
    below = sun_highlight(n, v, np.array([0.04]), f0, np.array([0.0, 0.0, -1.0]))
    assert below[0, 0] == 0


def test_material_is_gltf_metallic_roughness():
    albedo = np.array([[0.8, 0.6, 0.4]] * 3)
    diffuse, f0, alpha = material(albedo, np.array([np.nan, 0.5, 0.5]), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(diffuse, [[0.8, 0.6, 0.4], [0.8, 0.6, 0.4], [0, 0, 0]])
    np.testing.assert_allclose(f0, [[0, 0, 0], [0.04] * 3, [0.8, 0.6, 0.4]])
    assert np.isnan(alpha[0]) and alpha[1] == pytest.approx(0.25)
