"""The one place that chains the stages: scene -> prepared maps -> per-frame estimate.

The CLI (and later the viewer) call this module; no stage reaches into
another's internals.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from .conventions import vector_to_azimuth_elevation
from .estimate import Estimator
from .geometry import RayCaster
from .lighting import LightModel
from .prepare import Prepared, prepare
from .progress import Steps
from .scene import Scene
from .solar import sun_direction
from .validate import InputError

CSV_COLUMNS = ["frame", "time", "sun_azimuth_deg", "sun_elevation_deg", "ambient_r", "ambient_g", "ambient_b",
               "direct_r", "direct_g", "direct_b", "status"]
EXTRA_COLUMNS = ["samples_lit", "samples_shadow", "rejected_saturation", "rejected_penumbra", "penumbra_pixels",
                 "rejected_difference", "rejected_region", "difference_bypassed", "rejected_outliers", "residual", "updated", "test_deviation_lit",
                 "test_deviation_shadow", "sun_update", "exposure_stops", "recon_mean_levels",
                 "recon_std_levels", "advice"]


def iter_frame_codes(scene: Scene) -> Iterator[tuple[Any, NDArray | None, str | None]]:
    """Each frame with its code values (or None and the reason when it cannot be read)."""
    from .io.images import read_ldr_codes

    frames = scene.frames.frames
    if scene.frames.video is None:
        for fr in frames:
            try:
                codes = read_ldr_codes(fr.file)
                if codes.shape[:2] != (scene.camera.camera.height, scene.camera.camera.width):
                    raise ValueError(f"size {codes.shape[1]}x{codes.shape[0]}")
                yield fr, codes, None
            except Exception as exc:  # any decoder failure is the frame's problem, not the run's
                yield fr, None, f"{fr.file.name}: {exc}"
        return
    from .io.video import iter_video_codes

    decoded = iter_video_codes(scene.frames.video)
    for fr in frames:
        try:
            yield fr, next(decoded), None
        except StopIteration:
            yield fr, None, "video ended early"
        except Exception as exc:
            yield fr, None, str(exc)


def load_albedo_override(scene: Scene, path: str | Path) -> NDArray[np.float32]:
    """A camera albedo map from an EXR (e.g. a fixture's ``truth/camera_albedo.exr``)."""
    from .io.images import read_hdr

    p = Path(path)
    if not p.is_absolute():
        p = scene.root / p if (scene.root / p).exists() else p
    if not p.is_file():
        raise InputError(p, "--albedo", "file not found")
    img = read_hdr(p)
    cam = scene.camera.camera
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(p, "--albedo", f"map is {img.shape[1]}x{img.shape[0]}, camera is {cam.width}x{cam.height}")
    return img


def make_estimator(scene: Scene, prep: Prepared, *, model: str | None = None, albedo: NDArray | None = None,
                   caster: RayCaster | None = None, options=None) -> Estimator:
    opts = options or scene.estimation
    if model is not None:
        opts = replace(opts, model=model)
    caster = caster or RayCaster(scene.mesh.vertices, scene.mesh.faces)
    pixel_angle = {"camera": 1.0 / scene.camera.camera.fx, "envmap": np.pi / scene.envmap.height}
    light = LightModel(prep, caster, model=opts.model, bounces=scene.prepare.bounces, pixel_angle=pixel_angle)
    sky_capture = light.capture_sky_irradiance()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(sky_capture > 0, prep.sun_irradiance / sky_capture, 5.0)
    cam_albedo = albedo if albedo is not None else prep.camera.albedo
    return Estimator(light, cam_albedo, scene.camera.diffuse_mask, scene.camera.transfer, opts,
                     initial_ratio=ratio, seed=scene.prepare.seed)


def _row(frame, sun_dir, rec) -> dict[str, Any]:
    az, el = vector_to_azimuth_elevation(sun_dir)
    row = {"frame": frame.index, "time": frame.time.isoformat(), "sun_azimuth_deg": float(az),
           "sun_elevation_deg": float(el)}
    for k, ch in enumerate("rgb"):
        row[f"ambient_{ch}"] = float(rec["ambient"][k])
        row[f"direct_{ch}"] = float(rec["direct"][k])
    row["status"] = rec["status"]
    for key in EXTRA_COLUMNS:
        value = rec.get(key)
        row[key] = value.item() if isinstance(value, np.generic) else value
    return row


def _fmt(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def write_estimates(rows: list[dict], out_dir: Path) -> None:
    """``estimates.csv`` (SPEC §6 columns first) and ``estimates.jsonl``, atomically."""
    from .io.atomic import write_text

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    cols = CSV_COLUMNS + EXTRA_COLUMNS
    writer.writerow(cols)
    for r in rows:
        writer.writerow([_fmt(r.get(c)) for c in cols])
    write_text(out_dir / "estimates.csv", buf.getvalue())
    write_text(out_dir / "estimates.jsonl", "".join(json.dumps(_jsonable(r)) + "\n" for r in rows))


def _jsonable(row: dict) -> dict:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}


def read_estimates(out_dir: Path) -> list[dict]:
    """Rows of ``estimates.jsonl`` (NaN restored where JSON holds null)."""
    rows = []
    path = out_dir / "estimates.jsonl"
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            rows.append({k: (np.nan if v is None and k not in ("advice",) else v) for k, v in r.items()})
    return rows


def run_estimate(scene: Scene, out_dir: Path, *, cache_dir: Path | None = None, model: str | None = None,
                 albedo_path: str | Path | None = None, options=None, progress: bool = True,
                 resume: bool = False, reconstruction: bool = True) -> list[dict]:
    """Estimate ``Pa``, ``Pd`` for every frame; write ``estimates.csv``, ``.jsonl`` and ``.png`` under ``out_dir``.

    With ``resume``, frames already in ``out_dir/estimates.jsonl`` are kept and
    the estimator continues from the last of them.
    """
    from .report import plot_estimates

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    albedo = load_albedo_override(scene, albedo_path) if albedo_path else None   # bad input first
    prep, _ = prepare(scene, cache_dir=cache_dir, progress=progress)
    est = make_estimator(scene, prep, model=model, albedo=albedo, options=options)
    frames = scene.frames.frames
    suns = sun_direction([f.time for f in frames], scene.site.latitude, scene.site.longitude,
                         scene.site.elevation_m)
    rows: list[dict] = []
    if resume and (out_dir / "estimates.jsonl").is_file():
        rows = [r for r in read_estimates(out_dir) if r["frame"] < len(frames)]
        if rows:
            last = rows[-1]
            scale = 2.0 ** last["exposure_stops"] if last.get("exposure_stops") not in (None, "") and \
                not (isinstance(last["exposure_stops"], float) and math.isnan(last["exposure_stops"])) else 1.0
            pa = np.array([last[f"ambient_{c}"] for c in "rgb"], float) / scale
            pd = np.array([last[f"direct_{c}"] for c in "rgb"], float) / scale
            if np.all(np.isfinite(pa)):
                est.state.ambient, est.state.direct = pa, pd
                with np.errstate(divide="ignore", invalid="ignore"):
                    r = pd / pa
                est.state.ratio = np.where(np.isfinite(r), r, est.state.ratio)
    done = {r["frame"] for r in rows}
    steps = Steps(enabled=progress)
    jsonl = out_dir / "estimates.jsonl"
    with steps.step("estimate frames", total=len(frames)) as advance:
        with open(jsonl, "a" if rows else "w") as live:   # appended per frame: an interrupted run keeps its frames
            for frame, codes, error in iter_frame_codes(scene):
                if frame.index in done:
                    advance(1)
                    continue
                sun = suns[frame.index]
                rec = est.process(codes, sun, exposure_stops=frame.exposure_stops, error=error)
                rec["exposure_stops"] = frame.exposure_stops if frame.exposure_stops is not None else np.nan
                if reconstruction and codes is not None and rec["status"] != "unreadable" \
                        and np.all(np.isfinite(rec["ambient"])):
                    m, s, _ = est.reconstruction_levels(codes, rec["ambient"], rec["direct"], frame.exposure_stops)
                    rec["recon_mean_levels"], rec["recon_std_levels"] = m, s
                else:
                    rec["recon_mean_levels"] = rec["recon_std_levels"] = np.nan
                row = _row(frame, sun, rec)
                rows.append(row)
                live.write(json.dumps(_jsonable(row)) + "\n")
                live.flush()
                advance(1)
    rows.sort(key=lambda r: r["frame"])
    write_estimates(rows, out_dir)
    plot_estimates(rows, out_dir / "estimates.png", title=f"{scene.root.name}: {est.opts.model} model")
    return rows
