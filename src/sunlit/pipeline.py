"""The one place that chains the stages: scene -> prepared maps -> estimate -> re-light -> probes -> shade -> composite.

The CLI, the viewer and the benchmarks call this module; no stage reaches
into another's internals. Per sun move (more than ``sun_tolerance_deg``) the
:class:`SunTracker` builds one :class:`~sunlit.lighting.SunState`, and each
stage takes what it needs from it.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import sys
from dataclasses import dataclass, replace
from functools import cached_property
from datetime import datetime, timedelta
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np
from numpy.typing import NDArray

from .estimate import Estimator, FrameEstimate
from .estimate.samples import SamplePool
from .estimate.record import jsonable, read_estimates, write_estimates
from .geometry import RayCaster
from .io.frames import FrameReader, FrameSource
from .io.images import read_hdr, write_png
from .io.video import VideoWriter
from .lighting import LightModel, SunState
from .objects_cache import load_traced, objects_key, save_traced
from .prepare import Prepared, adopt, cache_key, default_cache_dir, prepare, replace_sun
from .probes import Probes, build_grid, default_bounds, default_spacing, gather_probes
from .progress import Steps
from .relight import Relighter
from .report import found_lines, plot_estimates
from .scene import EstimationOptions, Frame, Scene
from .shade import CONTACT_REACH, Compositor, place_objects, placement_warnings, unseen_object_warnings
from .solar import sun_direction
from .stabilize import Registration, Stabilizer
from .tolerances import tol
from .validate import InputError

STILLS_FPS = 8.0   # composite.mp4 frame rate for a sequence of stills

__all__ = ["Runner", "StagedSun", "SunTracker", "angle_deg", "frame_source", "FrameReader", "make_light", "make_estimator",
           "make_stabilizer", "iter_estimates", "read_estimates", "write_estimates", "run_sequence",
           "run_estimate", "run_run", "sun_at", "frame_suns", "sun_path", "composite_path",
           "replace_camera_flags", "load_albedo_override", "stabilized"]


def frame_source(scene: Scene) -> FrameSource:
    """The scene's frames as the camera's code values (the one frame reader)."""
    cam = scene.camera.camera
    return FrameSource(scene.frames, scene.camera.tone_curve, (cam.width, cam.height))


def frame_reader(scene: Scene, *, keep: int = 16) -> FrameReader:
    """Frames by index, for the viewer (the last ``keep`` kept)."""
    return FrameReader(frame_source(scene), keep=keep)


def angle_deg(a: NDArray, b: NDArray) -> float:
    """Degrees between two unit vectors (in plain floats: per frame, numpy's overhead on 3 numbers shows)."""
    cos = sum(x * y for x, y in zip(np.asarray(a).tolist(), np.asarray(b).tolist()))
    return math.degrees(math.acos(min(max(cos, -1.0), 1.0)))


class SunTracker:
    """The sun state of the frames (SPEC §6.2): a new :class:`SunState` whenever the sun has
    moved more than ``tolerance_deg`` from the last one's, the same object otherwise.

    Parameters
    ----------
    light : LightModel
    tolerance_deg : float
    nodes : bool
        Whether the states carry the nodes' and ground's radiance (the probes and the
        compositor need them; an estimate alone does not).
    """

    def __init__(self, light: LightModel, tolerance_deg: float, *, nodes: bool = True):
        self.light = light
        self.tolerance_deg = tolerance_deg
        self.nodes = nodes
        self.state: SunState | None = None

    def at(self, sun_dir: NDArray, *, force: bool = False) -> SunState:
        """The state for a frame whose sun is ``sun_dir`` (a fresh one with ``force``)."""
        sun_dir = np.asarray(sun_dir, np.float64)
        if not force and self.state is not None and angle_deg(sun_dir, self.state.sun_dir) <= self.tolerance_deg:
            return self.state
        self.state = self.light.sun_state(sun_dir, nodes=self.nodes)
        return self.state


def load_albedo_override(scene: Scene, path: str | Path) -> NDArray[np.float32]:
    """A camera albedo map from an EXR (e.g. a fixture's ``truth/camera_albedo.exr``)."""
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


def make_light(scene: Scene, prep: Prepared, caster: RayCaster, model: str) -> LightModel:
    """The light model of ``model`` (``"gi"``, ``"thesis"``) for the scene."""
    pixel_angle = {"camera": 1.0 / scene.camera.camera.fx, "envmap": np.pi / scene.envmap.height}
    return LightModel(prep, caster, model=model, bounces=scene.prepare.bounces, pixel_angle=pixel_angle)


def make_estimator(scene: Scene, prep: Prepared, light: LightModel, *, albedo: NDArray | None = None,
                   options: EstimationOptions | None = None) -> Estimator:
    """An estimator for the scene, starting from the capture's ``Pd/Pa``."""
    opts = options or scene.estimation
    cam_albedo = albedo if albedo is not None else prep.camera.albedo
    return Estimator(prep.camera, cam_albedo, scene.camera.diffuse_mask, scene.camera.tone_curve, opts,
                     initial_ratio=light.capture_ratio(), seed=scene.prepare.seed)


@dataclass(frozen=True)
class StagedSun:
    """A sun move's new state for every stage (:meth:`Runner.stage_sun`): the :class:`SunState`, the
    estimator's sample pool, and (with objects) the probes and compositor holding it."""

    state: SunState
    pool: SamplePool
    probes: Probes | None
    compositor: Compositor | None


class Runner:
    """The stages chained for one scene: prepared cache, light model, estimator, probes,
    compositor, re-lighter, stabiliser.

    Everything the sun does not change is built once here; :meth:`process`
    takes the frame's :class:`SunState` from the :class:`SunTracker` (a new one
    on a sun move), hands it to the estimator and, when it is new, to the
    probes and the compositor, then composites.

    Parameters
    ----------
    scene : Scene
    composite : bool
        Build the probes and the compositor (the objects of ``[[objects]]``).
    overrides : dict, optional
        Object index -> ``position`` / ``rotation_deg`` / ``scale`` replacing the bundle's.
    """

    def __init__(self, scene: Scene, *, cache_dir: Path | None = None, model: str | None = None,
                 albedo: NDArray | None = None, options: EstimationOptions | None = None, progress: bool = True,
                 composite: bool = True, overrides: dict | None = None, prepared: Prepared | None = None):
        self.scene = scene
        self.steps = Steps(enabled=progress)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(scene)
        self.caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
        if prepared is not None:                  # made elsewhere (a batch's object store): this scene's
            adopt(scene, prepared)
            self.prep = prepared
        else:
            self.prep, _ = prepare(scene, cache_dir=cache_dir, progress=progress, caster=self.caster)
        self._albedo = albedo
        self.options = options or scene.estimation
        if model is not None:
            self.options = replace(self.options, model=model)
        self.suns = frame_suns(scene)                 # (N, 3) the sun at each frame
        self.light = self._light(self.options.model)
        self.estimator = make_estimator(scene, self.prep, self.light, albedo=albedo, options=self.options)
        self.sun = SunTracker(self.light, self.options.sun_tolerance_deg, nodes=composite and bool(scene.objects))
        self.stabilizer = make_stabilizer(scene, self.prep, self.light)
        self.placement_warnings: list[str] = []
        self.compositor: Compositor | None = None
        self.probes: Probes | None = None
        self.placed = None
        self.overrides = overrides
        self._relighter: Relighter | None = None
        if composite and scene.objects:
            self.place(overrides)

    def _light(self, model: str) -> LightModel:
        light = make_light(self.scene, self.prep, self.caster, model)
        light.anticipate(self.suns)                   # the sky weight from a small basis of their skies
        return light

    def set_options(self, options: EstimationOptions) -> None:
        """New ``[estimation]`` options: a fresh estimator (no memory of earlier frames); a
        change of light model also rebuilds the probes' and compositor's light."""
        self.options = options
        if options.model != self.light.model:
            self.light = self._light(options.model)
            self._relighter = None
        self.estimator = make_estimator(self.scene, self.prep, self.light, albedo=self._albedo, options=options)
        self.sun = SunTracker(self.light, options.sun_tolerance_deg, nodes=self.sun.nodes)

    def place(self, overrides: dict | None = None) -> None:
        """(Re)build the probes and the compositor for the objects at their (overridden) placement."""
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
        key = objects_key(self._prepare_key, self.placed, grid, scene.camera.camera, scene.prepare.seed,
                          CONTACT_REACH)
        traced = load_traced(self.cache_dir, key)
        with self.steps.step("objects: pixels, occlusion" + (" (cached rays)" if traced is not None else "")):
            self.compositor = Compositor(scene.camera.camera, self.prep.camera, self.prep.nodes, self.caster,
                                         self.placed, self.probes, capture_ratio=self.light.capture_ratio(),
                                         node_albedo=self.prep.node_albedo, seed=scene.prepare.seed,
                                         grain=scene.composite.grain, traced=traced)
        if traced is None and overrides is None:     # the bundle's own placement: the next run reads it
            with contextlib.suppress(OSError):         # a read-only cache (a shared, prepared site) is only read
                save_traced(self.cache_dir, key, self.compositor.traced)
        self.placement_warnings += unseen_object_warnings(self.placed, scene.camera.camera, self.compositor.coverage)
        self.sun.nodes = True

    @cached_property
    def _prepare_key(self) -> str:
        """The prepare cache's key (it hashes the mesh and panorama files: once, not at every placement)."""
        return cache_key(self.scene)

    @property
    def warnings(self) -> list[str]:
        """prepare's checks of the capture, then the objects' placement (for stderr and the viewer)."""
        return list(self.prep.info.get("warnings", [])) + self.placement_warnings

    @property
    def relighter(self) -> Relighter:
        """The panorama re-lighter (built on first use: only display and export need it)."""
        if self._relighter is None:
            env = self.scene.envmap
            radiance, _, _ = replace_sun(env.radiance, ~self.prep.envmap.surface, self.prep.sun_dir_capture,
                                         heading_deg=env.heading_deg)
            self._relighter = Relighter(self.light, self.prep, radiance, heading_deg=env.heading_deg)
        return self._relighter

    def relit_panorama(self, sun_dir: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float32]:
        """The panorama re-lit for a frame's sun and light (camera units), (H, 2H, 3)."""
        state = self.sun.at(sun_dir)
        rl = self.relighter
        if rl.sun_dir is None or not np.array_equal(rl.sun_dir, state.sun_dir):
            rl.update_sun(state)
        return rl.relight(ambient, direct)

    def sun_state(self, sun_dir: NDArray) -> SunState:
        """The frame's sun state; every stage holding an older one takes it (probes first: the
        compositor reads their sets)."""
        state = self.sun.at(sun_dir)
        comp = self.compositor
        if comp is not None and comp.sun_dir is not state.sun_dir:     # a new state, or a new compositor (None)
            if state.nodes is None:                  # objects placed after the state was made
                state = self.sun.at(sun_dir, force=True)
            self.probes.update_sun(state)
            comp.update_sun(state)
        return state

    def stage_sun(self, sun_dir: NDArray) -> StagedSun:
        """Everything a sun move to ``sun_dir`` changes, built beside the stages in use and not yet
        theirs (a live run builds it in a thread while frames flow; :meth:`take_sun` swaps it in).

        The estimator's sample pool, the probes and the compositor are shallow copies given the new
        state: their ``update_sun`` only rebinds attributes, so the ones in use stay as they are."""
        state = self.light.sun_state(np.asarray(sun_dir, np.float64), nodes=self.sun.nodes)
        pool = copy.copy(self.estimator.samples)
        pool.update_sun(state.camera, self.options.penumbra_px)
        probes = comp = None
        if self.compositor is not None:
            probes = copy.copy(self.probes)
            probes.update_sun(state)
            comp = copy.copy(self.compositor)
            comp.probes = probes
            comp.update_sun(state)
        return StagedSun(state, pool, probes, comp)

    def take_sun(self, staged: StagedSun) -> None:
        """Make a :meth:`stage_sun` result the current sun state of every stage (a few assignments)."""
        self.sun.state = staged.state
        self.estimator.take_sun(staged.state, staged.pool)
        if staged.compositor is not None:
            self.probes, self.compositor = staged.probes, staged.compositor

    def process(self, frame: Frame, codes: NDArray | None, sun: NDArray, *, error: str | None = None,
                reconstruction: bool = True, composite: bool = True) -> tuple[FrameEstimate, NDArray | None]:
        """Estimate one frame and (with ``composite``) composite the objects into it: (estimate, composite
        codes, the frame's own without ``composite``, or None)."""
        est = self.estimator
        aligned, reg = stabilized(self.stabilizer, codes)
        state = self.sun.at(sun) if codes is not None else self.sun.state    # no sun work for an unreadable frame
        rec = est.process(aligned, state, exposure_stops=frame.exposure_stops, error=error, frame_index=frame.index)
        rec.exposure_stops = frame.exposure_stops if frame.exposure_stops is not None else np.nan
        _record_shift(rec, reg)
        good = codes is not None and rec.status != "unreadable" and bool(np.all(np.isfinite(rec.ambient)))
        if reconstruction and good:
            m, s, _ = est.reconstruction_levels(aligned, rec.ambient, rec.direct, frame.exposure_stops)
            rec.recon_mean_levels, rec.recon_std_levels = m, s
        else:
            rec.recon_mean_levels = rec.recon_std_levels = np.nan
        if not good or not composite:    # unreadable: nothing; no estimate yet: the frame as it is
            return rec, codes
        return rec, self.composite(codes, sun, rec.ambient, rec.direct, registration=reg,
                                   frame_index=frame.index)

    def composite(self, codes: NDArray, sun: NDArray, ambient: NDArray, direct: NDArray, *,
                  registration: Registration | None = None,
                  frame_index: int | None = None) -> NDArray:
        """The frame with the objects in for a given sun and light (the frame itself when there are none);
        ``frame_index`` seeds its grain, when on (:meth:`Compositor.composite`).

        With ``[camera] stabilize``, the compositor's layers (the objects, the shadow ratio) are made in
        the reference view and moved to where the scene is in the frame, over the frame's own pixels;
        ``registration`` is the frame's (:func:`stabilized`) when already at hand."""
        comp = self.compositor
        if comp is None:
            return codes
        if self.stabilizer is not None and registration is None:
            registration = self.stabilizer.register(codes)
        self.sun_state(sun)
        tone = self.scene.camera.tone_curve
        if registration is None:
            return comp.composite(codes, ambient, direct, tone, frame_index=frame_index)
        stab = self.stabilizer
        box = stab.box(comp.touched, registration)
        return comp.composite_moved(codes, ambient, direct, tone, lambda layers: stab.from_reference(
            layers, registration, box), box, frame_index=frame_index)


def sun_at(scene: Scene, times: Iterable[datetime]) -> NDArray[np.float64]:
    """(N, 3) ENU unit vectors towards the sun at the scene's site for ``times``."""
    return sun_direction(list(times), scene.site.latitude, scene.site.longitude, scene.site.elevation_m)


def frame_suns(scene: Scene) -> NDArray[np.float64]:
    """(N, 3) sun direction at each frame's timestamp."""
    return sun_at(scene, [f.time for f in scene.frames.frames])


def sun_path(scene: Scene, time: datetime, *, step_minutes: float = 10.0) -> NDArray[np.float64]:
    """(M, 3) sun directions above the horizon over the (local) day of ``time``, in time order."""
    start = time.replace(hour=0, minute=0, second=0, microsecond=0)
    n = int(24 * 60 / step_minutes) + 1
    suns = sun_at(scene, [start + timedelta(minutes=step_minutes * k) for k in range(n)])
    return suns[suns[:, 2] > 0]


def iter_estimates(scene: Scene, estimator: Estimator, sun: SunTracker, suns: NDArray | None = None,
                   stabilizer: Stabilizer | None = None) -> Iterator[dict]:
    """The rows (``estimates.csv`` columns) of every frame, estimated in order; writes nothing.
    ``sun``: the tracker of the estimator's light model; ``suns``: the frames' sun directions when
    already known (:func:`frame_suns`); ``stabilizer``: the run's, when ``[camera] stabilize`` is on."""
    suns = frame_suns(scene) if suns is None else suns
    for frame, codes, error in frame_source(scene):
        aligned, reg = stabilized(stabilizer, codes)
        state = sun.at(suns[frame.index]) if codes is not None else sun.state
        rec = estimator.process(aligned, state, exposure_stops=frame.exposure_stops, error=error,
                                frame_index=frame.index)
        _record_shift(rec, reg)
        yield rec.row(frame, suns[frame.index])


ANCHOR_FRAMES = 8       # frames spread over the sequence that register the stabiliser's reference to the model


def make_stabilizer(scene: Scene, prep: Prepared, light: LightModel | None = None) -> Stabilizer | None:
    """The frame stabiliser of ``[camera] stabilize`` (None when off), registering to the first frame.

    With ``light``, its reference view is the model's: :data:`ANCHOR_FRAMES` frames spread over the
    sequence are registered to the model's picture of them (:func:`model_picture`). The first frame is
    as shaken as any other: taken as the model's view, 0.25 deg and 0.3 px off it, it put every
    object that far off (the courtyard shaken by 2 px: 38.4 dB against 42.6 with the true anchor)."""
    if not scene.camera.stabilize:
        return None
    reader = FrameReader(frame_source(scene), keep=1)
    codes, error = reader.read(0)
    if codes is None:
        first = scene.frames.frames[0]
        raise InputError(first.file or scene.frames.video, "camera.stabilize",
                         f"the first frame, the stabiliser's reference, cannot be read ({error})")
    stab = Stabilizer(codes, surface=prep.camera.surface)
    if light is None:
        return stab
    frames = scene.frames.frames
    chosen = np.unique(np.linspace(0, len(frames) - 1, min(ANCHOR_FRAMES, len(frames))).round().astype(int))
    pairs = []
    for i, sun in zip(chosen, sun_at(scene, [frames[i].time for i in chosen])):
        frame_codes = codes if i == 0 else reader.read(int(i))[0]
        if frame_codes is not None and sun[2] > 0:              # a night frame shows the model nothing
            pairs.append((frame_codes, model_picture(scene, prep, light, sun)))
    if pairs:
        stab.anchor_to_model(pairs)
    return stab


def model_picture(scene: Scene, prep: Prepared, light: LightModel, sun_dir: NDArray) -> NDArray[np.float32]:
    """The model's picture of a frame in the camera's view, code values (H, W, 3): the prepared albedo lit
    by the sun at ``sun_dir`` and the sky in the capture's ``Pd/Pa`` (the gain does not matter), the
    sky a flat grey."""
    surface = prep.camera.surface
    terms = light.sun_state(np.asarray(sun_dir, np.float64), nodes=False).camera
    ratio = light.capture_ratio()
    albedo = np.nan_to_num(prep.camera.albedo.reshape(-1, 3)[surface.ravel()])
    lit = albedo / np.pi * (terms.table[:, 0:3] + terms.table[:, 3:6] * ratio)
    out = np.empty((surface.size, 3), np.float32)
    bright = float(np.percentile(lit, 99)) + tol.tiny
    out[surface.ravel()] = lit / bright
    out[~surface.ravel()] = 1.0
    return scene.camera.tone_curve.encode(np.clip(out, 0.0, 1.0)).reshape(*surface.shape, 3).astype(np.float32)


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


def _record_shift(rec: FrameEstimate, reg: Registration | None) -> None:
    rec.shift_x_px, rec.shift_y_px, rec.roll_deg = (float(reg.shift[0]), float(reg.shift[1]), reg.roll_deg) \
        if reg is not None else (np.nan, np.nan, np.nan)


def _resume_rows(scene: Scene, out_dir: Path) -> list[dict]:
    """Rows already in ``out_dir/estimates.jsonl`` that a resumed run keeps (:func:`scene_rows`)."""
    return scene_rows(scene, out_dir, "--resume", keep_extra=True)


def scene_rows(scene: Scene, out_dir: Path, flag: str, *, keep_extra: bool = False) -> list[dict]:
    """The rows of ``out_dir/estimates.jsonl``, checked to be this scene's frames.

    Raises
    ------
    InputError
        Naming ``flag``, when they are not (another scene's output folder): a frame whose time differs
        from this scene's frame of the same index, or (unless ``keep_extra``: a resumed run drops them)
        a frame past the scene's last.
    """
    frames = scene.frames.frames
    rows = read_estimates(out_dir)
    where = out_dir / "estimates.jsonl"
    advice = "give another --out" if flag == "--resume" else "give the folder of a run of this scene"
    extra = [r for r in rows if not 0 <= int(r["frame"]) < len(frames)]
    if extra and not keep_extra:
        raise InputError(where, flag, f"holds frame {int(extra[0]['frame'])}, this scene has {len(frames)} frames: "
                         + advice)
    rows = [r for r in rows if 0 <= int(r["frame"]) < len(frames)]
    for r in rows:
        here = frames[int(r["frame"])].time.isoformat()
        if r.get("time") != here:
            raise InputError(where, flag, f"holds another sequence's estimates (frame {r['frame']} at "
                             f"{r.get('time')}, this scene's at {here}): {advice}")
    return rows


def _continue_from(est: Estimator, rows: list[dict]) -> None:
    """The estimator's state after the last of a resumed run's rows."""
    known = [r for r in rows if np.all(np.isfinite(_light_of(r)[0]))]
    if not known:
        return
    last = known[-1]                         # the last row with a light (an unreadable one has none)
    stops = last.get("exposure_stops")
    scale = 2.0 ** stops if isinstance(stops, (int, float)) and not math.isnan(stops) else 1.0
    pa, pd = (x / scale for x in _light_of(last))
    if np.all(np.isfinite(pa)):
        est.state.ambient, est.state.direct = pa, pd
        with np.errstate(divide="ignore", invalid="ignore"):
            r = pd / pa
        est.state.ratio = np.where(np.isfinite(r), r, est.state.ratio)


def _light_of(row: dict) -> tuple[NDArray, NDArray]:
    return (np.array([row[f"ambient_{c}"] for c in "rgb"], float),
            np.array([row[f"direct_{c}"] for c in "rgb"], float))


def output_folder(out_dir: str | Path) -> Path:
    """``--out DIR``, made when missing; a file there, or a folder that cannot be made, is an
    :class:`InputError` before any work starts."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(out_dir, "--out", "is a file, not a folder: give a folder for the outputs")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out_dir, "--out", f"cannot make the folder: {exc.strerror}") from None
    return out_dir


def composite_path(out_dir: Path, index: int) -> Path:
    """``DIR/composite/NNNN.png`` (SPEC §7.5)."""
    return Path(out_dir) / "composite" / f"{index:04d}.png"


class RunOutput:
    """What a run writes as it goes: ``estimates.jsonl`` appended per frame (an interrupted run
    keeps its frames), ``composite.mp4`` and the ``composite/NNNN.png`` frames."""

    def __init__(self, scene: Scene, out_dir: Path, *, composite: bool, save_frames: bool, append: bool):
        self.out_dir = out_dir
        self.save_frames = save_frames
        self.stack = contextlib.ExitStack()
        self.jsonl = self.stack.enter_context(open(out_dir / "estimates.jsonl", "a" if append else "w"))
        self.writer = None
        if composite:
            self.writer = self.stack.enter_context(VideoWriter(out_dir / "composite.mp4",
                                                               scene.frames.fps or STILLS_FPS))
        cam = scene.camera.camera
        self.blank = np.zeros((cam.height, cam.width, 3), np.float32)
        self.last: NDArray | None = None

    def row(self, row: dict) -> None:
        self.jsonl.write(json.dumps(jsonable(row)) + "\n")
        self.jsonl.flush()

    def frame(self, index: int, codes: NDArray | None) -> None:
        """The frame's composite (None: unreadable, the last good frame is held; black before any)."""
        if codes is None:
            codes = self.last if self.last is not None else self.blank
        elif self.save_frames:
            write_png(composite_path(self.out_dir, index), codes)
        self.writer.write(codes)
        self.last = codes


def run_sequence(scene: Scene, out_dir: Path, *, composite: bool, save_frames: bool = False,
                 cache_dir: Path | None = None, model: str | None = None, albedo_path: str | Path | None = None,
                 options: EstimationOptions | None = None, progress: bool = True, resume: bool = False,
                 reconstruction: bool = True, runner: Runner | None = None,
                 on_frame: Callable[[dict, NDArray | None], None] | None = None) -> list[dict]:
    """Estimate (and with ``composite`` re-light, shade and composite) every frame of a scene.

    Writes under ``out_dir``: ``estimates.csv``, ``.jsonl`` (appended per
    frame), ``.png``; with ``composite`` also ``composite.mp4`` and with
    ``save_frames`` ``composite/NNNN.png``. With ``resume``, frames already
    in ``estimates.jsonl`` keep their estimates (their composites are redone
    from them, not re-estimated) and the estimator continues from the last.
    An interrupted run (Ctrl-C) still closes a valid MP4 of the frames done. ``on_frame(row, codes)``
    is called for each frame once it is estimated, its sun state current unless the frame was
    unreadable (``sunlit export`` writes its formats so, without a second pass; it does no sun work
    for an unreadable frame, which would move the tracker the estimator reads).
    """
    out_dir = output_folder(out_dir)
    albedo = load_albedo_override(scene, albedo_path) if albedo_path else None   # bad input first
    rows: list[dict] = []
    if resume and (out_dir / "estimates.jsonl").is_file():
        rows = _resume_rows(scene, out_dir)
    if runner is None:
        runner = Runner(scene, cache_dir=cache_dir, model=model, albedo=albedo, options=options,
                        progress=progress, composite=composite)
    for line in found_lines(runner.prep.info):       # the heading and pose prepare found, as it printed them
        print(line)
    for w in runner.warnings:
        print(f"warning: {w}", file=sys.stderr)
    _continue_from(runner.estimator, rows)
    try:
        _run_frames(runner, out_dir, rows, composite=composite, save_frames=save_frames,
                    reconstruction=reconstruction, progress=progress, on_frame=on_frame)
    except KeyboardInterrupt:
        rows.sort(key=lambda r: r["frame"])
        write_estimates(rows, out_dir)          # the frames done stay valid; --resume goes on from them
        raise
    rows.sort(key=lambda r: r["frame"])
    write_estimates(rows, out_dir)
    plot_estimates(rows, out_dir / "estimates.png", title=f"{scene.root.name}: {runner.options.model} model")
    return rows


def _run_frames(runner: Runner, out_dir: Path, rows: list[dict], *, composite: bool, save_frames: bool,
                reconstruction: bool, progress: bool,
                on_frame: Callable[[dict, NDArray | None], None] | None = None) -> None:
    """Every frame in order: estimated (rows appended to ``rows``) or, when already in ``rows``
    (a resumed run), composited from its estimate."""
    scene = runner.scene
    done = {r["frame"]: r for r in rows}
    label = "estimate, shade, composite" if composite else "estimate frames"
    out = RunOutput(scene, out_dir, composite=composite, save_frames=save_frames, append=bool(rows))
    with out.stack, Steps(enabled=progress).step(label, total=len(scene.frames.frames)) as advance:
        for frame, codes, error in frame_source(scene):
            sun = runner.suns[frame.index]
            if frame.index in done:
                out_codes = codes
                row = done[frame.index]
                pa, pd = _light_of(row)
                if composite and codes is not None and np.all(np.isfinite(pa)):
                    out_codes = runner.composite(codes, sun, pa, pd, frame_index=frame.index)
            else:
                rec, out_codes = runner.process(frame, codes, sun, error=error, reconstruction=reconstruction,
                                                composite=composite)
                row = rec.row(frame, sun)
                rows.append(row)
                out.row(row)
            if on_frame is not None:
                on_frame(row, codes)
            if composite:
                out.frame(frame.index, out_codes)
            advance(1)


def run_estimate(scene: Scene, out_dir: Path, **kwargs) -> list[dict]:
    """``sunlit estimate``: ``Pa``, ``Pd`` per frame into ``estimates.csv``, ``.jsonl``, ``.png``."""
    return run_sequence(scene, out_dir, composite=False, **kwargs)


def run_run(scene: Scene, out_dir: Path, **kwargs) -> list[dict]:
    """``sunlit run``: estimates plus ``composite.mp4`` (and ``composite/NNNN.png`` with ``save_frames``)."""
    return run_sequence(scene, out_dir, composite=True, **kwargs)
