"""The one place that chains the stages: scene -> prepared maps -> estimate -> re-light -> probes -> shade -> composite.

The CLI (and later the viewer) call this module; no stage reaches into
another's internals.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import sys
from dataclasses import replace
from datetime import timedelta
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
from .stabilize import Registration, Stabilizer
from .validate import InputError

STILLS_FPS = 8.0   # composite.mp4 frame rate for a sequence of stills

CSV_COLUMNS = ["frame", "time", "sun_azimuth_deg", "sun_elevation_deg", "ambient_r", "ambient_g", "ambient_b",
               "direct_r", "direct_g", "direct_b", "status"]
EXTRA_COLUMNS = ["samples_lit", "samples_shadow", "rejected_saturation", "rejected_penumbra", "penumbra_pixels",
                 "rejected_difference", "rejected_region", "difference_bypassed", "rejected_outliers", "residual", "updated", "test_deviation_lit",
                 "test_deviation_shadow", "sun_update", "exposure_stops", "recon_mean_levels",
                 "recon_std_levels", "shift_x_px", "shift_y_px", "advice"]


def _read_still(scene: Scene, fr) -> tuple[NDArray | None, str | None]:
    from .io.images import read_ldr_codes

    try:
        codes = read_ldr_codes(fr.file)
        if codes.shape[:2] != (scene.camera.camera.height, scene.camera.camera.width):
            raise ValueError(f"size {codes.shape[1]}x{codes.shape[0]}")
        return codes, None
    except Exception as exc:  # any decoder failure is the frame's problem, not the run's
        return None, f"{fr.file.name}: {exc}"


def iter_frame_codes(scene: Scene) -> Iterator[tuple[Any, NDArray | None, str | None]]:
    """Each frame with its code values (or None and the reason when it cannot be read)."""
    frames = scene.frames.frames
    if scene.frames.video is None:
        for fr in frames:
            yield (fr, *_read_still(scene, fr))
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


class FrameReader:
    """Frames by index, for the viewer: stills read on demand, a video decoded forward
    (and opened again to go back); the last ``keep`` frames are kept."""

    def __init__(self, scene: Scene, *, keep: int = 16):
        self.scene = scene
        self.keep = keep
        self._cache: dict[int, tuple[NDArray | None, str | None]] = {}
        self._stream: Iterator | None = None
        self._next = 0

    def __len__(self) -> int:
        return len(self.scene.frames.frames)

    def read(self, index: int) -> tuple[NDArray | None, str | None]:
        """Code values (H, W, 3) float32 in [0, 1] of frame ``index``, or None and why not."""
        if index in self._cache:
            return self._cache[index]
        if self.scene.frames.video is None:
            got = _read_still(self.scene, self.scene.frames.frames[index])
        else:
            if self._stream is None or index < self._next:
                self._stream, self._next = iter_frame_codes(self.scene), 0
            while True:
                _, codes, error = next(self._stream)
                self._next += 1
                if self._next - 1 == index:
                    got = (codes, error)
                    break
        self._cache[index] = got
        while len(self._cache) > self.keep:
            self._cache.pop(next(iter(self._cache)))
        return got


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
                   caster: RayCaster | None = None, options=None, light: LightModel | None = None) -> Estimator:
    """An estimator for the scene; ``light`` is reused when it is of the options' model."""
    opts = options or scene.estimation
    if model is not None:
        opts = replace(opts, model=model)
    if light is None or light.model != opts.model:
        caster = caster or RayCaster(scene.mesh.vertices, scene.mesh.faces)
        pixel_angle = {"camera": 1.0 / scene.camera.camera.fx, "envmap": np.pi / scene.envmap.height}
        light = LightModel(prep, caster, model=opts.model, bounces=scene.prepare.bounces, pixel_angle=pixel_angle)
    sky_capture = light.capture_sky_irradiance()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(sky_capture > 0, prep.sun_irradiance / sky_capture, 5.0)
    cam_albedo = albedo if albedo is not None else prep.camera.albedo
    return Estimator(light, cam_albedo, scene.camera.diffuse_mask, scene.camera.tone_curve, opts,
                     initial_ratio=ratio, seed=scene.prepare.seed)


def frame_row(frame, sun_dir, rec) -> dict[str, Any]:
    """One `estimates.csv` row (SPEC §6 columns, then the extras) of a frame's record."""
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


class Runner:
    """The stages chained for one scene: prepared cache, estimator, probes, compositor, re-lighter.

    Everything the sun does not change is built once here; :meth:`process`
    estimates a frame, refreshes the sun-dependent parts when the estimator
    has moved its sun (more than ``sun_tolerance_deg``) and composites.

    Parameters
    ----------
    scene : Scene
    composite : bool
        Build the probes and the compositor (the objects of ``[[objects]]``).
    overrides : dict, optional
        Object index -> ``position`` / ``rotation_deg`` / ``scale`` replacing the bundle's.
    """

    def __init__(self, scene: Scene, *, cache_dir: Path | None = None, model: str | None = None,
                 albedo: NDArray | None = None, options=None, progress: bool = True, composite: bool = True,
                 overrides: dict | None = None):
        self.scene = scene
        self.steps = Steps(enabled=progress)
        self.prep, _ = prepare(scene, cache_dir=cache_dir, progress=progress)
        self.caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
        self._albedo = albedo
        self.estimator = make_estimator(scene, self.prep, model=model, albedo=albedo, caster=self.caster,
                                        options=options)
        self.light = self.estimator.model
        self.suns = frame_suns(scene)                 # (N, 3) the sun at each frame
        self.light.anticipate(self.suns)              # the sky weight from a small basis of their skies
        self.stabilizer = make_stabilizer(scene, self.prep)
        self.placement_warnings: list[str] = []
        self.compositor = None
        self.probes = None
        self.placed = None
        self.overrides = overrides
        self._relighter = None
        if composite and scene.objects:
            self.place(overrides)

    def set_options(self, options) -> None:
        """New ``[estimation]`` options: a fresh estimator (no memory of earlier frames); a
        change of light model also rebuilds the probes' and compositor's light."""
        old = self.light
        self.estimator = make_estimator(self.scene, self.prep, albedo=self._albedo, caster=self.caster,
                                        options=options, light=old)
        self.light = self.estimator.model
        if self.light is not old:
            self.light.anticipate(self.suns)
            self._relighter = None
            if self.compositor is not None:
                self.place(self.overrides)

    def place(self, overrides: dict | None = None) -> None:
        """(Re)build the probes and the compositor for the objects at their (overridden) placement."""
        from .probes import Probes, build_grid, default_bounds, default_spacing, gather_probes
        from .shade import Compositor, place_objects, placement_warnings, unseen_object_warnings

        scene = self.scene
        self.overrides = overrides
        self.placed = place_objects(scene.objects, overrides)
        given = scene.probes.get("bounds")
        bounds = given if given is not None else default_bounds(self.placed.bounds)
        spacing = scene.probes.get("spacing_m") or default_spacing(bounds)
        self.placement_warnings = placement_warnings(self.placed, self.caster, given)
        with self.steps.step("irradiance probes"):
            grid = build_grid(bounds, spacing, self.caster)
            transfer = gather_probes(self.caster, grid.positions, self.prep.nodes,
                                     face_normals=scene.mesh.face_normals())
            self.probes = Probes(grid, transfer)
        with self.steps.step("objects: pixels, occlusion"):
            self.compositor = Compositor(scene.camera.camera, self.light, self.caster, self.placed, self.probes,
                                         seed=scene.prepare.seed)
        self.placement_warnings += unseen_object_warnings(self.placed, scene.camera.camera, self.compositor.coverage)
        if self.estimator.terms is not None:
            self.compositor.update_sun(self.estimator.terms_sun, self.estimator.terms)

    @property
    def warnings(self) -> list[str]:
        """prepare's checks of the capture, then the objects' placement (for stderr and the viewer)."""
        return list(self.prep.info.get("warnings", [])) + self.placement_warnings

    @property
    def relighter(self):
        """The panorama re-lighter (built on first use: only display and export need it)."""
        if self._relighter is None:
            from .prepare import replace_sun
            from .relight import Relighter

            env = self.scene.envmap
            radiance, _, _ = replace_sun(env.radiance, ~self.prep.envmap.surface, self.prep.sun_dir_capture,
                                         heading_deg=env.heading_deg)
            self._relighter = Relighter(self.light, radiance, heading_deg=env.heading_deg)
        return self._relighter

    def process(self, frame, codes: NDArray | None, sun: NDArray, *, error: str | None = None,
                reconstruction: bool = True) -> tuple[dict, NDArray | None]:
        """Estimate one frame and composite the objects into it: (record, composite codes or None)."""
        est = self.estimator
        aligned, reg = stabilized(self.stabilizer, codes)
        rec = est.process(aligned, sun, exposure_stops=frame.exposure_stops, error=error)
        rec["exposure_stops"] = frame.exposure_stops if frame.exposure_stops is not None else np.nan
        _record_shift(rec, reg)
        good = codes is not None and rec["status"] != "unreadable" and bool(np.all(np.isfinite(rec["ambient"])))
        if reconstruction and good:
            m, s, _ = est.reconstruction_levels(aligned, rec["ambient"], rec["direct"], frame.exposure_stops)
            rec["recon_mean_levels"], rec["recon_std_levels"] = m, s
        else:
            rec["recon_mean_levels"] = rec["recon_std_levels"] = np.nan
        if not good:
            return rec, None
        return rec, self.composite(codes, rec["ambient"], rec["direct"], aligned=aligned, registration=reg)

    def composite(self, codes: NDArray, ambient: NDArray, direct: NDArray, *, aligned: NDArray | None = None,
                  registration: Registration | None = None) -> NDArray:
        """The frame with the objects in for a given light (the frame itself when there are none).

        With ``[camera] stabilize``, the objects are composited in the reference view, with the
        compositor's pixels moved there exactly, and what changed is moved back onto ``codes``;
        ``aligned`` and ``registration`` are the frame's :func:`stabilized` when already at hand."""
        comp = self.compositor
        if comp is None:
            return codes
        if self.stabilizer is not None and registration is None:
            aligned, registration = stabilized(self.stabilizer, codes)
        est = self.estimator          # its update_sun (every frame, before this) holds the camera's terms
        if comp.sun_dir is None or not np.array_equal(comp.sun_dir, est.terms_sun):
            comp.update_sun(est.terms_sun, est.terms)
        transfer = self.scene.camera.tone_curve
        if registration is None:
            return comp.composite(codes, ambient, direct, transfer)
        stab = self.stabilizer
        box = stab.box(comp.touched, registration)
        stab.refine(aligned, codes, registration, box)
        out = comp.composite(aligned, ambient, direct, transfer)
        return stab.to_frame(codes, out, aligned, registration, box, comp.touched)


def sun_at(scene: Scene, times) -> NDArray[np.float64]:
    """(N, 3) ENU unit vectors towards the sun at the scene's site for ``times``."""
    return sun_direction(list(times), scene.site.latitude, scene.site.longitude, scene.site.elevation_m)


def frame_suns(scene: Scene) -> NDArray[np.float64]:
    """(N, 3) sun direction at each frame's timestamp."""
    return sun_at(scene, [f.time for f in scene.frames.frames])


def sun_path(scene: Scene, time, *, step_minutes: float = 10.0) -> NDArray[np.float64]:
    """(M, 3) sun directions above the horizon over the (local) day of ``time``, in time order."""
    start = time.replace(hour=0, minute=0, second=0, microsecond=0)
    n = int(24 * 60 / step_minutes) + 1
    suns = sun_at(scene, [start + timedelta(minutes=step_minutes * k) for k in range(n)])
    return suns[suns[:, 2] > 0]


def iter_estimates(scene: Scene, estimator: Estimator, suns: NDArray | None = None,
                   stabilizer: Stabilizer | None = None) -> Iterator[dict]:
    """The rows (``estimates.csv`` columns) of every frame, estimated in order; writes nothing.
    ``suns``: the frames' sun directions when already known (:func:`frame_suns`); ``stabilizer``:
    the run's, when ``[camera] stabilize`` is on."""
    suns = frame_suns(scene) if suns is None else suns
    for frame, codes, error in iter_frame_codes(scene):
        aligned, reg = stabilized(stabilizer, codes)
        rec = estimator.process(aligned, suns[frame.index], exposure_stops=frame.exposure_stops, error=error)
        _record_shift(rec, reg)
        yield frame_row(frame, suns[frame.index], rec)


def make_stabilizer(scene: Scene, prep: Prepared) -> Stabilizer | None:
    """The frame stabiliser of ``[camera] stabilize`` (None when off): the first frame is the reference."""
    if not scene.camera.stabilize:
        return None
    first = scene.frames.frames[0]
    codes, error = _read_still(scene, first) if scene.frames.video is None else next(
        (c, e) for _, c, e in iter_frame_codes(scene))
    if codes is None:
        raise InputError(first.file or scene.frames.video, "camera.stabilize",
                         f"the first frame, the stabiliser's reference, cannot be read ({error})")
    return Stabilizer(codes, surface=prep.camera.surface)


def replace_camera_flags(scene: Scene, **flags) -> Scene:
    """The scene with ``[camera]`` ``stabilize`` / ``refine_pose`` set otherwise (the scene is not changed)."""
    return replace(scene, camera=replace(scene.camera, **flags))


def stabilized(stabilizer: Stabilizer | None, codes: NDArray | None) -> tuple[NDArray | None, Registration | None]:
    """The frame in the reference view (moved by whole pixels) and its registration; the frame
    itself and None when off."""
    if stabilizer is None or codes is None:
        return codes, None
    reg = stabilizer.register(codes)
    return stabilizer.to_reference(codes, reg), reg


def _record_shift(rec: dict, reg: Registration | None) -> None:
    rec["shift_x_px"], rec["shift_y_px"] = (float(reg.shift[0]), float(reg.shift[1])) if reg is not None \
        else (np.nan, np.nan)


def _resume_rows(est: Estimator, out_dir: Path, n_frames: int) -> list[dict]:
    """Rows already in ``out_dir/estimates.jsonl``; the estimator continues from the last of them."""
    rows = [r for r in read_estimates(out_dir) if r["frame"] < n_frames]
    if rows:
        last = rows[-1]
        stops = last.get("exposure_stops")
        scale = 2.0 ** stops if isinstance(stops, (int, float)) and not math.isnan(stops) else 1.0
        pa, pd = (x / scale for x in _light_of(last))
        if np.all(np.isfinite(pa)):
            est.state.ambient, est.state.direct = pa, pd
            with np.errstate(divide="ignore", invalid="ignore"):
                r = pd / pa
            est.state.ratio = np.where(np.isfinite(r), r, est.state.ratio)
    return rows


def _light_of(row: dict) -> tuple[NDArray, NDArray]:
    return (np.array([row[f"ambient_{c}"] for c in "rgb"], float),
            np.array([row[f"direct_{c}"] for c in "rgb"], float))


def composite_path(out_dir: Path, index: int) -> Path:
    """``DIR/composite/NNNN.png`` (SPEC §7.5)."""
    return Path(out_dir) / "composite" / f"{index:04d}.png"


def run_sequence(scene: Scene, out_dir: Path, *, composite: bool, save_frames: bool = False,
                 cache_dir: Path | None = None, model: str | None = None, albedo_path: str | Path | None = None,
                 options=None, progress: bool = True, resume: bool = False, reconstruction: bool = True,
                 runner: Runner | None = None) -> list[dict]:
    """Estimate (and with ``composite`` re-light, shade and composite) every frame of a scene.

    Writes under ``out_dir``: ``estimates.csv``, ``.jsonl`` (appended per
    frame), ``.png``; with ``composite`` also ``composite.mp4`` and with
    ``save_frames`` ``composite/NNNN.png``. With ``resume``, frames already
    in ``estimates.jsonl`` keep their estimates (their composites are redone
    from them, not re-estimated) and the estimator continues from the last.
    An interrupted run (Ctrl-C) still closes a valid MP4 of the frames done.
    """
    from .io.images import write_png
    from .report import plot_estimates

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    albedo = load_albedo_override(scene, albedo_path) if albedo_path else None   # bad input first
    if runner is None:
        runner = Runner(scene, cache_dir=cache_dir, model=model, albedo=albedo, options=options,
                        progress=progress, composite=composite)
    for w in runner.warnings:
        print(f"warning: {w}", file=sys.stderr)
    est = runner.estimator
    frames = scene.frames.frames
    suns = runner.suns
    rows: list[dict] = []
    if resume and (out_dir / "estimates.jsonl").is_file():
        rows = _resume_rows(est, out_dir, len(frames))
    done = {r["frame"]: r for r in rows}
    steps = Steps(enabled=progress)
    jsonl = out_dir / "estimates.jsonl"
    fps = scene.frames.fps or STILLS_FPS
    writer = None
    if composite:
        from .io.video import VideoWriter

        writer = VideoWriter(out_dir / "composite.mp4", fps)
    last_frame: NDArray | None = None
    label = "estimate, shade, composite" if composite else "estimate frames"
    try:
        with contextlib.ExitStack() as stack:
            if writer is not None:
                stack.enter_context(writer)
            advance = stack.enter_context(steps.step(label, total=len(frames)))
            live = stack.enter_context(open(jsonl, "a" if rows else "w"))   # appended per frame: an interrupted run keeps its frames
            for frame, codes, error in iter_frame_codes(scene):
                sun = suns[frame.index]
                if frame.index in done:
                    out_codes = None
                    if composite and codes is not None:
                        est.update_sun(sun)
                        pa, pd = _light_of(done[frame.index])
                        if np.all(np.isfinite(pa)):
                            out_codes = runner.composite(codes, pa, pd)
                else:
                    rec, out_codes = runner.process(frame, codes, sun, error=error, reconstruction=reconstruction)
                    row = frame_row(frame, sun, rec)
                    rows.append(row)
                    live.write(json.dumps(_jsonable(row)) + "\n")
                    live.flush()
                if composite:
                    if out_codes is None:     # unreadable: hold the last good frame (black before any)
                        out_codes = last_frame if last_frame is not None else \
                            np.zeros((scene.camera.camera.height, scene.camera.camera.width, 3), np.float32)
                    elif save_frames:
                        write_png(composite_path(out_dir, frame.index), out_codes)
                    writer.write(out_codes)
                    last_frame = out_codes
                advance(1)
    except KeyboardInterrupt:
        rows.sort(key=lambda r: r["frame"])
        write_estimates(rows, out_dir)          # the frames done stay valid; --resume goes on from them
        raise
    rows.sort(key=lambda r: r["frame"])
    write_estimates(rows, out_dir)
    plot_estimates(rows, out_dir / "estimates.png", title=f"{scene.root.name}: {est.opts.model} model")
    return rows


def run_estimate(scene: Scene, out_dir: Path, **kwargs) -> list[dict]:
    """``sunlit estimate``: ``Pa``, ``Pd`` per frame into ``estimates.csv``, ``.jsonl``, ``.png``."""
    return run_sequence(scene, out_dir, composite=False, **kwargs)


def run_run(scene: Scene, out_dir: Path, **kwargs) -> list[dict]:
    """``sunlit run``: estimates plus ``composite.mp4`` (and ``composite/NNNN.png`` with ``save_frames``)."""
    return run_sequence(scene, out_dir, composite=True, **kwargs)
