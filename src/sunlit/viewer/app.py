"""The viewer's page: controls, pictures and the 3D scene, wired to :class:`sunlit.pipeline.Runner`.

One worker thread does all the computing, in order, so the page never sees a
half-updated runner: the controls only post jobs (``frame``, ``options``,
``place``, ``display``) and the worker coalesces them, the latest value of a
control winning. Between jobs the worker estimates the whole sequence with a
second estimator (same options, same light model) for the plot of ``Pa``,
``Pd`` over time, exactly what ``sunlit estimate`` would write.
"""

from __future__ import annotations

import errno
import signal
import socket
import sys
import threading
import time
import traceback
from dataclasses import fields, replace
from datetime import datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED
from ..pipeline import (FrameReader, Runner, frame_row, iter_estimates, make_estimator, read_estimates, sun_at,
                        sun_path)
from ..report import EstimatesPlot, draw_samples
from ..scene import EstimationOptions, Scene
from ..shade import rotation_degrees, rotation_matrix
from ..validate import InputError

PANORAMA_WIDTH = 512      # the re-lit panorama as shown
FRAME_WIDTH = 640         # frames narrower than this are enlarged (nearest) so the sample points stay small
SWEEP_PLOT_EVERY = 6      # redraw the plot every this many frames of the background sweep
SUN_COLOUR = (255, 190, 40)
PATH_COLOUR = (240, 140, 30)

# [estimation] knobs: key -> (widget, settings); labels are the scene.toml keys
KNOBS: dict[str, tuple[str, dict]] = {
    "model": ("dropdown", {"options": ("gi", "thesis")}),
    "test_samples": ("number", {"min": 1, "step": 10}),
    "derivation_samples": ("number", {"min": 2, "step": 100}),
    "deviation": ("slider", {"min": 0.0, "max": 0.5, "step": 0.005}),
    "difference_deviation": ("slider", {"min": 0.0, "max": 0.5, "step": 0.01}),
    "penumbra_px": ("slider", {"min": 0, "max": 12, "step": 1}),
    "accept_min": ("number", {"min": 1, "step": 1}),
    "saturation_low": ("slider", {"min": 0.0, "max": 0.5, "step": 0.01}),
    "saturation_high": ("slider", {"min": 0.5, "max": 1.0, "step": 0.01}),
    "filter": ("dropdown", {"options": ("off", "ema", "kalman")}),
    "filter_strength": ("slider", {"min": 0.0, "max": 0.99, "step": 0.01}),
    "sun_tolerance_deg": ("number", {"min": 0.0, "step": 0.05}),
    "region_deviation": ("slider", {"min": 0.0, "max": 0.5, "step": 0.01}),
    "poor_fit": ("slider", {"min": 0.01, "max": 1.0, "step": 0.01}),
}
HINTS = {
    "model": "light model: gi (sky + interreflections) or thesis (sky visibility only)",
    "test_samples": "samples that test the last estimate each frame",
    "derivation_samples": "samples solved for when the test fails",
    "deviation": "largest mean relative deviation of the test samples before a new estimate",
    "difference_deviation": "Delta: largest chromaticity difference of a sample from the prediction",
    "penumbra_px": "kappa: samples are kept this many pixels away from shadow edges",
    "accept_min": "fewest usable samples per class (lit / shadow)",
    "saturation_low": "delta: code values below this are not used",
    "saturation_high": "delta: code values above this are not used",
    "filter": "temporal filter on log Pa and log Pd/Pa",
    "filter_strength": "filter strength (0 = none)",
    "sun_tolerance_deg": "sun movement that refreshes the light terms",
    "region_deviation": "image regions whose residual differs by more than this are left out",
    "poor_fit": "a frame whose fit leaves a larger relative residual is flagged poor-fit",
}


def check_port(host: str, port: int) -> None:
    """Raise :class:`InputError` (``--port``) when ``host:port`` cannot be bound (busy or not ours)."""
    if not 0 < port < 65536:
        raise InputError(None, "--port", f"expected a port in 1..65535, got {port}")
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)   # as the server will: TIME_WAIT is not busy
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise InputError(None, "--port", f"{host}:{port} is already in use (another sunlit view?); "
                                 "stop it or choose another port with --port") from None
            raise InputError(None, "--host", f"cannot listen on {host}:{port}: {exc.strerror}") from None


def _uint8(codes: NDArray) -> NDArray[np.uint8]:
    return (np.clip(codes, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


class _Jobs:
    """Pending work for the worker: a set of job names (posting twice is posting once)."""

    def __init__(self):
        self.cond = threading.Condition()
        self.pending: set[str] = set()
        self.stopped = False
        self.busy = False

    def post(self, *names: str) -> None:
        with self.cond:
            self.pending.update(names)
            self.cond.notify()

    def take(self, timeout: float) -> set[str]:
        with self.cond:
            if not self.pending and not self.stopped and timeout > 0:
                self.cond.wait(timeout)
            got, self.pending = self.pending, set()
            self.busy = bool(got)
            return got

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify_all()


class Viewer:
    """The viewer for one scene, served at ``host:port`` until :meth:`close`.

    Parameters
    ----------
    scene : Scene
    host, port : str, int
        Where to listen (the CLI's default is 127.0.0.1:8080).
    cache_dir : Path, optional
        The prepare cache (default ``SCENE/.sunlit``).
    out_dir : Path, optional
        A ``sunlit run``/``estimate`` output folder: its ``estimates.jsonl`` is
        plotted at once instead of being estimated in the background first.
    """

    def __init__(self, scene: Scene, *, host: str = "127.0.0.1", port: int = 8080, cache_dir: Path | None = None,
                 out_dir: Path | None = None, progress: bool = True):
        check_port(host, port)                     # before minutes of set-up, not after
        import viser

        self.scene = scene
        self.runner = Runner(scene, cache_dir=cache_dir, progress=progress)
        self.reader = FrameReader(scene)
        self.suns = self.runner.suns
        self.options = scene.estimation
        self.current: dict | None = None
        self.sweep_rows: list[dict] = []
        self._sweep = None
        self._plot: EstimatesPlot | None = None
        self._plot_source: list | None = None     # the rows list the plot was drawn from (replaced, never grown)
        self._path_day = None
        self.jobs = _Jobs()
        self.frame_shown = threading.Event()
        self.frames_processed = 0
        self._playing = False
        given = Path(out_dir) / "estimates.jsonl" if out_dir else None
        if given is not None and given.is_file():
            self.sweep_rows = read_estimates(Path(out_dir))
        self._given = f"plot: the {len(self.sweep_rows)} frames of {given}" if self.sweep_rows else ""

        self.server = viser.ViserServer(host=host, port=port, label="sunlit", verbose=False)
        if self.server.get_port() != port:         # viser moves on to a free port by itself: we do not
            self.server.stop()
            raise InputError(None, "--port", f"{host}:{port} is already in use (another sunlit view?); "
                             "stop it or choose another port with --port")
        self.host, self.port = host, port
        self._build_gui()
        self._build_scene()
        self._worker = threading.Thread(target=self._work, name="sunlit-viewer", daemon=True)
        self._worker.start()
        self._player = threading.Thread(target=self._play_loop, name="sunlit-playback", daemon=True)
        self._player.start()
        self.jobs.post("frame")
        if not self.sweep_rows:
            self._start_sweep()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def close(self) -> None:
        """Stop playback, the worker and the server."""
        self._playing = False
        self.jobs.stop()
        self._worker.join(timeout=30)
        self.server.stop()

    # ------------------------------------------------------------------ layout

    def _build_gui(self) -> None:
        import viser

        gui = self.server.gui
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(230, 150, 30))
        n = len(self.reader)
        with gui.add_folder("Playback"):
            buttons = gui.add_button_group("playback", ("play", "pause"))
            buttons.on_click(lambda ev: self._set_playing(ev.target.value == "play"))
            self.speed = gui.add_slider("speed (frames/s)", min=0.5, max=30.0, step=0.5, initial_value=4.0)
            self.frame_slider = gui.add_slider("frame", min=0, max=max(n - 1, 1), step=1, initial_value=0,
                                               disabled=n < 2)
            self.frame_slider.on_update(lambda _: self.jobs.post("frame"))
            self.sweep_text = gui.add_markdown(self._given)
            self.sweep_bar = gui.add_progress_bar(0.0, animated=True)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting ...")
        with gui.add_folder("Sun"):
            self.override = gui.add_checkbox("override date/time", initial_value=False,
                                             hint="light the frame as if taken at this time (the sun model's input)")
            self.override_time = gui.add_text("sun time", initial_value=self.scene.frames.frames[0].time.isoformat(),
                                              hint="ISO 8601 with a UTC offset, e.g. 2005-05-27T19:30:00+02:00")
            self.override.on_update(lambda _: self.jobs.post("frame"))
            self.override_time.on_update(lambda _: self.override.value and self.jobs.post("frame"))
        with gui.add_folder("Display"):
            self.show_axes = gui.add_checkbox("axes", initial_value=True)
            self.show_sun = gui.add_checkbox("sun direction and path", initial_value=True)
            self.show_samples = gui.add_checkbox("sample points", initial_value=True,
                                                 hint="blue: direct sample (in sun), green: ambient sample "
                                                      "(in shadow), purple: rejected")
            self.show_probes = gui.add_checkbox("probe grid", initial_value=False)
            self.show_axes.on_update(lambda _: self._visibility())
            self.show_sun.on_update(lambda _: self._visibility())
            self.show_probes.on_update(lambda _: self._visibility())
            self.show_samples.on_update(lambda _: self.jobs.post("display"))
        with gui.add_folder("Estimation ([estimation])"):
            self.knobs = {}
            for key, (kind, kw) in KNOBS.items():
                value = self._option_value(self.options, key)
                if kind == "dropdown":
                    h = gui.add_dropdown(key, kw["options"], initial_value=value, hint=HINTS[key])
                elif kind == "slider":
                    h = gui.add_slider(key, initial_value=value, hint=HINTS[key], **kw)
                else:
                    h = gui.add_number(key, initial_value=value, hint=HINTS[key], **kw)
                h.on_update(lambda _: self.jobs.post("options"))
                self.knobs[key] = h
            gui.add_button("reset to scene.toml").on_click(lambda _: self._reset_knobs())
        with gui.add_folder("Object", expand_by_default=bool(self.scene.objects)):
            self.placement = gui.add_markdown(self._placement_text())
            gui.add_button("reset placement").on_click(lambda _: self._reset_placement())
        with gui.add_folder("Scene files", expand_by_default=False):
            gui.add_markdown(self._files_text())

        panel = gui.add_panel()
        with panel.add_tab("Frame", viser.Icon.PHOTO):
            blank = np.zeros((self.scene.camera.camera.height, self.scene.camera.camera.width, 3), np.uint8)
            self.composite_image = gui.add_image(blank, label="composite (with the sample points)", format="png")
            self.envmap_image = gui.add_image(np.zeros((PANORAMA_WIDTH // 2, PANORAMA_WIDTH, 3), np.uint8),
                                              label="re-lit environment map", format="jpeg")
            self.plot_image = gui.add_image(np.full((440, 520, 3), 255, np.uint8),
                                            label="Pa and Pd over time (line: current frame)", format="png")
        panel.dock_left()
        panel.set_width(560)

    def _build_scene(self) -> None:
        from viser import transforms as tf

        sc = self.server.scene
        sc.set_up_direction("+z")
        mesh = self.scene.mesh
        cam = self.scene.camera.camera
        # the view centres on what the camera looks at (the objects, else the point on its axis
        # where it meets the geometry); the sun is drawn on a dome as far away as the camera
        if self.scene.objects:
            self.centre = np.mean([o.position for o in self.scene.objects], axis=0)
        else:
            hit = self.runner.caster.cast(cam.position[None], cam.rotation[:, 2][None])
            depth = float(hit.distance[0]) if np.isfinite(hit.distance[0]) else 10.0
            self.centre = cam.position + depth * cam.rotation[:, 2]
        self.radius = max(float(np.linalg.norm(cam.position - self.centre)), 1.0)
        sc.add_mesh_simple("/scene/geometry", mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32),
                           color=(185, 180, 170), flat_shading=True, side="double")
        self.axes = sc.add_frame("/axes", axes_length=self.radius * 0.15, axes_radius=self.radius * 0.004)
        self.frustum = sc.add_camera_frustum(
            "/scene/camera", fov=2.0 * np.arctan(cam.height / 2.0 / cam.fy), aspect=cam.width / cam.height,
            scale=self.radius * 0.15, color=(40, 40, 40), wxyz=tf.SO3.from_matrix(cam.rotation).wxyz,
            position=cam.position)
        self.sun_line = None
        self.sun_disc = None
        self.path_line = None
        self.probe_cloud = None
        self.gizmos = []
        for i, obj in enumerate(self.scene.objects):
            g = sc.add_transform_controls(f"/objects/{i}", scale=max(self.radius * 0.08, 0.5), depth_test=False,
                                          position=obj.position,
                                          wxyz=tf.SO3.from_matrix(rotation_matrix(obj.rotation_deg)).wxyz)
            colour = tuple(int(c) for c in np.clip(np.asarray(obj.albedo if obj.albedo is not None
                                                              else (0.7, 0.7, 0.7)) ** (1 / 2.2) * 255, 0, 255))
            sc.add_mesh_simple(f"/objects/{i}/mesh", (obj.mesh.vertices * obj.scale).astype(np.float32),
                               obj.mesh.faces.astype(np.uint32), color=colour)
            g.on_update(self._gizmo_moved)
            self.gizmos.append(g)
        self._show_probes()
        back = cam.position - self.centre
        cam_pos = self.centre + 1.6 * back + np.array([0.0, 0.0, 0.6 * self.radius])
        self.server.initial_camera.position = tuple(cam_pos)
        self.server.initial_camera.look_at = tuple(self.centre)

    # ------------------------------------------------------------------ controls -> jobs

    @staticmethod
    def _option_value(options: EstimationOptions, key: str):
        if key == "saturation_low":
            return float(options.saturation[0])
        if key == "saturation_high":
            return float(options.saturation[1])
        return getattr(options, key)

    def _knob_options(self) -> EstimationOptions:
        values = {k: h.value for k, h in self.knobs.items()}
        low, high = values.pop("saturation_low"), values.pop("saturation_high")
        if not low < high:
            raise InputError(None, "saturation", f"expected low < high, got [{low}, {high}]")
        types = {f.name: f.type for f in fields(EstimationOptions)}
        for k, v in values.items():
            if types[k] in ("int", int):
                values[k] = int(v)
            elif types[k] in ("float", float):
                values[k] = float(v)
        return replace(self.options, saturation=(float(low), float(high)), **values)

    def _reset_knobs(self) -> None:
        for key, h in self.knobs.items():
            h.value = self._option_value(self.scene.estimation, key)

    def _reset_placement(self) -> None:
        from viser import transforms as tf

        for g, obj in zip(self.gizmos, self.scene.objects):
            g.position = obj.position
            g.wxyz = tf.SO3.from_matrix(rotation_matrix(obj.rotation_deg)).wxyz
        self.jobs.post("place")

    def _overrides(self) -> dict:
        from viser import transforms as tf

        return {i: {"position": np.asarray(g.position, float),
                    "rotation_deg": rotation_degrees(tf.SO3(np.asarray(g.wxyz)).as_matrix())}
                for i, g in enumerate(self.gizmos)}

    def _gizmo_moved(self, event) -> None:
        if getattr(event, "phase", "end") == "end":      # re-placed once, when the user lets go
            self.jobs.post("place")

    def _set_playing(self, playing: bool) -> None:
        self._playing = playing

    def _play_loop(self) -> None:
        n = len(self.reader)
        while not self.jobs.stopped:
            if not self._playing or n < 2:
                time.sleep(0.05)
                continue
            start = time.perf_counter()
            self.frame_shown.clear()
            self.frame_slider.value = (int(self.frame_slider.value) + 1) % n
            self.frame_shown.wait(timeout=30)        # never run ahead of the worker
            time.sleep(max(0.0, 1.0 / float(self.speed.value) - (time.perf_counter() - start)))

    def _visibility(self) -> None:
        self.axes.visible = bool(self.show_axes.value)
        for h in (self.sun_line, self.sun_disc, self.path_line):
            if h is not None:
                h.visible = bool(self.show_sun.value)
        if self.probe_cloud is not None:
            self.probe_cloud.visible = bool(self.show_probes.value)

    # ------------------------------------------------------------------ the worker

    def _work(self) -> None:
        while not self.jobs.stopped:
            jobs = self.jobs.take(timeout=0.0 if self._sweep is not None else 0.5)
            if self.jobs.stopped:
                break
            try:
                self._do(jobs)
            except InputError as exc:
                self.status.content = f"**input error:** {exc}"
                self.frame_shown.set()
            except Exception as exc:   # the page stays up; the trace goes to the terminal
                traceback.print_exc(file=sys.stderr)
                self.status.content = f"**internal error:** {type(exc).__name__}: {exc}"
                self.frame_shown.set()

    def _do(self, jobs: set[str]) -> None:
        if "options" in jobs:
            options = self._knob_options()
            if options != self.options:
                self.options = options
                self.runner.set_options(options)
                jobs.add("frame")
                self._start_sweep()
        if "place" in jobs:
            self.runner.place(self._overrides())
            self._show_probes()
            self.placement.content = self._placement_text()
            jobs.add("composite")
        if "frame" in jobs:
            self._process_frame()
        elif "composite" in jobs and self.current is not None:
            cur = self.current
            if cur["codes"] is not None and np.all(np.isfinite(cur["rec"]["ambient"])):
                cur["composite"] = self.runner.composite(cur["codes"], cur["rec"]["ambient"], cur["rec"]["direct"])
            self._show_frame()
            self._show_status()
        elif "display" in jobs:
            self._show_frame()
        if not jobs and self._sweep is not None:
            self._sweep_step()

    def _frame_and_sun(self, k: int):
        frame = self.scene.frames.frames[k]
        if not self.override.value:
            return frame, self.suns[k]
        text = self.override_time.value.strip()
        try:
            when = datetime.fromisoformat(text)
        except ValueError:
            raise InputError(None, "sun time", f"expected ISO 8601 like 2005-05-27T14:00:00+02:00, got {text!r}") \
                from None
        if when.tzinfo is None:
            raise InputError(None, "sun time", f"give a UTC offset (e.g. +02:00), got {text!r}")
        return replace(frame, time=when), sun_at(self.scene, [when])[0]

    def _process_frame(self) -> None:
        k = int(self.frame_slider.value)
        frame, sun = self._frame_and_sun(k)
        if not self.override.value:         # the field starts from the frame's own time when overriding
            self.override_time.value = frame.time.isoformat()
        codes, error = self.reader.read(k)
        start = time.perf_counter()
        rec, comp = self.runner.process(frame, codes, sun, error=error)
        seconds = time.perf_counter() - start
        self.current = {"index": k, "frame": frame, "sun": sun, "codes": codes, "rec": rec, "composite": comp,
                        "seconds": seconds, "row": frame_row(frame, sun, rec)}
        self.frames_processed += 1
        self._show_frame()
        self._show_envmap()
        self._show_sun(sun, frame.time)
        self._show_status()
        self._show_plot()
        self.frame_shown.set()

    def _start_sweep(self) -> None:
        estimator = make_estimator(self.scene, self.runner.prep, caster=self.runner.caster, options=self.options,
                                   light=self.runner.light)
        self._sweep = iter_estimates(self.scene, estimator, self.suns, self.runner.stabilizer)
        self._sweep_new: list[dict] = []
        self.sweep_bar.value = 0.0
        self.sweep_bar.visible = True
        self.sweep_text.content = f"estimating all {len(self.reader)} frames for the plot ..."

    def _sweep_step(self) -> None:
        try:
            self._sweep_new.append(next(self._sweep))
        except StopIteration:
            self._sweep = None
        n = len(self.reader)
        done = self._sweep is None
        self.sweep_bar.value = 100.0 * len(self._sweep_new) / max(n, 1)
        if done:
            self.sweep_bar.visible = False
            self.sweep_text.content = f"plot: all {len(self._sweep_new)} frames estimated"
        if done or len(self._sweep_new) % SWEEP_PLOT_EVERY == 0:
            self.sweep_rows = list(self._sweep_new)
            self._show_plot()

    # ------------------------------------------------------------------ the pictures

    def _show_frame(self) -> None:
        cur = self.current
        if cur is None:
            return
        shown = cur["composite"] if cur["composite"] is not None else cur["codes"]
        if shown is None:
            cam = self.scene.camera.camera
            shown = np.zeros((cam.height, cam.width, 3), np.float32)
        img = _uint8(shown)
        samples = cur["rec"].get("samples")
        if self.show_samples.value and samples is not None:
            img = draw_samples(img, samples, scale=max(1, FRAME_WIDTH // img.shape[1]))
        self.composite_image.image = img
        self.frustum.image = img

    def _show_envmap(self) -> None:
        import cv2

        cur = self.current
        pa, pd = cur["rec"]["ambient"], cur["rec"]["direct"]
        if not np.all(np.isfinite(pa)):
            return
        relighter = self.runner.relighter
        if relighter.sun_dir is None or not np.array_equal(relighter.sun_dir, cur["sun"]):
            relighter.update_sun(cur["sun"])
        pano = relighter.relight(pa, pd)
        codes = self.scene.camera.tone_curve.encode(np.clip(pano, 0.0, None))
        h = PANORAMA_WIDTH // 2
        self.envmap_image.image = _uint8(cv2.resize(codes, (PANORAMA_WIDTH, h), interpolation=cv2.INTER_AREA))

    def _show_plot(self) -> None:
        rows = self.sweep_rows
        if not rows:
            return
        if self._plot_source is not rows:
            title = f"estimates ({self.options.model} model)" + ("" if self._sweep is None else
                                                                  f", estimating ... {len(rows)}/{len(self.reader)}")
            self._plot = EstimatesPlot(rows, title=title)
            self._plot_source = rows
        k = self.current["index"] if self.current is not None else None
        self.plot_image.image = self._plot.image(k)

    def _show_sun(self, sun: NDArray, when) -> None:
        sc = self.server.scene
        visible = bool(self.show_sun.value)
        tip = self.centre + self.radius * sun
        segment = np.array([[self.centre, tip]], np.float32)
        if self.sun_line is None:
            self.sun_line = sc.add_line_segments("/sun/direction", segment, colors=SUN_COLOUR,
                                                 thickness=self.radius * 0.006, visible=visible)
            self.sun_disc = sc.add_icosphere("/sun/disc", radius=self.radius * 0.03, color=SUN_COLOUR,
                                             position=tuple(tip), visible=visible)
        else:                       # moved, not re-added: one update per frame, never a stale pair
            self.sun_line.points = segment
            self.sun_disc.position = tuple(tip)
        day = when.date()
        if day != self._path_day:
            path = self.centre + self.radius * sun_path(self.scene, when)
            if len(path) > 1:
                segs = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
                self.path_line = sc.add_line_segments("/sun/path", segs, colors=PATH_COLOUR,
                                                      thickness=self.radius * 0.003, visible=visible)
            self._path_day = day

    def _show_probes(self) -> None:
        probes = self.runner.probes
        if probes is None:
            return
        valid = probes.transfer.valid
        colours = np.where(valid[:, None], np.array([[60, 140, 255]]), np.array([[150, 150, 150]])).astype(np.uint8)
        self.probe_cloud = self.server.scene.add_point_cloud(
            "/probes", probes.grid.positions.astype(np.float32), colours, point_size=max(self.radius * 0.006, 0.03),
            point_shape="circle", visible=bool(self.show_probes.value))

    def _show_status(self) -> None:
        cur = self.current
        rec, row = cur["rec"], cur["row"]
        lines = [f"**frame {cur['index']}** of {len(self.reader)} · {cur['frame'].time.isoformat()}"
                 + (" (overridden)" if self.override.value else ""),
                 f"sun azimuth {row['sun_azimuth_deg']:.1f}°, elevation {row['sun_elevation_deg']:.1f}°",
                 f"status **{rec['status']}** (updated: {rec.get('updated', 'none')})"]
        if rec.get("advice"):
            lines.append(f"advice: {rec['advice']}")
        fmt = ", ".join
        lines.append(f"Pa = ({fmt(f'{x:.4g}' for x in rec['ambient'])})")
        lines.append(f"Pd = ({fmt(f'{x:.4g}' for x in rec['direct'])})")
        samples = rec.get("samples")
        if samples is not None:
            count = np.bincount(samples.kind, minlength=3)
            lines.append(f"samples: {count[SAMPLE_DIRECT]} direct (blue), {count[SAMPLE_AMBIENT]} ambient (green), "
                         f"{count[SAMPLE_REJECTED]} rejected (purple)")
        lines.append(f"rejected: saturation {rec.get('rejected_saturation', 0)}, difference "
                     f"{rec.get('rejected_difference', 0)}, region {rec.get('rejected_region', 0)}; "
                     f"penumbra pixels {rec.get('penumbra_pixels', 0)}")
        recon = rec.get("recon_mean_levels", np.nan)
        if np.isfinite(recon):
            lines.append(f"reconstruction: mean {recon:+.2f}, std {rec['recon_std_levels']:.2f} (8-bit levels)")
        if np.isfinite(rec.get("shift_x_px", np.nan)):
            lines.append(f"stabilised: the frame is moved ({rec['shift_x_px']:+.2f}, {rec['shift_y_px']:+.2f}) px "
                         "from the first")
        pose = self.runner.prep.info.get("pose_correction")
        if pose and pose.get("applied"):
            lines.append(f"camera pose refined by {pose['angle_deg']:.2f}° against the first frame")
        lines.append(f"estimate + composite: {cur['seconds'] * 1000:.0f} ms · frames processed: "
                     f"{self.frames_processed}")
        for w in self.runner.warnings:
            lines.append(f"warning: {w}")
        self.status.content = "  \n".join(lines)

    def _placement_text(self) -> str:
        placed = []
        overrides = self.runner.overrides or {}
        for i, obj in enumerate(self.scene.objects):
            o = overrides.get(i, {})
            pos = o.get("position", obj.position)
            rot = o.get("rotation_deg", obj.rotation_deg)
            placed.append(f"**{obj.mesh_path.name}**: position ({', '.join(f'{x:.2f}' for x in pos)}) m, "
                          f"rotation ({', '.join(f'{x:.1f}' for x in rot)})°, scale {obj.scale:g}")
        if not placed:
            return "the scene has no [[objects]]"
        return "  \n".join(placed + ["drag the gizmo in the 3D view to move an object"])

    def _files_text(self) -> str:
        s = self.scene
        cam = s.camera.camera
        prep = self.runner.prep
        fr = s.frames
        lines = [f"**scene**: `{s.file}`",
                 f"**geometry**: `{s.mesh_path.name}`: {len(s.mesh.vertices)} vertices, {len(s.mesh.faces)} faces",
                 f"**environment map**: `{s.envmap.path.name}`: {s.envmap.radiance.shape[1]}x"
                 f"{s.envmap.radiance.shape[0]}, captured {s.envmap.captured_at.isoformat()}",
                 f"**camera**: {cam.width}x{cam.height}, fx {cam.fx:.1f} px"]
        if fr.video is not None:
            fps = fr.fps or 0.0
            length = f", {len(fr.frames) / fps:.1f} s at {fps:g} fps" if fps else ""
            lines.append(f"**video**: `{fr.video.name}`: {cam.width}x{cam.height}, {len(fr.frames)} frames{length}")
        else:
            lines.append(f"**frames**: {len(fr.frames)} stills, {cam.width}x{cam.height}, "
                         f"{fr.frames[0].time.isoformat()} .. {fr.frames[-1].time.isoformat()}")
        for obj in s.objects:
            lines.append(f"**object**: `{obj.mesh_path.name}`: {len(obj.mesh.vertices)} vertices, "
                         f"{len(obj.mesh.faces)} faces")
        lines.append(f"**maps**: camera {prep.camera.depth.shape[1]}x{prep.camera.depth.shape[0]}, "
                     f"environment {prep.envmap.depth.shape[1]}x{prep.envmap.depth.shape[0]}; "
                     f"{len(prep.nodes)} surface nodes")
        if self.runner.probes is not None:
            lines.append(f"**probes**: {len(self.runner.probes.grid)} "
                         f"({int(self.runner.probes.transfer.valid.sum())} valid)")
        return "  \n".join(lines)


def serve(scene: Scene, *, host: str = "127.0.0.1", port: int = 8080, cache_dir: Path | None = None,
          out_dir: Path | None = None, progress: bool = True) -> int:
    """Run the viewer until Ctrl-C (or SIGTERM); 0 when stopped that way."""
    def stop(signum, frame):
        raise KeyboardInterrupt

    # also when started in the background, where a shell leaves SIGINT ignored
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    viewer = Viewer(scene, host=host, port=port, cache_dir=cache_dir, out_dir=out_dir, progress=progress)
    print(f"sunlit view: serving {viewer.url}  (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    print("sunlit view: stopped", flush=True)
    return 0
