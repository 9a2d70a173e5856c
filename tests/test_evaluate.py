"""The metrics of SPEC §9 on tiny synthetic inputs (``run_eval`` on the courtyard is in test_pipeline)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from sunlit.evaluate import (albedo_metrics, changed_region, composite_metrics, light_metrics, psnr, ssim_map,
                             summary_lines)


# ---------------------------------------------------------------- PSNR


def test_psnr_of_identical_images_is_infinite(rng):
    a = rng.integers(0, 256, (8, 16, 3)).astype(np.float64)
    assert psnr(a, a.copy()) == math.inf
    assert psnr(a.astype(np.uint8), a.astype(np.uint8)) == math.inf      # uint8 input: no wrap-around


def test_psnr_of_a_constant_error_is_the_closed_form(rng):
    a = rng.integers(10, 240, (8, 16, 3)).astype(np.uint8)
    b = (a.astype(np.int32) + 5).astype(np.uint8)
    # error 5 levels everywhere: MSE = 25, PSNR = 10 log10(255^2 / 25) = 20 log10(51) = 34.1514 dB
    assert psnr(a, b) == pytest.approx(34.15140352195873, abs=1e-9)
    assert psnr(b, a) == pytest.approx(34.15140352195873, abs=1e-9)          # |a - b| underflow-safe both ways
    assert isinstance(psnr(a, b), float)


def test_psnr_over_a_mask_counts_only_the_masked_pixels(rng):
    a = np.full((8, 16, 3), 100.0)
    b = a.copy()
    b[:4] += 4.0                          # top half off by 4 levels, bottom half exact
    mask = np.zeros((8, 16), bool)
    mask[:4] = True
    # over the mask: MSE 16, PSNR = 20 log10(255/4) = 36.0896 dB; over the frame: MSE 8, 3.0103 dB more
    assert psnr(a, b, mask) == pytest.approx(36.08960378211985, abs=1e-9)
    assert psnr(a, b) == pytest.approx(36.08960378211985 + 10 * math.log10(2), abs=1e-9)
    assert psnr(a, b, ~mask) == math.inf


# ---------------------------------------------------------------- SSIM


def test_ssim_of_an_image_with_itself_is_one(rng):
    a = rng.integers(0, 256, (24, 32, 3)).astype(np.float64)
    s = ssim_map(a, a)
    assert s.shape == (24, 32) and s.dtype == np.float64
    np.testing.assert_allclose(s, 1.0, rtol=0, atol=1e-12)


def test_ssim_of_two_flat_images_is_the_luminance_term():
    # flat images: no variance, so SSIM = (2 mx my + C1) / (mx^2 + my^2 + C1), C1 = (0.01 * 255)^2 (Wang et al.)
    c1 = (0.01 * 255) ** 2
    a, b = np.full((16, 16, 3), 100.0), np.full((16, 16, 3), 110.0)
    want = (2 * 100 * 110 + c1) / (100 ** 2 + 110 ** 2 + c1)
    np.testing.assert_allclose(ssim_map(a, b), want, rtol=1e-12)


def test_ssim_falls_with_noise_and_is_symmetric(rng):
    a = rng.integers(40, 200, (32, 32, 3)).astype(np.float64)
    small = a + rng.normal(0, 3, a.shape)
    large = a + rng.normal(0, 30, a.shape)
    s_small, s_large = ssim_map(a, small).mean(), ssim_map(a, large).mean()
    assert 1.0 > s_small > s_large > -1.0
    np.testing.assert_allclose(ssim_map(a, large), ssim_map(large, a), rtol=1e-12)


# ---------------------------------------------------------------- changed region


def _one_pixel_changed(levels: int) -> tuple[np.ndarray, np.ndarray]:
    plain = np.full((21, 21, 3), 120, np.uint8)
    obj = plain.copy()
    obj[10, 10, 1] = 120 + levels          # one channel of one pixel
    return obj, plain


def test_changed_region_is_the_change_dilated_by_5_pixels():
    obj, plain = _one_pixel_changed(3)
    region = changed_region(obj, plain)
    assert region.shape == (21, 21) and region.dtype == bool
    # SPEC §9: dilate(max_channel |T_obj - T_plain| > 2 levels, 5 px): pixels within 5 px of (10, 10)
    for dy, dx in [(0, 0), (0, 5), (5, 0), (0, -5), (-5, 0), (3, 4), (-4, 3), (1, 1)]:
        assert region[10 + dy, 10 + dx], (dy, dx)
    # and not those farther: 6 px along an axis, (4, 4) at 5.66 px, (5, 1) at 5.10 px
    for dy, dx in [(0, 6), (6, 0), (-6, 0), (4, 4), (-4, -4), (5, 1), (5, -1)]:
        assert not region[10 + dy, 10 + dx], (dy, dx)
    assert not region[0, 0] and not region[20, 20]


def test_changed_region_threshold_is_more_than_2_levels_in_any_channel():
    for levels, changed in ((2, False), (3, True), (-3, True)):
        obj, plain = _one_pixel_changed(levels)
        assert changed_region(obj, plain).any() == changed, levels
    # uint8 inputs do not wrap around: 0 against 255 is a change
    a = np.zeros((5, 5, 3), np.uint8)
    b = a.copy()
    b[2, 2, 0] = 255
    assert changed_region(a, b)[2, 2] and changed_region(b, a)[2, 2]


def test_changed_region_of_a_square_patch_has_the_hand_counted_size():
    plain = np.full((32, 32, 3), 50, np.uint8)
    obj = plain.copy()
    obj[10:14, 10:14] = 60
    # the 4x4 square grown by 5 px (OpenCV's 11x11 ellipse, row widths 1, 7, 9, 11, 11, 11, 11, 11, 9, 7, 1):
    # rows of the union 4, 10, 12, 14 x 8, 12, 10, 4 wide = 164 pixels
    assert changed_region(obj, plain).sum() == 164


# ---------------------------------------------------------------- light metrics


def _row(frame, pa, pd, **extra):
    r = {"frame": frame, "status": "ok"}
    r.update({f"ambient_{c}": v for c, v in zip("rgb", pa)})
    r.update({f"direct_{c}": v for c, v in zip("rgb", pd)})
    r.update(extra)
    return r


ROWS = [
    _row(0, (1.1, 2.2, 3.3), (10, 20, 30), recon_mean_levels=0.5, recon_std_levels=3.0),
    _row(1, (2, 2, 2), (5, 5, 5)),
    _row(2, (0.9, 0.9, 0.9), (8, 8, 8), recon_mean_levels=-0.25, recon_std_levels=4.0),
]
TRUTH = [
    {"ambient": [1, 2, 3], "direct": [10, 20, 30]},
    {"ambient": [2, 2, 2], "direct": [4, 4, 4], "sun_scale": 0.5},       # a cloud frame
    {"ambient": [1, 1, 1], "direct": [10, 10, 10], "car": True},
    {"ambient": [1, 1, 1], "direct": [1, 1, 1]},                         # no estimate: left out
]


def test_light_metrics_relative_errors_by_hand():
    m = light_metrics(ROWS, TRUTH)
    assert m["frames"] == 3
    # per frame, averaged over the channels:
    #   frame 0: Pa 0.1 (each channel 10 % high), Pd 0, Pd/Pa: 10/1.1 against 10 -> 1/11
    #   frame 1: Pa 0, Pd 5 against 4 -> 0.25, Pd/Pa 2.5 against 2 -> 0.25
    #   frame 2: Pa 0.1, Pd 8 against 10 -> 0.2, Pd/Pa 8/0.9 against 10 -> 1/9
    pf = m["per_frame"]
    assert [p["frame"] for p in pf] == [0, 1, 2] and pf[0]["status"] == "ok"
    np.testing.assert_allclose([p["ambient"] for p in pf], [0.1, 0.0, 0.1], atol=1e-12)
    np.testing.assert_allclose([p["direct"] for p in pf], [0.0, 0.25, 0.2], atol=1e-12)
    np.testing.assert_allclose([p["ratio"] for p in pf], [1 / 11, 0.25, 1 / 9], atol=1e-12)
    med = m["median_rel_error"]
    assert med["ambient"] == pytest.approx(0.1) and med["direct"] == pytest.approx(0.2)
    assert med["ratio"] == pytest.approx(1 / 9)


def test_light_metrics_trends_and_subsets():
    m = light_metrics(ROWS, TRUTH)
    # Pa(t)/Pa(t0) of the channel means: estimates 2.2, 2, 0.9; truth 2, 2, 1
    np.testing.assert_allclose(m["trend"]["ambient_est"], [1.0, 2 / 2.2, 0.9 / 2.2])
    np.testing.assert_allclose(m["trend"]["ambient_true"], [1.0, 1.0, 0.5])
    np.testing.assert_allclose(m["trend"]["direct_est"], [1.0, 0.25, 0.4])
    np.testing.assert_allclose(m["trend"]["direct_true"], [1.0, 0.2, 0.5])
    sub = m["subsets"]
    assert sub["cloud"]["frames"] == [1] and sub["clear"]["frames"] == [0, 2]
    assert sub["moving_object"]["frames"] == [2]
    assert sub["cloud"]["median_rel_error"]["direct"] == pytest.approx(0.25)
    assert sub["clear"]["median_rel_error"]["ratio"] == pytest.approx((1 / 11 + 1 / 9) / 2)
    assert sub["clear"]["max_rel_error"]["ratio"] == pytest.approx(1 / 9)
    rec = m["reconstruction_levels"]
    assert rec["mean"] == {"min": -0.25, "max": 0.5, "median": pytest.approx(0.125)}
    assert rec["std"] == {"min": 3.0, "max": 4.0, "median": pytest.approx(3.5)}


def test_light_metrics_without_reconstruction_or_subsets():
    rows = [_row(0, (1, 1, 1), (2, 2, 2))]
    m = light_metrics(rows, [{"ambient": [1, 1, 1], "direct": [2, 2, 2]}])
    assert m["median_rel_error"] == {"ambient": 0.0, "direct": 0.0, "ratio": 0.0}
    assert m["reconstruction_levels"]["mean"]["min"] is None
    assert math.isnan(m["reconstruction_levels"]["mean"]["median"])
    assert set(m["subsets"]) == {"clear"}


def test_a_frame_whose_true_sun_is_zero_does_not_spoil_the_medians():
    # sun below the horizon: true Pd = 0, its relative error is inf and the medians leave it out
    rows = [_row(0, (1, 1, 1), (2, 2, 2)), _row(1, (1.2, 1.2, 1.2), (0.5, 0.5, 0.5)), _row(2, (1, 1, 1), (3, 3, 3))]
    truth = [{"ambient": [1, 1, 1], "direct": [2, 2, 2]}, {"ambient": [1, 1, 1], "direct": [0, 0, 0]},
             {"ambient": [1, 1, 1], "direct": [2, 2, 2]}]
    m = light_metrics(rows, truth)
    assert math.isinf(m["per_frame"][1]["direct"])
    assert m["median_rel_error"]["direct"] == pytest.approx(0.25)       # median of 0 and 0.5
    assert m["median_rel_error"]["ambient"] == pytest.approx(0.0)       # median of 0, 0.2, 0


# ---------------------------------------------------------------- albedo and composites


def test_albedo_metrics_over_diffuse_pixels_with_true_albedo_above_2_percent(tmp_path):
    from sunlit.io.images import write_exr

    true = np.full((4, 4, 3), 0.5, np.float32)
    true[0] = 0.01                                   # too dark to count
    write_exr(tmp_path / "albedo.exr", true)
    est = np.full((4, 4, 3), 0.45, np.float32)       # 10 % low ...
    est[1] = 0.6                                     # ... and one row 20 % high
    est[3, 3] = np.nan                               # unknown: left out
    mask = np.ones((4, 4), bool)
    mask[2, 0] = False                               # not diffuse: left out
    scene = SimpleNamespace(root=tmp_path, envmap=SimpleNamespace(diffuse_mask=mask),
                            camera=SimpleNamespace(diffuse_mask=None))
    prep = SimpleNamespace(envmap=SimpleNamespace(albedo=est), camera=SimpleNamespace(albedo=est),
                           sun_irradiance=np.array([11.0, 20.0, 27.0]), sun_irradiance_source="regions")
    out = albedo_metrics(scene, prep, {"envmap_albedo": "albedo.exr", "envmap_sun_irradiance": [10, 20, 30]})
    # 10 pixels count: 4 at 0.2, 6 at 0.1 -> median 0.1
    assert out["envmap_albedo"]["pixels"] == 10
    assert out["envmap_albedo"]["median_rel_error"] == pytest.approx(0.1, rel=1e-6)
    assert "camera_albedo" not in out                # no truth for it
    np.testing.assert_allclose(out["sun_irradiance"]["rel_error"], [0.1, 0.0, 0.1], atol=1e-12)
    assert out["sun_irradiance"]["source"] == "regions"


def test_composite_metrics_against_closed_form_psnr(tmp_path, rng):
    from sunlit.io.images import write_png
    from sunlit.pipeline import composite_path

    truth = rng.integers(20, 200, (32, 32, 3)).astype(np.uint8)
    plain = truth.copy()
    plain[10:14, 10:14] -= 10                        # the object's 4x4 footprint, 10 levels in every channel
    ours = truth + np.uint8(4)                       # 4 levels off everywhere
    write_png(tmp_path / "truth.png", truth)
    write_png(tmp_path / "plain.png", plain)
    write_png(composite_path(tmp_path / "out", 0), ours)
    frame = SimpleNamespace(file=tmp_path / "plain.png")
    scene = SimpleNamespace(root=tmp_path, frames=SimpleNamespace(frames=[frame]))
    m = composite_metrics(scene, tmp_path / "out", {"composites": ["truth.png"]})
    assert m["frames"] == 1
    rec = m["per_frame"][0]
    assert rec["region_pixels"] == 164               # see test_changed_region_of_a_square_patch...
    # ours: MSE 16 over frame and region, 20 log10(255/4)
    assert rec["sunlit"]["psnr_frame"] == pytest.approx(36.08960378211985, abs=1e-9)
    assert rec["sunlit"]["psnr_region"] == pytest.approx(36.08960378211985, abs=1e-9)
    # baseline: MSE 100 * 16/1024 over the frame, 100 * 16/164 over the region
    assert rec["baseline"]["psnr_frame"] == pytest.approx(46.19260334851798, abs=1e-9)
    assert rec["baseline"]["psnr_region"] == pytest.approx(38.238042262596835, abs=1e-9)
    assert 0 < rec["baseline"]["ssim_region"] < 1 and rec["baseline"]["ssim_frame"] > rec["baseline"]["ssim_region"]
    assert m["median"]["min_psnr_region"] == pytest.approx(36.08960378211985, abs=1e-9)
    assert composite_metrics(scene, tmp_path / "out", {}) is None
    assert composite_metrics(scene, tmp_path / "elsewhere", {"composites": ["truth.png"]}) is None
    # the error split: an object over [10:14, 10:14] whose outline runs through row 10 (half covered)
    coverage = np.zeros((32, 32))
    coverage[10:14, 10:14] = 1.0
    coverage[10, 10:14] = 0.5
    split = composite_metrics(scene, tmp_path / "out", {"composites": ["truth.png"]}, coverage)["error_split"]
    silhouette = 3 * 6                                  # rows 9..11, columns 9..14
    obj = 2 * 4                                         # rows 12..13, columns 10..13
    shadow = 164 - silhouette - obj                     # the rest of the changed region
    assert {k: v["pixels"] for k, v in split.items()} == {"object": obj, "silhouette": silhouette,
                                                          "shadow": shadow, "elsewhere": 1024 - 164}
    for k, v in split.items():                          # 4 levels everywhere: the shares are pixel shares
        assert v["rms_levels"] == pytest.approx(4.0) and v["share"] == pytest.approx(v["pixels"] / 1024)


def test_summary_lines_format_the_medians():
    result = {"light": light_metrics(ROWS, TRUTH),
              "albedo": {"envmap_albedo": {"median_rel_error": 0.0312},
                         "sun_irradiance": {"rel_error": [0.1, 0.0, 0.05]}}}
    lines = summary_lines(result)
    assert lines[0] == "frames: 3"
    assert lines[1] == "median relative error: Pa 10.00%, Pd 20.00%, Pd/Pa 11.11%"
    assert "  cloud frames (1): median Pa 0.00%, Pd 25.00%, Pd/Pa 25.00%; max Pd/Pa 25.00%" in lines
    assert "reconstruction (8-bit levels): mean -0.25 .. +0.50, std 3.00 .. 4.00" in lines
    assert "envmap_albedo: median relative error 3.12%" in lines
    assert lines[-1] == "sun irradiance at capture: rel. error 10.00%, 0.00%, 5.00%"
