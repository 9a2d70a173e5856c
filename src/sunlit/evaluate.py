"""Metrics against ground truth (SPEC §9): ``sunlit eval``.

Reads ``DIR/estimates.csv`` if present (else runs the estimation), compares
with the bundle's ``truth.json`` and writes ``DIR/eval.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .io.atomic import write_text
from .io.images import read_hdr, read_ldr_codes
from .pipeline import composite_path, output_folder, read_estimates, run_estimate, run_run
from .prepare import prepare
from .report import plot_estimates
from .scene import Scene
from .validate import InputError

if TYPE_CHECKING:
    from .options import EstimationOptions
    from .prepare import Prepared


def _median(values) -> float:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else float("nan")


def _rel(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-frame relative error, averaged over the channels, (N,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.mean(np.abs(est - true) / np.abs(true), axis=1)


def light_metrics(rows: list[dict], truth_frames: list[dict]) -> dict[str, Any]:
    """Relative errors of Pa, Pd, Pd/Pa per frame, their medians, the trends, and subsets."""
    n = min(len(rows), len(truth_frames))
    rows, tf = rows[:n], truth_frames[:n]
    pa = np.array([[r[f"ambient_{c}"] for c in "rgb"] for r in rows], float)
    pd = np.array([[r[f"direct_{c}"] for c in "rgb"] for r in rows], float)
    ta = np.array([t["ambient"] for t in tf], float)
    td = np.array([t["direct"] for t in tf], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        e_pa, e_pd, e_ratio = _rel(pa, ta), _rel(pd, td), _rel(pd / pa, td / ta)
    out: dict[str, Any] = {
        "frames": n,
        "median_rel_error": {"ambient": _median(e_pa), "direct": _median(e_pd), "ratio": _median(e_ratio)},
        "per_frame": [{"frame": int(r["frame"]), "status": r["status"], "ambient": float(a), "direct": float(d),
                       "ratio": float(q)} for r, a, d, q in zip(rows, e_pa, e_pd, e_ratio)],
    }
    with np.errstate(divide="ignore", invalid="ignore"):
        out["trend"] = {
            "ambient_est": (pa.mean(1) / pa[0].mean()).tolist(), "ambient_true": (ta.mean(1) / ta[0].mean()).tolist(),
            "direct_est": (pd.mean(1) / pd[0].mean()).tolist(), "direct_true": (td.mean(1) / td[0].mean()).tolist(),
        }
    subsets = {}
    cloud = np.array([t.get("sun_scale", 1.0) < 1.0 for t in tf])
    car = np.array([bool(t.get("car")) for t in tf])
    for name, mask in (("cloud", cloud), ("clear", ~cloud), ("moving_object", car)):
        if mask.any():
            subsets[name] = {"frames": [int(i) for i in np.nonzero(mask)[0]],
                             "median_rel_error": {"ambient": _median(e_pa[mask]), "direct": _median(e_pd[mask]),
                                                  "ratio": _median(e_ratio[mask])},
                             "max_rel_error": {"ambient": float(np.nanmax(e_pa[mask])),
                                               "direct": float(np.nanmax(e_pd[mask])),
                                               "ratio": float(np.nanmax(e_ratio[mask]))}}
    out["subsets"] = subsets
    recon_mean = np.array([r.get("recon_mean_levels", np.nan) for r in rows], float)
    recon_std = np.array([r.get("recon_std_levels", np.nan) for r in rows], float)
    out["reconstruction_levels"] = {
        "mean": {"min": float(np.nanmin(recon_mean)) if np.isfinite(recon_mean).any() else None,
                 "max": float(np.nanmax(recon_mean)) if np.isfinite(recon_mean).any() else None,
                 "median": _median(recon_mean)},
        "std": {"min": float(np.nanmin(recon_std)) if np.isfinite(recon_std).any() else None,
                "max": float(np.nanmax(recon_std)) if np.isfinite(recon_std).any() else None,
                "median": _median(recon_std)},
    }
    return out


def albedo_metrics(scene: Scene, prep: Prepared, truth: dict) -> dict[str, Any]:
    """Median relative error of the panorama (and camera) albedo over diffuse pixels with true albedo > 0.02."""
    out = {}
    for key, view, mask in (("envmap_albedo", prep.envmap, scene.envmap.diffuse_mask),
                            ("camera_albedo", prep.camera, scene.camera.diffuse_mask)):
        if key not in truth:
            continue
        true = read_hdr(scene.root / truth[key])
        est = view.albedo
        use = np.all(np.isfinite(est), -1) & (true.min(-1) > 0.02)
        if mask is not None:
            use &= mask
        if use.any():
            out[key] = {"median_rel_error": float(np.median(np.abs(est[use] - true[use]) / true[use])),
                        "pixels": int(use.sum())}
    if "envmap_sun_irradiance" in truth:
        t = np.asarray(truth["envmap_sun_irradiance"], float)
        out["sun_irradiance"] = {"estimated": prep.sun_irradiance.tolist(), "true": t.tolist(),
                                 "rel_error": (np.abs(prep.sun_irradiance - t) / t).tolist(),
                                 "source": prep.sun_irradiance_source}
    return out


# ---------------------------------------------------------------- composites


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM per pixel (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03),
    mean over the channels, for 8-bit level images (H, W, 3)."""
    from scipy.ndimage import gaussian_filter

    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    out = np.zeros(a.shape[:2])
    for c in range(a.shape[2]):
        x, y = a[..., c].astype(np.float64), b[..., c].astype(np.float64)
        f = lambda im: gaussian_filter(im, 1.5, truncate=3.5, mode="reflect")   # noqa: E731  (11x11 window)
        mx, my = f(x), f(y)
        sxx, syy, sxy = f(x * x) - mx * mx, f(y * y) - my * my, f(x * y) - mx * my
        out += ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return out / a.shape[2]


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of 8-bit level images over ``mask`` (all pixels when None)."""
    d = (a.astype(np.float64) - b.astype(np.float64)) ** 2
    mse = float(d[mask].mean()) if mask is not None else float(d.mean())
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


def changed_region(truth_composite: np.ndarray, plain: np.ndarray) -> np.ndarray:
    """SPEC §9: ``dilate(max_channel |T_obj - T_plain| > 2 levels, 5 px)``, (H, W) bool."""
    import cv2

    diff = np.abs(truth_composite.astype(np.int32) - plain.astype(np.int32)).max(axis=2) > 2
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (11, 11))
    return cv2.dilate(diff.astype(np.uint8), kernel).astype(bool)


SPLIT_REGIONS = ("object", "silhouette", "shadow", "elsewhere")


def object_coverage(scene: Scene) -> np.ndarray | None:
    """How much of each camera pixel the placed objects cover, (H, W) in [0, 1], real geometry in front
    of them taken into account (the compositor's own camera samples: 4x4 in edge pixels); None without
    objects. Geometry only, no shading: the regions of :func:`error_regions` come from it."""
    from .shade import combined_caster, object_samples, place_objects

    placed = place_objects(scene.objects)
    if placed is None:
        return None
    cam = scene.camera.camera
    sv, sf = scene.mesh.vertices, scene.mesh.faces
    combined = combined_caster(sv, sf, placed)
    return object_samples(cam, combined, len(sf), placed).coverage.reshape(cam.height, cam.width)


def error_regions(coverage: np.ndarray, changed: np.ndarray) -> dict[str, np.ndarray]:
    """The four disjoint regions a composite's error is split over, each (H, W) bool:

    - ``silhouette``: the pixels an object's outline crosses (coverage strictly between 0 and 1) and
      their 8 neighbours, where edge filtering decides;
    - ``object``: the rest of the object's pixels (fully covered), its shading;
    - ``shadow``: the rest of the changed region (SPEC §9), the object's effect on the scene: its
      shadow, the sky and bounce light it takes away, the light it sends back;
    - ``elsewhere``: every other pixel (what should have stayed the input frame).
    """
    import cv2

    edge = (coverage > 0) & (coverage < 1)
    silhouette = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    obj = (coverage > 0) & ~silhouette
    shadow = changed & ~silhouette & ~obj
    return {"object": obj, "silhouette": silhouette, "shadow": shadow, "elsewhere": ~(obj | silhouette | shadow)}


def error_split(sse: dict[str, float], pixels: dict[str, int]) -> dict[str, dict[str, float | int | None]]:
    """Per region, pooled over frames: its share of the squared error, its RMS (8-bit levels), its pixels."""
    total = sum(sse.values())
    return {k: {"share": sse[k] / total if total > 0 else 0.0,
                "rms_levels": float(np.sqrt(sse[k] / (3 * pixels[k]))) if pixels[k] else None,
                "pixels": int(pixels[k])} for k in SPLIT_REGIONS}


def composite_metrics(scene: Scene, out_dir: Path, truth: dict, coverage: np.ndarray | None = None
                      ) -> dict[str, Any] | None:
    """PSNR and SSIM of ``DIR/composite/NNNN.png`` against the truth composites, over the frame and the
    changed region, and the same for the do-nothing baseline (the plain frame); with the objects'
    ``coverage`` (:func:`object_coverage`) the squared error split over :func:`error_regions`."""
    files = truth.get("composites")
    if not files:
        return None
    per_frame = []
    sse = dict.fromkeys(SPLIT_REGIONS, 0.0)
    counts = dict.fromkeys(SPLIT_REGIONS, 0)
    for i, (rel, frame) in enumerate(zip(files, scene.frames.frames)):
        ours_path = composite_path(out_dir, i)
        if rel is None or not ours_path.is_file() or frame.file is None:   # null: no truth for this frame
            continue
        t = np.rint(read_ldr_codes(scene.root / rel) * 255.0)
        plain = np.rint(read_ldr_codes(frame.file) * 255.0)
        ours = np.rint(read_ldr_codes(ours_path) * 255.0)
        region = changed_region(t, plain)
        s_ours, s_plain = ssim_map(ours, t), ssim_map(plain, t)
        rec = {"frame": i, "region_pixels": int(region.sum())}
        for name, img, smap in (("sunlit", ours, s_ours), ("baseline", plain, s_plain)):
            rec[name] = {"psnr_frame": psnr(img, t), "ssim_frame": float(smap.mean()),
                         "psnr_region": psnr(img, t, region) if region.any() else None,
                         "ssim_region": float(smap[region].mean()) if region.any() else None}
        if coverage is not None:
            sq = ((ours - t) ** 2).sum(axis=2)
            for name, where in error_regions(coverage, region).items():
                sse[name] += float(sq[where].sum())
                counts[name] += int(where.sum())
        per_frame.append(rec)
    if not per_frame:
        return None

    def med(who, key):
        return _median([r[who][key] for r in per_frame if r[who][key] is not None])

    summary = {who: {k: med(who, k) for k in ("psnr_frame", "ssim_frame", "psnr_region", "ssim_region")}
               for who in ("sunlit", "baseline")}
    summary["min_psnr_region"] = float(np.nanmin([r["sunlit"]["psnr_region"] or np.nan for r in per_frame]))
    out = {"frames": len(per_frame), "median": summary, "per_frame": per_frame}
    if coverage is not None:
        out["error_split"] = error_split(sse, counts)
    return out


def run_eval(scene: Scene, out_dir: Path, *, cache_dir: Path | None = None, model: str | None = None,
             albedo_path: str | Path | None = None, options: EstimationOptions | None = None,
             progress: bool = True) -> dict[str, Any]:
    """Evaluate the estimates in ``out_dir`` (running them first when missing); write ``eval.json``."""
    if scene.truth_path is None:
        raise InputError(scene.file, "truth", "sunlit eval needs a [truth] file")
    out_dir = output_folder(out_dir)
    truth = json.loads(scene.truth_path.read_text())
    want_composites = bool(truth.get("composites")) and bool(scene.objects)
    have_composites = (out_dir / "composite").is_dir() and any((out_dir / "composite").glob("*.png"))
    if want_composites and not have_composites:
        run_run(scene, out_dir, cache_dir=cache_dir, model=model, albedo_path=albedo_path, options=options,
                progress=progress, save_frames=True, resume=(out_dir / "estimates.jsonl").is_file())
    elif not (out_dir / "estimates.jsonl").is_file():
        run_estimate(scene, out_dir, cache_dir=cache_dir, model=model, albedo_path=albedo_path, options=options,
                     progress=progress)
    rows = read_estimates(out_dir)
    prep, _ = prepare(scene, cache_dir=cache_dir, progress=progress)
    result = {"scene": str(scene.root), "light": light_metrics(rows, truth.get("frames", [])),
              "albedo": albedo_metrics(scene, prep, truth)}
    comp = composite_metrics(scene, out_dir, truth, object_coverage(scene) if truth.get("composites") else None)
    if comp is not None:
        result["composite"] = comp
    write_text(out_dir / "eval.json", json.dumps(result, indent=1) + "\n")
    plot_estimates(rows, out_dir / "estimates_vs_truth.png", title=f"{scene.root.name}: estimates (solid) and truth "
                   "(dashed)", truth=truth.get("frames"))
    return result


def summary_lines(result: dict) -> list[str]:
    light = result["light"]
    m = light["median_rel_error"]
    lines = [f"frames: {light['frames']}",
             f"median relative error: Pa {m['ambient']:.2%}, Pd {m['direct']:.2%}, Pd/Pa {m['ratio']:.2%}"]
    for name, sub in light.get("subsets", {}).items():
        sm, sx = sub["median_rel_error"], sub["max_rel_error"]
        lines.append(f"  {name} frames ({len(sub['frames'])}): median Pa {sm['ambient']:.2%}, Pd {sm['direct']:.2%}, "
                     f"Pd/Pa {sm['ratio']:.2%}; max Pd/Pa {sx['ratio']:.2%}")
    rec = light["reconstruction_levels"]
    if rec["mean"]["min"] is not None:
        lines.append(f"reconstruction (8-bit levels): mean {rec['mean']['min']:+.2f} .. {rec['mean']['max']:+.2f}, "
                     f"std {rec['std']['min']:.2f} .. {rec['std']['max']:.2f}")
    alb = result.get("albedo", {})
    for key in ("envmap_albedo", "camera_albedo"):
        if key in alb:
            lines.append(f"{key}: median relative error {alb[key]['median_rel_error']:.2%}")
    if "sun_irradiance" in alb:
        lines.append("sun irradiance at capture: rel. error " +
                     ", ".join(f"{x:.2%}" for x in alb["sun_irradiance"]["rel_error"]))
    comp = result.get("composite")
    if comp:
        m = comp["median"]
        lines.append(f"composites ({comp['frames']} frames, medians): changed region PSNR "
                     f"{m['sunlit']['psnr_region']:.2f} dB (doing nothing: {m['baseline']['psnr_region']:.2f} dB), "
                     f"SSIM {m['sunlit']['ssim_region']:.4f} ({m['baseline']['ssim_region']:.4f}); whole frame PSNR "
                     f"{m['sunlit']['psnr_frame']:.2f} dB ({m['baseline']['psnr_frame']:.2f} dB); "
                     f"worst frame's region {m['min_psnr_region']:.2f} dB")
        split = comp.get("error_split")
        if split:
            lines.append("  squared error by region (share, RMS levels): " + "; ".join(
                f"{k} {v['share']:.0%}, {v['rms_levels']:.2f}" for k, v in split.items() if v["rms_levels"] is not None))
    return lines
