"""The viewer's threads: the job queue its one worker drains, the playback that moves the frame slider,
and the background sweep that estimates the whole sequence for the plot.

One worker does all the computing, in order, so the page never sees a
half-updated runner: the controls only post jobs (``frame``, ``options``,
``place``, ``display``) and the worker coalesces them, the latest value of a
control winning. Between jobs the worker steps the :class:`Sweep`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import viser
from numpy.typing import NDArray

from ..pipeline import Runner, SunTracker, iter_estimates, make_estimator
from ..report import EstimatesPlot
from ..scene import EstimationOptions, Scene

SWEEP_PLOT_EVERY = 6      # redraw the plot every this many frames of the background sweep


class Jobs:
    """Pending work for the worker: a set of job names (posting twice is posting once)."""

    def __init__(self) -> None:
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


class Playback:
    """While playing, moves the frame slider on at ``speed`` frames/s, never ahead of the worker.

    ``frame_shown`` is set by the worker when it has shown a frame.
    """

    def __init__(self, frame_slider: viser.GuiSliderHandle, speed: viser.GuiSliderHandle, jobs: Jobs,
                 frame_shown: threading.Event, frames: int):
        self.playing = False
        self.frame_slider, self.speed = frame_slider, speed
        self.jobs, self.frame_shown, self.frames = jobs, frame_shown, frames
        self.thread = threading.Thread(target=self._loop, name="sunlit-playback", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        n = self.frames
        while not self.jobs.stopped:
            if not self.playing or n < 2:
                time.sleep(0.05)
                continue
            start = time.perf_counter()
            self.frame_shown.clear()
            self.frame_slider.value = (int(self.frame_slider.value) + 1) % n
            self.frame_shown.wait(timeout=30)
            time.sleep(max(0.0, 1.0 / float(self.speed.value) - (time.perf_counter() - start)))


class Sweep:
    """Every frame estimated in the background with a second estimator (same options, same light model),
    one frame per :meth:`step`, for the plot of ``Pa``, ``Pd`` over time: what ``sunlit estimate`` writes.

    ``rows``: the rows the plot shows (given ones from a ``--out`` folder, else the sweep's so far);
    replaced, never grown, so the plot knows when to redraw.
    """

    def __init__(self, scene: Scene, runner: Runner, rows: list[dict] | None = None):
        self.scene, self.runner = scene, runner
        self.rows: list[dict] = rows or []
        self._frames: Iterator[dict] | None = None
        self._new: list[dict] = []
        self._plot: EstimatesPlot | None = None
        self._plot_source: list[dict] | None = None

    @property
    def running(self) -> bool:
        return self._frames is not None

    @property
    def done(self) -> int:
        """Frames estimated by the current sweep."""
        return len(self._new)

    def start(self, options: EstimationOptions) -> None:
        """(Re)start from the first frame with ``options``."""
        runner = self.runner
        estimator = make_estimator(self.scene, runner.prep, runner.light, options=options)
        sun = SunTracker(runner.light, options.sun_tolerance_deg, nodes=False)
        self._frames = iter_estimates(self.scene, estimator, sun, runner.suns, runner.stabilizer)
        self._new = []

    def step(self) -> bool:
        """Estimate one more frame; True when :attr:`rows` was replaced (the plot is to be redrawn)."""
        try:
            self._new.append(next(self._frames))
        except StopIteration:
            self._frames = None
        if self._frames is None or len(self._new) % SWEEP_PLOT_EVERY == 0:
            self.rows = list(self._new)
            return True
        return False

    def picture(self, frame: int | None, model: str) -> NDArray | None:
        """The plot of :attr:`rows` with a line at ``frame`` (None: no rows yet)."""
        rows = self.rows
        if not rows:
            return None
        if self._plot_source is not rows:
            n = len(self.scene.frames.frames)
            title = f"estimates ({model} model)" + ("" if not self.running else f", estimating ... {len(rows)}/{n}")
            self._plot = EstimatesPlot(rows, title=title)
            self._plot_source = rows
        return self._plot.image(frame)
