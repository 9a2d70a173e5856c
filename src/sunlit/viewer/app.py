"""The viewer's page, wired to :class:`sunlit.pipeline.Runner`: :class:`Viewer` ties the parts together.

- :mod:`.controls`: the side panel's widgets (the ``[estimation]`` knobs made from the options schema),
- :mod:`.scene3d`: the 3D scene (geometry, frustum, sun, probes, object gizmos),
- :mod:`.panels`: the pictures and texts shown,
- :mod:`.calibrate_panel`: the Calibrate folder (2D-3D pairs clicked, the camera solved, the residuals),
- :mod:`.worker`: the job queue, the playback and the background sweep.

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
from pathlib import Path
from typing import Any

import numpy as np
import viser

from ..pipeline import Runner, frame_reader, read_estimates, sun_at
from ..scene import Scene
from ..validate import InputError
from .calibrate_panel import CalibratePanel
from .controls import Actions, Controls
from .panels import envmap_picture, files_text, frame_picture, placement_text, status_text
from .scene3d import Scene3D
from .worker import Jobs, Playback, Sweep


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
        self.scene = scene
        self.runner = Runner(scene, cache_dir=cache_dir, progress=progress)
        self.reader = frame_reader(scene)
        self.options = scene.estimation
        self.current: dict[str, Any] | None = None
        self.jobs = Jobs()
        self.frame_shown = threading.Event()
        self.frames_processed = 0
        given = Path(out_dir) / "estimates.jsonl" if out_dir else None
        rows = read_estimates(Path(out_dir)) if given is not None and given.is_file() else []
        self.sweep = Sweep(scene, self.runner, rows)

        self.server = viser.ViserServer(host=host, port=port, label="sunlit", verbose=False)
        if self.server.get_port() != port:         # viser moves on to a free port by itself: we do not
            self.server.stop()
            raise InputError(None, "--port", f"{host}:{port} is already in use (another sunlit view?); "
                             "stop it or choose another port with --port")
        self.host, self.port = host, port
        actions = Actions(post=self.jobs.post, set_playing=self._set_playing, visibility=self._visibility,
                          reset_placement=self._reset_placement)
        self.controls = Controls(self.server.gui, scene, actions,
                                 sweep_text=f"plot: the {len(rows)} frames of {given}" if rows else "",
                                 placement=placement_text(scene, self.runner.overrides),
                                 files=files_text(scene, self.runner))
        self.view3d = Scene3D(self.server, scene, self.runner, on_moved=self._gizmo_moved,
                              show_probes=bool(self.controls.show_probes.value))
        self.calibration = CalibratePanel(self.server, scene.camera.camera, self.runner.caster, self.view3d.frustum,
                                          scene.file, show_on_frustum=self.view3d.show_frame,
                                          marker_m=self.view3d.radius * 0.012)
        self.knobs = self.controls.knobs           # label (the scene.toml key) -> widget
        self.placement = self.controls.placement
        self.gizmos = self.view3d.gizmos
        self._worker = threading.Thread(target=self._work, name="sunlit-viewer", daemon=True)
        self._worker.start()
        self.playback = Playback(self.controls.frame_slider, self.controls.speed, self.jobs, self.frame_shown,
                                 len(self.reader))
        self.jobs.post("frame")
        if not self.sweep.rows:
            self._start_sweep()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def close(self) -> None:
        """Stop playback, the worker and the server."""
        self.playback.playing = False
        self.jobs.stop()
        self._worker.join(timeout=30)
        self.server.stop()

    # ------------------------------------------------------------------ controls -> jobs

    def _set_playing(self, playing: bool) -> None:
        self.playback.playing = playing

    def _visibility(self) -> None:
        c = self.controls
        self.view3d.set_visible(axes=bool(c.show_axes.value), sun=bool(c.show_sun.value),
                                probes=bool(c.show_probes.value))

    def _reset_placement(self) -> None:
        self.view3d.reset_placement()
        self.jobs.post("place")

    def _gizmo_moved(self, event: Any) -> None:
        if getattr(event, "phase", "end") == "end":      # re-placed once, when the user lets go
            self.jobs.post("place")

    # ------------------------------------------------------------------ the worker

    def _work(self) -> None:
        while not self.jobs.stopped:
            jobs = self.jobs.take(timeout=0.0 if self.sweep.running else 0.5)
            if self.jobs.stopped:
                break
            try:
                self._do(jobs)
            except InputError as exc:
                self.controls.status.content = f"**input error:** {exc}"
                self.frame_shown.set()
            except Exception as exc:   # the page stays up; the trace goes to the terminal
                traceback.print_exc(file=sys.stderr)
                self.controls.status.content = f"**internal error:** {type(exc).__name__}: {exc}"
                self.frame_shown.set()

    def _do(self, jobs: set[str]) -> None:
        if "options" in jobs:
            options = self.controls.options(self.options)
            if options != self.options:
                self.options = options
                self.runner.set_options(options)
                jobs.add("frame")
                self._start_sweep()
        if "place" in jobs:
            self.runner.place(self.view3d.overrides())
            self.view3d.show_probes(bool(self.controls.show_probes.value))
            self.placement.content = placement_text(self.scene, self.runner.overrides)
            jobs.add("composite")
        if "frame" in jobs:
            self._process_frame()
        elif "composite" in jobs and self.current is not None:
            cur, rec = self.current, self.current["rec"]
            if cur["codes"] is not None and np.all(np.isfinite(rec.ambient)):
                cur["composite"] = self.runner.composite(cur["codes"], cur["sun"], rec.ambient, rec.direct)
            self._show_frame()
            self._show_status()
        elif "display" in jobs:
            self._show_frame()
        if not jobs and self.sweep.running:
            self._sweep_step()

    def _process_frame(self) -> None:
        k = int(self.controls.frame_slider.value)
        frame, sun = self.controls.frame_and_sun(self.scene.frames.frames[k], self.runner.suns[k],
                                                 lambda when: sun_at(self.scene, [when])[0])
        if not self.controls.override.value:   # the field starts from the frame's own time when overriding
            self.controls.override_time.value = frame.time.isoformat()
        codes, error = self.reader.read(k)
        start = time.perf_counter()
        rec, comp = self.runner.process(frame, codes, sun, error=error)
        seconds = time.perf_counter() - start
        self.current = {"index": k, "frame": frame, "sun": sun, "codes": codes, "rec": rec, "composite": comp,
                        "seconds": seconds, "row": rec.row(frame, sun)}
        self.frames_processed += 1
        self._show_frame()
        envmap = envmap_picture(self.scene, self.runner, self.current)
        if envmap is not None:
            self.controls.envmap_image.image = envmap
        self.view3d.show_sun(sun, frame.time, bool(self.controls.show_sun.value))
        self._show_status()
        self._show_plot()
        self.frame_shown.set()

    def _start_sweep(self) -> None:
        self.sweep.start(self.options)
        self.controls.sweep_started(len(self.reader))

    def _sweep_step(self) -> None:
        replaced = self.sweep.step()
        self.controls.sweep_progress(self.sweep.done, len(self.reader), finished=not self.sweep.running)
        if replaced:
            self._show_plot()

    # ------------------------------------------------------------------ the pictures

    def _show_frame(self) -> None:
        if self.current is None:
            return
        img = frame_picture(self.scene, self.current, bool(self.controls.show_samples.value))
        self.controls.composite_image.image = img
        self.calibration.show_frame(self.current["codes"], img)   # the frustum: img, or the pairs while picking

    def _show_plot(self) -> None:
        k = self.current["index"] if self.current is not None else None
        img = self.sweep.picture(k, self.options.model)
        if img is not None:
            self.controls.plot_image.image = img

    def _show_status(self) -> None:
        self.controls.status.content = status_text(self.runner, self.current, frames=len(self.reader),
                                                   overridden=bool(self.controls.override.value),
                                                   processed=self.frames_processed)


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
