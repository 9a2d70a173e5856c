"""``sunlit run`` on the Mitsuba courtyard with its statue: composites against the path tracer's
(truth/composite, rendered with the statue in place and the same seeds), the shadow's behaviour,
untouched pixels, interruption and resume, placement warnings."""

import json
import shutil

import numpy as np
import pytest

from sunlit.evaluate import composite_metrics, object_coverage
from sunlit.io.images import read_ldr_codes
from sunlit.io.video import probe_video
from sunlit.pipeline import Runner, composite_path, run_run
from sunlit.scene import load_scene

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_out(courtyard, cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    rows = run_run(load_scene(courtyard), out, cache_dir=cache, progress=False, save_frames=True)
    return out, rows


def test_composites_match_the_path_tracer(courtyard, run_out):
    out, rows = run_out
    truth = json.loads((courtyard / "truth.json").read_text())
    scene = load_scene(courtyard)
    m = composite_metrics(scene, out, truth, object_coverage(scene))
    med = m["median"]
    print(f"composite, changed region: PSNR {med['sunlit']['psnr_region']:.2f} dB "
          f"(do nothing {med['baseline']['psnr_region']:.2f} dB), SSIM {med['sunlit']['ssim_region']:.4f} "
          f"({med['baseline']['ssim_region']:.4f}); worst frame {med['min_psnr_region']:.2f} dB; "
          f"frame PSNR {med['sunlit']['psnr_frame']:.2f} ({med['baseline']['psnr_frame']:.2f}) dB")
    split = m["error_split"]
    print("squared error by region: " + "; ".join(f"{k} {v['share']:.0%} (RMS {v['rms_levels']:.2f} levels)"
                                                   for k, v in split.items()))
    assert m["frames"] == 36
    # issue #17's bars (measured: 43.8 dB, worst 38.7 dB, object interior 4.28 levels; the truth's own
    # Monte Carlo noise on the statue is ~2.4 levels RMS, against a 16384-sample render of frame 18)
    assert med["sunlit"]["psnr_region"] >= 38.0
    assert med["min_psnr_region"] >= 35.0          # cloud and car frames included
    assert split["object"]["rms_levels"] <= 5.0
    assert med["sunlit"]["psnr_region"] >= med["baseline"]["psnr_region"] + 10.0
    assert med["sunlit"]["ssim_region"] > med["baseline"]["ssim_region"]


def test_outputs_and_untouched_pixels(courtyard, run_out):
    out, rows = run_out
    info = probe_video(out / "composite.mp4")
    assert (info.width, info.height, info.frame_count) == (320, 240, 36)
    assert len(rows) == 36 and (out / "estimates.csv").is_file()
    scene = load_scene(courtyard)
    for i in (0, 20):
        plain = np.rint(read_ldr_codes(scene.frames.frames[i].file) * 255)
        ours = np.rint(read_ldr_codes(composite_path(out, i)) * 255)
        changed = np.any(plain != ours, axis=2)
        ys, xs = np.nonzero(changed)
        # only the statue and the ground around it change: well inside the box around the statue's screen area
        assert 0.01 < changed.mean() < 0.15
        assert xs.min() > 120 and ys.min() > 100


def _darkened(courtyard, out, i):
    scene = load_scene(courtyard)
    plain = read_ldr_codes(scene.frames.frames[i].file).astype(np.float64)
    ours = read_ldr_codes(composite_path(out, i)).astype(np.float64)
    return plain, ours


def test_shadow_falls_away_from_the_sun_and_fades_under_the_cloud(courtyard, cache, run_out):
    out, _ = run_out
    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False)
    obj = runner.compositor.object_mask() > 0
    truth = json.loads((courtyard / "truth.json").read_text())["frames"]
    pos = runner.prep.camera.position
    base = np.array(scene.objects[0].position)
    depth = {}
    for i in (0, 15):                     # clear, and under the cloud (sun at 25 %)
        plain, ours = _darkened(courtyard, out, i)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = ours.mean(axis=2) / plain.mean(axis=2)
        shadow = (ratio < 0.85) & ~obj & np.isfinite(pos[..., 0])
        sun = np.array(truth[i]["sun_direction"])
        if i == 0:
            offs = pos[shadow] - base
            horiz = -sun[:2] / np.linalg.norm(sun[:2])
            along = offs[:, :2] @ horiz
            assert shadow.sum() > 50 and np.median(along) > 0.5     # cast away from the sun
            mask0 = shadow
        depth[i] = float(np.median(ratio[mask0]))
    print(f"shadow darkening (composite / plain) clear {depth[0]:.3f}, cloud {depth[15]:.3f}")
    assert depth[0] < 0.6 and depth[15] > depth[0] + 0.2


def test_interrupted_run_leaves_valid_outputs_and_resume_finishes(courtyard, cache, tmp_path, monkeypatch):
    scene = load_scene(courtyard)
    out = tmp_path / "out"
    calls = {"n": 0}
    real = Runner.process

    def stop_at_five(self, *a, **kw):
        if calls["n"] == 5:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(self, *a, **kw)

    monkeypatch.setattr(Runner, "process", stop_at_five)
    with pytest.raises(KeyboardInterrupt):
        run_run(scene, out, cache_dir=cache, progress=False, save_frames=True)
    assert len((out / "estimates.jsonl").read_text().splitlines()) == 5
    assert probe_video(out / "composite.mp4").frame_count == 5
    assert sorted(p.name for p in (out / "composite").glob("*.png")) == [f"{i:04d}.png" for i in range(5)]
    monkeypatch.setattr(Runner, "process", real)
    rows = run_run(scene, out, cache_dir=cache, progress=False, save_frames=True, resume=True)
    assert [r["frame"] for r in rows] == list(range(36))
    assert probe_video(out / "composite.mp4").frame_count == 36


def test_object_outside_the_probes_or_inside_a_wall_is_a_warning_not_a_crash(bundle_copy, cache, tmp_path, capsys):
    text = (bundle_copy / "scene.toml").read_text()
    text = text.replace("position = [3.0, 10.0, 0.0]", "position = [4.0, 0.0, 0.0]")   # half inside house B
    text = text.replace('images = "frames/*.png"', 'images = "frames/*.png"\ncount = 2')
    text += "\n[probes]\nbounds = [[2.0, -2.0, 0.0], [4.0, 2.0, 2.0]]\n"
    (bundle_copy / "scene.toml").write_text(text)
    shutil.copytree(cache, bundle_copy / ".sunlit")
    rows = run_run(load_scene(bundle_copy), tmp_path / "out", progress=False)
    err = capsys.readouterr().err
    assert "outside the probe region" in err and "intersects the scene geometry" in err
    assert len(rows) == 2 and probe_video(tmp_path / "out" / "composite.mp4").frame_count == 2


def test_contact_light_per_albedo_equals_the_per_channel_fold(courtyard, cache, monkeypatch):
    # the statue has one albedo, so its contact light takes the per-albedo fold; an object of many
    # materials takes the per-channel one: both must give the same background ratios
    import sunlit.object_light as object_light

    scene = load_scene(courtyard)
    runner = Runner(scene, cache_dir=cache, progress=False)
    sun = runner.suns[3]
    comp = runner.compositor
    assert [len(columns) for columns, _, _ in comp._contact_back] == [6]       # one albedo, one fold
    runner.sun_state(sun)
    grouped = (comp.affected.copy(), comp.num.ambient.copy(), comp.num.direct.copy())
    monkeypatch.setattr(object_light, "CONTACT_ALBEDO_GROUPS", 0)
    runner.place(runner.overrides)
    comp = runner.compositor
    assert [list(columns) for columns, _, _ in comp._contact_back] == [[0, 3], [1, 4], [2, 5]]
    runner.sun_state(sun)                     # the same state, handed to the new compositor
    np.testing.assert_array_equal(comp.affected, grouped[0])
    for got, want in zip((comp.num.ambient, comp.num.direct), grouped[1:]):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.abs(grouped[1] - comp.den.ambient).max() > 0.01      # the contact light does change pixels
