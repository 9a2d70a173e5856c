"""Online estimation on the Mitsuba time-lapse (examples/courtyard): accuracy against the path
tracer's truth, the flight envelope, outputs, resume. Ground truth: truth.json (Mitsuba 3)."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sunlit.evaluate import light_metrics, run_eval, summary_lines
from sunlit.estimate import SPEC_COLUMNS
from sunlit.pipeline import SunTracker, frame_suns, make_estimator, make_light, run_estimate
from sunlit.prepare import prepare
from sunlit.scene import load_scene
from sunlit.solar import sun_direction

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def truth(courtyard):
    return json.loads((courtyard / "truth.json").read_text())["frames"]


def _run(courtyard, cache, out, **kw):
    return run_estimate(load_scene(courtyard), out, cache_dir=cache, progress=False, **kw)


@pytest.fixture(scope="module")
def recovered(courtyard, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("gi")
    return out, _run(courtyard, cache, out)


def _report(name, m):
    e, sub = m["median_rel_error"], m["subsets"]
    print(f"{name}: median Pa {e['ambient']:.4f}, Pd {e['direct']:.4f}, Pd/Pa {e['ratio']:.4f}; "
          f"cloud frames median Pd/Pa {sub['cloud']['median_rel_error']['ratio']:.4f} "
          f"(max {sub['cloud']['max_rel_error']['ratio']:.4f}); car frames max Pd/Pa "
          f"{sub['moving_object']['max_rel_error']['ratio']:.4f}")


def test_gi_model_with_recovered_albedo(recovered, truth):
    _, rows = recovered
    m = light_metrics(rows, truth)
    _report("gi, recovered albedo", m)
    e = m["median_rel_error"]
    assert e["ratio"] <= 0.05 and e["ambient"] <= 0.10 and e["direct"] <= 0.10
    assert m["subsets"]["moving_object"]["max_rel_error"]["ratio"] <= 0.10
    assert len(m["subsets"]["cloud"]["frames"]) == 7 and len(m["subsets"]["moving_object"]["frames"]) == 8
    assert all(r["status"] == "ok" for r in rows)


def test_gi_model_with_true_albedo(courtyard, cache, truth, tmp_path):
    rows = _run(courtyard, cache, tmp_path, albedo_path="truth/camera_albedo.exr")
    m = light_metrics(rows, truth)
    _report("gi, true albedo", m)
    e = m["median_rel_error"]
    assert e["ratio"] <= 0.05 and e["ambient"] <= 0.05 and e["direct"] <= 0.05
    assert m["subsets"]["moving_object"]["max_rel_error"]["ratio"] <= 0.10


def test_thesis_model_books_bounce_light_as_sky(courtyard, cache, truth, tmp_path, recovered):
    rows = _run(courtyard, cache, tmp_path, albedo_path="truth/camera_albedo.exr",
                options=load_scene(courtyard).estimation.__class__(model="thesis"))
    m = light_metrics(rows, truth)
    _report("thesis model, true albedo", m)
    gi = light_metrics(recovered[1], truth)
    # the thesis model has no bounce light: fitted to path-traced frames with the true albedo its Pa
    # swings between several times too high (early frames, whole images of sunny-ground bounce
    # booked as sky) and too low (when the region pass has left out the walls it explains worst);
    # its errors stay many times the GI model's
    assert m["median_rel_error"]["ambient"] > 5 * gi["median_rel_error"]["ambient"]
    assert m["median_rel_error"]["ratio"] > 5 * gi["median_rel_error"]["ratio"]


def test_reconstruction_in_8_bit_levels(recovered):
    _, rows = recovered
    means = np.array([r["recon_mean_levels"] for r in rows])
    stds = np.array([r["recon_std_levels"] for r in rows])
    print(f"reconstruction: mean {means.min():+.2f} .. {means.max():+.2f}, std {stds.min():.2f} .. {stds.max():.2f} levels")
    assert np.all(np.abs(means) < 2.0)
    assert np.all(stds < 10.0)


def test_outputs(recovered):
    out, rows = recovered
    with open(out / "estimates.csv") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        body = list(reader)
    assert header[: len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert len(body) == 36 and body[0][0] == "0" and body[0][1].endswith("+02:00")
    lines = (out / "estimates.jsonl").read_text().splitlines()
    assert len(lines) == 36 and json.loads(lines[5])["frame"] == 5
    assert (out / "estimates.png").stat().st_size > 10_000


def _estimator(courtyard, cache, **kw):
    """The scene, its prepared cache, an estimator and the sun tracker of its light model."""
    from sunlit.geometry import RayCaster

    scene = load_scene(courtyard)
    prep, _ = prepare(scene, cache_dir=cache, progress=False)
    light = make_light(scene, prep, RayCaster(scene.mesh.vertices, scene.mesh.faces), scene.estimation.model)
    sun = SunTracker(light, scene.estimation.sun_tolerance_deg, nodes=False)
    return scene, prep, make_estimator(scene, prep, light, **kw), sun


def test_all_in_shadow_is_no_lit_samples_and_carries_the_ratio(courtyard, cache, truth):
    from sunlit.io.images import read_ldr_codes

    scene, prep, est, sun = _estimator(courtyard, cache)
    frames = scene.frames.frames
    suns = sun_direction([f.time for f in frames[:3]], scene.site.latitude, scene.site.longitude,
                         scene.site.elevation_m)
    est.process(read_ldr_codes(frames[0].file), sun.at(suns[0]))
    ratio = est.state.ratio.copy()
    # frame 1 seen through a view that holds only shadowed surfaces
    state = sun.at(suns[1], force=True)
    pool = est.samples
    pool.update_sun(state.camera, est.opts.penumbra_px)
    shadowed = ~pool.lit
    pool.pool, pool.pixel_index = pool.pool[shadowed], pool.pixel_index[shadowed]
    for name in ("albedo", "pixel_albedo"):
        setattr(pool, name, getattr(pool, name)[shadowed])
    est.regions.of_pool = est.regions.of_pool[shadowed]
    est.sun = None                        # the pool's sun-dependent part made again for the new pool
    rec = est.process(read_ldr_codes(frames[1].file), state)
    assert not pool.lit.any()
    assert rec.status == "no-lit-samples" and rec.updated == "ambient" and rec.advice
    np.testing.assert_allclose(rec.direct, ratio * rec.ambient)
    np.testing.assert_allclose(rec.ambient, truth[1]["ambient"], rtol=0.05)


def test_all_white_frame_is_over_exposed_and_changes_nothing(courtyard, cache):
    from sunlit.io.images import read_ldr_codes

    scene, _, est, tracker = _estimator(courtyard, cache)
    f0 = scene.frames.frames[0]
    sun = tracker.at(sun_direction([f0.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0])
    before = est.process(read_ldr_codes(f0.file), sun)
    rec = est.process(np.ones((240, 320, 3), np.float32), sun)
    assert rec.status == "over-exposed" and rec.updated == "none"
    np.testing.assert_array_equal(rec.ambient, before.ambient)
    np.testing.assert_array_equal(rec.direct, before.direct)


def test_corrupt_frame_is_reported_and_skipped(bundle_copy, cache, tmp_path):
    (bundle_copy / "frames" / "0003.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    text = (bundle_copy / "scene.toml").read_text()
    (bundle_copy / "scene.toml").write_text(text.replace('images = "frames/*.png"', 'images = "frames/*.png"\ncount = 6'))
    shutil.copytree(cache, bundle_copy / ".sunlit")
    rows = run_estimate(load_scene(bundle_copy), tmp_path / "out", progress=False)
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "unreadable", "ok", "ok"]
    assert "0003.png" in rows[3]["advice"]
    assert np.isfinite(rows[4]["ambient_r"])


def test_resume_keeps_the_frames_done(courtyard, cache, tmp_path):
    out = tmp_path / "out"
    first = _run(courtyard, cache, out)
    lines = (out / "estimates.jsonl").read_text().splitlines()
    (out / "estimates.jsonl").write_text("\n".join(lines[:10]) + "\n")   # as if killed after frame 9
    (out / "estimates.csv").unlink()
    again = _run(courtyard, cache, out, resume=True)
    assert [r["frame"] for r in again] == list(range(36))
    kept = [json.loads(line) for line in lines[:10]]
    assert [r["ambient_g"] for r in again[:10]] == [k["ambient_g"] for k in kept]   # taken over, not recomputed
    np.testing.assert_allclose([r["ambient_g"] for r in again[10:]], [r["ambient_g"] for r in first[10:]], rtol=0.03)


def test_eval_writes_eval_json(courtyard, cache, recovered):
    out, _ = recovered
    result = run_eval(load_scene(courtyard), out, cache_dir=cache, progress=False)
    saved = json.loads((out / "eval.json").read_text())
    assert saved["light"]["frames"] == 36
    assert saved["albedo"]["envmap_albedo"]["median_rel_error"] <= 0.05
    assert {"trend", "reconstruction_levels", "subsets", "per_frame"} <= set(saved["light"])
    assert any("median relative error" in line for line in summary_lines(result))


def test_samples_record_where_the_frame_was_sampled_and_what_became_of_them(courtyard, cache):
    """The sample points the viewer draws: on the first frame (derivation only) the used ones are
    exactly the solved-for samples, direct ones in sun, ambient ones in shadow."""
    from sunlit.estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED
    from sunlit.io.images import read_ldr_codes

    scene, _, est, tracker = _estimator(courtyard, cache)
    f0 = scene.frames.frames[0]
    sun = tracker.at(sun_direction([f0.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0])
    rec = est.process(read_ldr_codes(f0.file), sun)
    s = rec.samples
    count = np.bincount(s.kind, minlength=3)
    assert count[SAMPLE_DIRECT] == rec.samples_lit and count[SAMPLE_AMBIENT] == rec.samples_shadow
    assert count[SAMPLE_REJECTED] > 0
    visibility = sun.camera.sun_visibility.reshape(-1)
    pool = est.samples
    pool_of_pixel = dict(zip(pool.pixel_index.tolist(), range(len(pool.pixel_index))))
    lit = np.array([visibility[pool.pool[pool_of_pixel[p]]] > 0.5 for p in s.pixels])
    assert lit[s.kind == SAMPLE_DIRECT].all() and not lit[s.kind == SAMPLE_AMBIENT].any()
    # an unreadable frame has none
    assert est.process(None, sun).samples is None


def test_frame_reader_gives_frames_by_index_from_stills_and_video(courtyard, tmp_path):

    from sunlit.io.images import read_ldr_codes
    from sunlit.io.video import VideoWriter, iter_video_codes
    from sunlit.io.frames import FrameReader, FrameSource
    from sunlit.pipeline import frame_reader
    from sunlit.scene import Frames

    scene = load_scene(courtyard)
    reader = frame_reader(scene, keep=2)
    for k in (5, 1, 5, 30):
        codes, error = reader.read(k)
        assert error is None
        np.testing.assert_array_equal(codes, read_ldr_codes(scene.frames.frames[k].file))
    assert len(reader._cache) == 2
    with VideoWriter(tmp_path / "v.mp4", 8.0) as w:
        for k in range(6):
            w.write(read_ldr_codes(scene.frames.frames[k].file))
    decoded = list(iter_video_codes(tmp_path / "v.mp4"))
    video = Frames(scene.frames.frames[:7], video=tmp_path / "v.mp4", fps=8.0)
    reader = FrameReader(FrameSource(video, scene.camera.tone_curve, (320, 240)), keep=1)
    for k in (3, 4, 1, 5):        # forward, then back (the video opened again), then forward
        codes, error = reader.read(k)
        assert error is None
        np.testing.assert_array_equal(codes, decoded[k])
    assert reader.read(6) == (None, "video ended early")


def test_sun_path_is_the_days_arc_above_the_horizon(courtyard):
    from sunlit.pipeline import frame_suns, sun_path

    scene = load_scene(courtyard)
    path = sun_path(scene, scene.frames.frames[0].time, step_minutes=5)
    assert np.all(path[:, 2] > 0) and len(path) > 150          # late May at 57 N: ~17 h of day
    np.testing.assert_allclose(np.linalg.norm(path, axis=1), 1.0, atol=1e-9)
    # every frame's sun lies on that arc (within one 5-minute step of it)
    step = np.radians(360 / (24 * 60) * 5)
    for sun in frame_suns(scene):
        assert np.min(np.arccos(np.clip(path @ sun, -1, 1))) < step


def test_runner_set_options_keeps_the_light_model_unless_the_model_changes(courtyard, cache):
    from dataclasses import replace

    from sunlit.pipeline import Runner

    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False, composite=False)
    light = runner.light
    runner.set_options(replace(scene.estimation, derivation_samples=500))
    assert runner.light is light and runner.estimator.opts.derivation_samples == 500
    assert runner.estimator.state.ambient is None                 # a fresh estimator
    runner.set_options(replace(scene.estimation, model="thesis"))
    assert runner.light is not light and runner.light.model == "thesis"


def test_iter_estimates_gives_the_rows_sunlit_estimate_writes(courtyard, cache, tmp_path):
    """The viewer's background sequence (iter_estimates) against run_estimate's CSV rows."""
    from sunlit.pipeline import iter_estimates

    from sunlit.pipeline import Runner

    scene = load_scene(courtyard)
    rows = run_estimate(scene, tmp_path, cache_dir=cache, progress=False)
    runner = Runner(scene, cache_dir=cache, progress=False, composite=False)      # as the viewer builds it
    runner.sun.at(frame_suns(scene)[20])                   # its light used for another frame first
    est = make_estimator(scene, runner.prep, runner.light)
    again = list(iter_estimates(scene, est, SunTracker(runner.light, scene.estimation.sun_tolerance_deg)))
    assert len(again) == len(rows) == len(scene.frames.frames)
    for a, b in zip(rows, again):
        assert a["status"] == b["status"]
        for key in ("ambient_r", "ambient_g", "ambient_b", "direct_r", "direct_g", "direct_b"):
            assert a[key] == pytest.approx(b[key], rel=1e-6)     # the sky basis may differ at 1e-7


def test_anticipated_sky_basis_gives_the_exact_terms(courtyard, cache):
    """The sky weight through the anticipated suns' basis against the exact sparse product; a sun
    that was not anticipated takes the exact product."""
    scene, prep, est, tracker = _estimator(courtyard, cache)
    light = tracker.light
    suns = frame_suns(scene)
    probe = [0, 17, 35]
    exact = [light.terms(suns[k])["camera"] for k in probe]
    light.anticipate(suns)
    for k, ex in zip(probe, exact):
        got = light.terms(suns[k])["camera"]
        assert light._sky_basis is not None and light._sky_basis.shape[1] <= 48
        np.testing.assert_allclose(got.ambient, ex.ambient, rtol=1e-5, atol=1e-6 * float(ex.ambient.max()))
        np.testing.assert_array_equal(got.direct, ex.direct)
    away = np.array([0.0, -0.5, np.sqrt(0.75)])                # 30 degrees from any of the sequence's suns
    assert light._basis_coefficients(light.sky.distribution(away), away) is None
    far = light.terms(away)["camera"]
    light.anticipate(np.zeros((0, 3)))
    np.testing.assert_array_equal(far.ambient, light.terms(away)["camera"].ambient)


def _test_pass_rates(courtyard, cache, frames=30):
    """How often the last estimate passes the test: the same path-traced frame again, again with fresh
    sensor noise (2 levels), and with the light 10 % brighter (the first two must pass, the last must not)."""
    from sunlit.io.images import read_ldr_codes

    scene = load_scene(courtyard)
    prep, _ = prepare(scene, cache_dir=cache, progress=False, report=False)
    suns = frame_suns(scene)
    codes = read_ldr_codes(scene.frames.frames[0].file)
    tf = scene.camera.tone_curve
    brighter = (np.rint(np.clip(tf.encode(tf.decode(codes) * 1.1), 0, 1) * 255) / 255).astype(np.float32)
    rng = np.random.default_rng(5)
    rates = {}
    from sunlit.geometry import RayCaster

    light = make_light(scene, prep, RayCaster(scene.mesh.vertices, scene.mesh.faces), scene.estimation.model)
    sun = SunTracker(light, scene.estimation.sun_tolerance_deg, nodes=False).at(suns[0])
    for name in ("identical", "noisy", "brighter"):
        est = make_estimator(scene, prep, light)
        est.process(codes, sun)
        passed = 0
        for _ in range(frames):
            if name == "identical":
                c = codes
            elif name == "noisy":
                c = (np.rint(np.clip(codes * 255 + rng.normal(0, 2, codes.shape), 0, 255)) / 255).astype(np.float32)
            else:
                c = brighter
            rec = est.process(c, sun)
            passed += rec.updated == "none"
            if name == "brighter":
                est.process(codes, sun)       # back to the frame's light before the next change
        rates[name] = passed / frames
    return rates


def test_the_test_passes_unchanged_light_and_fails_changed_light(courtyard, cache):
    rates = _test_pass_rates(courtyard, cache)
    print(f"test passes: identical frames {rates['identical']:.0%}, with 2 levels of fresh noise "
          f"{rates['noisy']:.0%}, light 10 % brighter {rates['brighter']:.0%}")
    assert rates["identical"] >= 0.9 and rates["noisy"] >= 0.9
    assert rates["brighter"] == 0.0


@pytest.mark.parametrize("change", ["december", "swapped"])
def test_a_wrong_date_or_swapped_coordinates_is_flagged(bundle_copy, tmp_path, change):
    """The frames and capture moved to December, or latitude and longitude swapped: prepare warns that
    the panorama's sun is not the solar model's, and the frames are not reported as plain ok."""
    toml = (bundle_copy / "scene.toml").read_text()
    if change == "december":
        (bundle_copy / "scene.toml").write_text(toml.replace("2005-05-27", "2005-12-27"))
        csv_path = bundle_copy / "frames.csv"
        csv_path.write_text(csv_path.read_text().replace("2005-05-27", "2005-12-27"))
    else:
        (bundle_copy / "scene.toml").write_text(toml.replace("latitude = 57.0488", "latitude = 9.9217")
                                                .replace("longitude = 9.9217", "longitude = 57.0488"))
    scene = load_scene(bundle_copy)
    prep, _ = prepare(scene, cache_dir=tmp_path / "cache", progress=False, report=False)
    assert any("solar model puts it at" in w for w in prep.info["warnings"]), prep.info["warnings"]
    rows = run_estimate(scene, tmp_path / "out", cache_dir=tmp_path / "cache", progress=False)
    statuses = [r["status"] for r in rows]
    print(f"{change}: " + ", ".join(f"{statuses.count(s)} {s}" for s in sorted(set(statuses))))
    # A wrong date's fits leave residuals of 0.07-0.35 (the right date's: 0.035-0.053) against poor_fit =
    # 0.08, so a frame may fall under it by the luck of its samples: over six estimator seeds 2 to 4 of the
    # 36 December frames were plain ok (0 to 2 over seven before the draw was stratified by class, which
    # fits a small class better: the residual is weighed back to the view's classes, and still 4 at this
    # seed). What holds whatever the draw: nearly all are flagged.
    assert statuses.count("ok") <= 4


def test_the_plaza_estimates_its_light_where_shadows_are_in_view(tmp_path):
    """A site the estimator was not developed on (examples/plaza): 2 % of its view is in shadow and
    most of that is lit by bounce light. Until 13:20 no shadow is wide enough for kappa (the
    frames say ``no-shadow-samples`` and carry the capture's Pd/Pa); the frames after are ok."""
    plaza = Path(__file__).resolve().parents[1] / "examples" / "plaza"
    truth = json.loads((plaza / "truth.json").read_text())["frames"]
    rows = run_estimate(load_scene(plaza), tmp_path, cache_dir=tmp_path / "cache", progress=False)
    ok = [i for i, r in enumerate(rows) if r["status"] == "ok"]
    assert len(ok) >= 30 and {r["status"] for r in rows} <= {"ok", "no-shadow-samples"}
    m = light_metrics([rows[i] for i in ok], [truth[i] for i in ok])
    _report("plaza, ok frames", m)
    e = m["median_rel_error"]
    assert e["ratio"] <= 0.10 and e["ambient"] <= 0.08 and e["direct"] <= 0.05
