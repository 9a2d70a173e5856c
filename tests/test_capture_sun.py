"""The sun's irradiance at capture (sunlit.capture_sun): footprints, the two measurements, never silent.

The accuracy tests at the end render panoramas with Mitsuba 3 (tools/render_capture.py): the courtyard
taken at eye height in the open, where every shadow edge lies on the ground metres away.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.capture_sun import (SunNotMeasured, _summary, footprint_sun_fraction, measure_sun_irradiance, pair_measurement,
                                pure_classes, region_measurement)
from sunlit.conventions import equirect_directions
from sunlit.geometry import RayCaster, cast_view, sun_visibility

REPO = Path(__file__).resolve().parents[1]
SUN = np.array([3.0, 2.8, 2.5])


def _ground_and_wall():
    """A 200 m ground square and a wall 10 m long, 4 m high, 6 m north of the origin (facing south)."""
    v = np.array([[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0],
                  [-5, 6, 0], [5, 6, 0], [5, 6, 4], [-5, 6, 4]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return v, f


def _synthetic_capture(rng, sun_dir, height=256, noise=0.01):
    """Radiance of a textured ground in front of the wall, lit by a known sun and a known sky irradiance."""
    caster = RayCaster(*_ground_and_wall())
    origin = np.array([0.0, 0.0, 1.6])
    dirs = equirect_directions(height)
    pos, nrm, depth = cast_view(caster, origin, dirs)
    surface = np.isfinite(depth)
    s = np.full(surface.shape, np.nan, np.float32)
    s[surface] = sun_visibility(caster, pos[surface], nrm[surface], sun_dir)
    frac, one = footprint_sun_fraction(caster, origin, 0.0, s, nrm, sun_dir)
    # albedo constant over 1 m stones, +-20 %, and a sky irradiance lower near the wall
    stone = np.floor(np.nan_to_num(pos[..., :2])).astype(np.int64)
    tone = 0.8 + 0.4 * ((np.sin(stone[..., 0] * 12.9898 + stone[..., 1] * 78.233) * 43758.5453) % 1.0)
    albedo = np.array([0.35, 0.32, 0.28]) * tone[..., None]
    dist_wall = np.abs(6.0 - np.nan_to_num(pos[..., 1]))
    e_sky = np.array([1.1, 1.2, 1.4]) * (0.7 + 0.3 * np.clip(dist_wall / 6.0, 0, 1))[..., None]
    ndl = np.clip(np.nan_to_num(nrm) @ sun_dir, 0, None)
    radiance = albedo / np.pi * (e_sky + (np.nan_to_num(frac) * ndl)[..., None] * SUN)
    radiance *= 1.0 + noise * rng.standard_normal(radiance.shape)
    radiance[~surface] = 0.5
    view_cos = -np.einsum("ijk,ijk->ij", nrm, dirs)
    return dict(radiance=radiance, fraction=frac, one_surface=one, surface=surface, ndl=ndl, e_sky=e_sky,
                pos=pos, nrm=nrm, depth=depth, view_cos=view_cos, centre=s)


@pytest.fixture(scope="module")
def capture():
    sun_dir = np.array([0.3, 0.55, 0.6])
    sun_dir /= np.linalg.norm(sun_dir)       # the sun behind the wall: its shadow lies on the ground before it
    return _synthetic_capture(np.random.default_rng(3), sun_dir)


def test_footprint_fraction_is_the_centre_away_from_edges_and_partial_across_them(capture):
    c = capture
    frac, centre, surface = c["fraction"], c["centre"], c["surface"]
    assert frac.dtype == np.float32 and frac.shape == centre.shape
    assert np.all(np.isnan(frac[~surface])) and np.all((frac[surface] >= 0) & (frac[surface] <= 1))
    mixed = surface & (frac > 0) & (frac < 1)
    assert mixed.sum() > 20                        # the shadow's outline crosses pixels
    same = surface & ~mixed
    agree = np.mean(np.round(frac[same]) == centre[same])
    assert agree > 0.99
    # a mixed pixel lies on the shadow's outline: a neighbour of the other class at its centre
    lit = np.nan_to_num(centre) >= 0.5
    r, col = np.nonzero(mixed)
    near = np.zeros(len(r), bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            rr = np.clip(r + dr, 0, lit.shape[0] - 1)
            near |= lit[rr, (col + dc) % lit.shape[1]] != lit[r, col]
    assert near.mean() > 0.9


def test_both_measurements_recover_a_synthetic_sun(capture):
    c = capture
    lit, shadow = pure_classes(c["fraction"], c["one_surface"], c["surface"] & (c["ndl"] > 0.3))
    assert lit.any() and shadow.any()
    regions, r_lit, r_sh = region_measurement(c["radiance"], lit, shadow, c["ndl"], c["e_sky"], c["pos"], c["nrm"],
                                              c["depth"])
    pairs, p_lit, p_sh = pair_measurement(c["radiance"], c["fraction"], lit, shadow, c["ndl"], c["e_sky"], c["pos"],
                                          c["nrm"], c["depth"], c["view_cos"])
    for name, m, used in (("regions", regions, r_lit | r_sh), ("pairs", pairs, p_lit | p_sh)):
        rel = np.abs(np.asarray(m["value"]) / SUN - 1)
        print(f"{name}: {np.round(m['value'], 4).tolist()} from {m[name]}, relative error {np.round(rel, 4).tolist()}")
        assert np.all(rel < 0.03), name  # noqa
        assert used.any() and not (used & ~(lit | shadow)).any()
    best = measure_sun_irradiance(c["radiance"], c["fraction"], lit, shadow, c["ndl"], c["e_sky"], c["pos"],
                                  c["nrm"], c["depth"], c["view_cos"])
    assert best.method in ("regions", "pairs")
    assert best.record()["sun_irradiance_method"] == best.method
    assert set(best.methods) == {"regions", "pairs"}


def test_nothing_to_measure_is_an_error_not_a_zero(capture):
    c = capture
    lit, _ = pure_classes(c["fraction"], c["one_surface"], c["surface"] & (c["ndl"] > 0.3))
    none = np.zeros_like(lit)
    with pytest.raises(SunNotMeasured, match="0 shadow-edge pairs"):
        measure_sun_irradiance(c["radiance"], c["fraction"], lit, none, c["ndl"], c["e_sky"], c["pos"], c["nrm"],
                               c["depth"], c["view_cos"])


def test_a_capture_without_a_step_measures_a_zero(capture):
    """Overcast: the model casts shadows, the capture shows no step there: the sun is measured as (about) 0."""
    c = capture
    lit, shadow = pure_classes(c["fraction"], c["one_surface"], c["surface"] & (c["ndl"] > 0.3))
    albedo_only = c["radiance"] / (c["e_sky"] + (np.nan_to_num(c["fraction"]) * c["ndl"])[..., None] * SUN)
    flat = albedo_only * c["e_sky"]               # the same surfaces under the sky alone
    m = measure_sun_irradiance(flat, c["fraction"], lit, shadow, c["ndl"], c["e_sky"], c["pos"], c["nrm"], c["depth"],
                               c["view_cos"])
    assert np.all(m.irradiance < 0.03 * SUN)


# ---------------------------------------------------------------- against the path tracer


def _render_capture(tmp_path_factory, name, *args):
    pytest.importorskip("mitsuba", reason="the capture renders need the 'fixtures' extra (Mitsuba 3)")
    out = tmp_path_factory.mktemp(name) / "bundle"
    subprocess.run([sys.executable, str(REPO / "tools" / "render_capture.py"), str(REPO / "examples" / "courtyard"),
                    str(out), *args], check=True, capture_output=True, timeout=600)
    return out


def _prepare(bundle):
    return subprocess.run([sys.executable, "-m", "sunlit", "prepare", str(bundle), "--quiet", "--no-report"],
                          capture_output=True, text=True, timeout=600)


def _measured(bundle):
    """``sunlit prepare`` on the bundle: its prepare.json and the relative error of its sun against the truth."""
    result = _prepare(bundle)
    assert result.returncode == 0, result.stderr
    record = json.loads((bundle / ".sunlit" / "prepare.json").read_text())
    truth = np.array(json.loads((bundle / "truth.json").read_text())["envmap_sun_irradiance"])
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(np.asarray(record["sun_irradiance"]) / truth - 1)
    return record, truth, rel


def test_a_few_discordant_regions_have_the_standard_error_their_spread_gives():
    """The plaza's four regions (values +-12 % apart, one heavy): a normal sample's error from the
    MAD said 2.4 % and the region median (+7 % off the truth) was taken over 254 shadow-edge pairs."""
    values = np.array([[2.775, 2.81, 2.632], [2.569, 2.435, 2.161], [3.181, 3.069, 2.805], [3.259, 3.115, 2.897]])
    weights = np.array([3.3, 4.5, 7.5, 3.6])
    few = _summary(values, weights, "regions")
    assert few["relative_std_error"] > 0.05
    rng = np.random.default_rng(1)                  # many parts agreeing to 3 %: a small error
    many = _summary(3.0 * (1 + 0.03 * rng.standard_normal((400, 3))), np.ones(400), "pairs")
    assert many["relative_std_error"] < 0.005
    # parts in a few clusters (pairs on the same stones) count as those clusters
    clustered = _summary(np.repeat(values, 100, axis=0), np.ones(400), "pairs", clusters=np.repeat(np.arange(4), 100))
    assert clustered["relative_std_error"] > 0.05


def test_the_plaza_panorama_measures_its_sun_within_4_percent(tmp_path):
    """A site the measurements were not developed on (examples/plaza: few regions, 254 pairs)."""
    bundle = tmp_path / "plaza"
    shutil.copytree(REPO / "examples" / "plaza", bundle, ignore=shutil.ignore_patterns(".sunlit", "truth"))
    shutil.copy(REPO / "examples" / "plaza" / "truth.json", bundle / "truth.json")
    record, truth, rel = _measured(bundle)
    print(f"plaza: {np.round(record['sun_irradiance'], 4).tolist()} by {record['sun_irradiance_method']}, "
          f"truth {truth.tolist()}, relative error {np.round(rel, 4).tolist()}")
    assert np.all(rel <= 0.04)


@pytest.mark.slow
def test_eye_height_capture_in_the_open_measures_the_sun_within_5_percent(tmp_path_factory):
    """Every shadow edge on the ground 6-15 m away, seen at grazing angles (the old gates found 0 pairs)."""
    bundle = _render_capture(tmp_path_factory, "open", "--position=14,-8,1.6", "--pano-height", "256")
    record, truth, rel = _measured(bundle)
    print(f"open square, eye height: {np.round(record['sun_irradiance'], 4).tolist()} by "
          f"{record['sun_irradiance_method']}, truth {truth.tolist()}, relative error {np.round(rel, 4).tolist()}; "
          f"{json.dumps(record['info']['sun_measurement']['sun_irradiance_methods'])}")
    assert record["sun_irradiance_method"] in ("regions", "pairs")
    assert np.all(rel <= 0.05)


@pytest.mark.slow
def test_capture_with_no_shadow_edge_in_view_is_exit_2(tmp_path_factory):
    """From the south the shadows fall behind the buildings: nothing measures the sun."""
    bundle = _render_capture(tmp_path_factory, "hidden", "--position=0,-14,1.6", "--pano-height", "256",
                             "--pano-spp", "128")
    result = _prepare(bundle)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "envmap.sun_irradiance" in lines[0] and "[envmap] sun_irradiance" in lines[0]
    assert "Traceback" not in result.stderr
    assert not (bundle / ".sunlit" / "prepare.json").exists()


@pytest.mark.slow
def test_overcast_capture_is_a_measured_zero(tmp_path_factory):
    bundle = _render_capture(tmp_path_factory, "overcast", "--position=14,-8,1.6", "--pano-height", "256",
                             "--sun-scale", "0", "--pano-spp", "256")
    record, _, _ = _measured(bundle)
    print(f"overcast capture: {np.round(record['sun_irradiance'], 4).tolist()} by {record['sun_irradiance_method']}")
    assert record["sun_irradiance_method"] in ("regions", "pairs")
    assert np.all(np.asarray(record["sun_irradiance"]) < 0.05 * 3.0)


@pytest.mark.slow
def test_an_unclipped_sun_disc_is_measured_directly(tmp_path_factory):
    """An HDR capture through a filter shows the sun's disc (0.27 deg, under a pixel): its radiance above the
    sky, integrated, is the sun's irradiance; the method says so."""
    bundle = _render_capture(tmp_path_factory, "disc", "--position=14,-8,1.6", "--pano-height", "256",
                             "--visible-sun", "--pano-spp", "2048")
    record, _, rel = _measured(bundle)
    print(f"visible sun: {np.round(record['sun_irradiance'], 4).tolist()} by {record['sun_irradiance_method']}, "
          f"relative error {np.round(rel, 4).tolist()}")
    assert record["sun_irradiance_method"] == "sun-disc"
    assert np.all(rel <= 0.05)


def test_a_clipped_sun_is_no_disc_measurement(capture):
    from sunlit.capture_sun import disc_measurement
    from sunlit.conventions import equirect_directions

    h = 128
    dirs = equirect_directions(h)
    sun = np.array([0.3, 0.55, 0.6]) / np.linalg.norm([0.3, 0.55, 0.6])
    sky = np.ones((h, 2 * h), bool)
    radiance = np.full((h, 2 * h, 3), 0.2, np.float32)
    radiance[dirs @ sun > np.cos(np.radians(3.0))] = 6.0          # a clipped blob of 3 deg
    summary, used = disc_measurement(radiance, sky, 0.0, sun)
    assert "clipped" in summary["reason"] and not used.any()
    radiance[:] = 0.2
    radiance[np.unravel_index(np.argmax(dirs @ sun), (h, 2 * h))] = 2000.0   # a sun under one pixel
    summary, used = disc_measurement(radiance, sky, 0.0, sun)
    omega = 2 * np.pi / (2 * h) * (np.cos(np.pi * np.arange(h) / h) - np.cos(np.pi * (np.arange(h) + 1) / h))
    r = np.unravel_index(np.argmax(dirs @ sun), (h, 2 * h))[0]
    np.testing.assert_allclose(summary["value"], (2000.0 - 0.2) * omega[r], rtol=1e-6)
    assert used.sum() == summary["pixels"]
