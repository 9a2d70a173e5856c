"""``sunlit view SCENE --live URL``: ``sunlit run --live`` with a page that shows it as it happens.

The live loop runs as ``sunlit run --live`` runs it (the same outputs in
``--out DIR``, the same flags) in the main thread, and hands each frame's
estimate and composite to :class:`LivePage`. The page keeps only the latest
frame and the last rows, and a thread of its own sends them to the browser a
few times a second: a slow browser slows the page, never the frames. The page
does not touch the runner (its light model belongs to the live loop and its
sun worker), so it shows what the loop gives: the composite, ``Pa`` and
``Pd`` over time, the sun, the stream's figures.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import deque
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import viser
from numpy.typing import NDArray

from ..live import LiveOptions, LiveStats, run_live
from ..options import EstimationOptions
from ..pipeline import Runner
from ..report import EstimatesPlot
from ..scene import Scene
from ..validate import InputError
from .app import check_port
from .scene3d import Scene3D

PICTURE_EVERY_S = 0.2        # the composite sent at most 5 times a second
PLOT_EVERY_S = 3.0           # the plot re-rendered (matplotlib: ~0.1 s) at most this often
PLOT_ROWS = 3600             # the plot's window: the last hour at one frame a second
SHOWN_WIDTH = 960            # wider composites are scaled down for the page


class LivePage:
    """The page of one live run at ``host:port``: :meth:`shown` is the live loop's per-frame hook."""

    def __init__(self, scene: Scene, runner: Runner, url: str, *, host: str, port: int):
        self.server = viser.ViserServer(host=host, port=port, label="sunlit live", verbose=False)
        if self.server.get_port() != port:         # viser moves on to a free port by itself: we do not
            self.server.stop()
            raise InputError(None, "--port", f"{host}:{port} is already in use (another sunlit view?); "
                             "stop it or choose another port with --port")
        self.host, self.port, self.url_in = host, port, url
        cam = scene.camera.camera
        gui = self.server.gui
        with gui.add_folder("Live"):
            self.status = gui.add_markdown(f"waiting for the first frame of `{url}` ...")
            self.composite = gui.add_image(np.zeros((cam.height, cam.width, 3), np.uint8),
                                           label="composite (latest frame)", format="jpeg", jpeg_quality=85)
            self.plot = gui.add_image(np.full((44, 520, 3), 255, np.uint8), label="Pa, Pd so far", format="png")
        self.view3d = Scene3D(self.server, scene, runner, on_moved=lambda event: None)
        for gizmo in self.view3d.gizmos:           # the live loop's objects stay where scene.toml puts them
            gizmo.visible = False
        self._lock = threading.Lock()
        self._latest: tuple[int, dict, NDArray[np.uint8], NDArray] | None = None
        self.rows: deque[dict] = deque(maxlen=PLOT_ROWS)
        self.frames = 0                            # frames handed over by the loop
        self.pictures = 0                          # composites sent to the page
        self.plots = 0
        self.lines: deque[str] = deque(maxlen=6)   # the stream's last events
        self.ended: str | None = None
        self.errors = 0                            # passes of the page's thread that failed
        self._began = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="sunlit-live-page", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ------------------------------------------------------------------ from the live loop

    def shown(self, rec: Any, row: dict, composite: NDArray[np.uint8], sun: NDArray) -> None:
        """The loop's hook: keep the frame as the latest (no copy: the loop makes a new array per frame)."""
        with self._lock:
            self.frames += 1
            self._latest = (self.frames, row, composite, sun)
            self.rows.append(row)

    def log(self, line: str) -> None:
        """A stream event (from the reader's thread): to stderr as ``sunlit run --live`` logs it, and the
        page's status."""
        print(line, file=sys.stderr, flush=True)
        with self._lock:
            self.lines.append(f"{time.strftime('%H:%M:%S')} {line}")

    def finish(self, stats: LiveStats) -> None:
        """The run ended (``--duration``, a file's end): the page stays up with the last frame."""
        p99 = (stats.latency_ms or {}).get("p99")
        self.ended = (f"ended: {stats.frames} frames in {stats.seconds:.1f} s ({stats.fps:.1f} frames/s), "
                      f"{stats.dropped} dropped" + (f", latency p99 {p99:.0f} ms" if p99 is not None else ""))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self.server.stop()

    # ------------------------------------------------------------------ to the browser

    def _loop(self) -> None:
        state = {"sent": 0, "plotted": 0, "plotted_at": 0.0}
        while not self._stop.wait(PICTURE_EVERY_S):
            try:
                self._update(state)
            except Exception as exc:         # the page must not die silently while the run goes on
                self.errors += 1
                if self.errors == 1:
                    print(f"sunlit view: the page could not be updated: {exc!r}", file=sys.stderr, flush=True)

    def _update(self, state: dict) -> None:
        """One pass of the page's thread: the latest composite and sun, the plot when due, the status."""
        with self._lock:
            latest, frames, lines = self._latest, self.frames, list(self.lines)
            replot = frames != state["plotted"] and time.monotonic() - state["plotted_at"] > PLOT_EVERY_S
            rows = list(self.rows) if replot else None
        if latest is not None and latest[0] != state["sent"]:
            state["sent"], row, composite, sun = latest
            picture = _shown(composite)
            self.composite.image = picture
            self.view3d.show_frame(picture)
            self.view3d.show_sun(sun, datetime.fromisoformat(row["time"]), True)
            self.pictures += 1
        if rows:
            self.plot.image = EstimatesPlot(rows, title=f"live: the last {len(rows)} frames").image(None)
            state["plotted"], state["plotted_at"] = frames, time.monotonic()
            self.plots += 1
        self.status.content = self._status(latest[1] if latest is not None else None, lines)

    def _status(self, row: dict | None, lines: list[str]) -> str:
        head = [f"**live** from `{self.url_in}`: {self.frames} frames in {time.monotonic() - self._began:.0f} s"]
        if row is not None:
            head.append(f"frame {row['frame']} at {row['time']}: Pa ({_rgb(row, 'ambient')}), "
                        f"Pd ({_rgb(row, 'direct')}), {row['status']}")
        if self.ended:
            head.append(self.ended)
        events = "\n".join(f"- {line}" for line in lines)
        return "\n\n".join(head) + (f"\n\n{events}" if events else "")


def _rgb(row: dict, name: str) -> str:
    return ", ".join(f"{float(row[f'{name}_{c}']):.3g}" for c in "rgb")


def _shown(composite: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The composite as the page shows it: at most :data:`SHOWN_WIDTH` wide."""
    h, w = composite.shape[:2]
    if w <= SHOWN_WIDTH:
        return composite
    return cv2.resize(composite, (SHOWN_WIDTH, round(h * SHOWN_WIDTH / w)), interpolation=cv2.INTER_AREA)


def serve_live(scene: Scene, out_dir: Path, url: str, options: LiveOptions, *, host: str = "127.0.0.1",
               port: int = 8080, cache_dir: Path | None = None, estimation: EstimationOptions | None = None,
               progress: bool = True) -> int:
    """Run the live loop on ``url`` with its page at ``host:port``, until Ctrl-C (or SIGTERM); when the run
    ends by itself the page stays up with its last frame. 0 when stopped."""
    def stop(signum, frame):
        raise KeyboardInterrupt

    check_port(host, port)                          # before minutes of set-up, not after
    runner = Runner(scene, cache_dir=cache_dir, options=estimation, progress=progress)
    page = LivePage(scene, runner, url, host=host, port=port)
    print(f"sunlit view: serving {page.url}, live from {url}; outputs in {out_dir} (Ctrl-C to stop)", flush=True)
    before = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stats = run_live(scene, out_dir, url, options, runner=runner, log=page.log, on_frame=page.shown)
        page.finish(stats)
        print(f"sunlit view: {page.ended}; the page stays up (Ctrl-C to stop)", flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        page.close()
        for sig, handler in before.items():
            signal.signal(sig, handler)
    print(f"sunlit view: stopped; the frames done are in {out_dir / 'estimates.csv'}", flush=True)
    return 0


__all__ = ["LivePage", "serve_live"]
