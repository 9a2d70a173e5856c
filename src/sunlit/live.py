"""``sunlit run SCENE --out DIR --live URL`` (SPEC §15): the pipeline on a stream, frame by frame as it comes.

Three threads carry the frames: the reader (:class:`~sunlit.io.stream.LiveSource`), this loop
(estimate, composite), and the encoder (:class:`~sunlit.io.stream.SegmentWriter`). A fourth,
:class:`SunAhead`'s, builds the next sun move's state (visibility, bounce terms, probe sets, the
objects' light and shadows) before it is due, so that no frame waits for a sun move: the sun's path
is known in advance.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .estimate.record import LiveRows, read_estimates, write_estimates
from .io.atomic import write_text
from .io.images import to_levels
from .io.stream import Backoff, LiveFrame, LiveSource, SegmentWriter
from .linalg import run_alone
from .pipeline import Runner, StagedSun, angle_deg, output_folder, sun_at
from .report import found_lines
from .scene import EstimationOptions, Frame, Scene
from .validate import InputError

SUN_KNOT_S = 60.0           # the sun's direction is interpolated between pvlib's at this step (s of scene time)
STATS_EVERY_S = 5.0         # live.json is rewritten this often


class LiveClock:
    """A frame's time (SPEC §15). ``wall``: when it arrived (UTC). ``stream``: ``start + speed * (t - t0)``
    with ``t`` its stream time and ``t0`` the first frame's; a reconnected stream goes on from the last
    frame's time plus the wall time between, times ``speed``."""

    def __init__(self, kind: str, start: datetime | None, speed: float = 1.0):
        self.kind, self.start, self.speed = kind, start, speed
        self._anchor: tuple[int, float, datetime] | None = None    # connection, its first stream time, its time
        self._last: tuple[datetime, float] | None = None           # the last frame's time and arrival

    def time(self, frame: LiveFrame) -> datetime:
        if self.kind == "wall":
            t = frame.wall
        else:
            if self._anchor is None or self._anchor[0] != frame.connection:
                base = self.start if self._last is None else \
                    self._last[0] + timedelta(seconds=self.speed * (frame.arrived - self._last[1]))
                self._anchor = (frame.connection, frame.connection_start if self._last is None
                                else frame.stream_time, base)
            _, t0, base = self._anchor
            t = base + timedelta(seconds=self.speed * (frame.stream_time - t0))
        self._last = (t, frame.arrived)
        return t


class SunPath:
    """The sun's direction at any time of the run: SPA (pvlib) at :data:`SUN_KNOT_S` knots, an hour of
    them at a time, and linear between (the sun's path bends by far less than a millidegree in a minute)."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self._hour: datetime | None = None
        self._knots: NDArray | None = None

    def _ensure(self, t: datetime) -> None:
        hour = t.astimezone(timezone.utc).replace(minute=0, second=0, microsecond=0)
        if hour != self._hour:
            n = int(3600 / SUN_KNOT_S) + 2
            self._knots = sun_at(self.scene, [hour + timedelta(seconds=SUN_KNOT_S * k) for k in range(n)])
            self._hour = hour

    def at(self, t: datetime) -> NDArray[np.float64]:
        self._ensure(t)
        s = (t - self._hour).total_seconds() / SUN_KNOT_S
        k = min(int(s), len(self._knots) - 2)
        d = self._knots[k] * (k + 1 - s) + self._knots[k + 1] * (s - k)
        return d / np.linalg.norm(d)

    def when_moved(self, sun_dir: NDArray, after: datetime, tolerance_deg: float, *,
                   horizon_s: float = 6 * 3600.0) -> datetime:
        """The first time after ``after`` (to a second) at which the sun is more than ``tolerance_deg`` from
        ``sun_dir``: when the next sun state is due."""
        step, t = 30.0, after
        while (t - after).total_seconds() < horizon_s:
            nxt = t + timedelta(seconds=step)
            if angle_deg(self.at(nxt), sun_dir) > tolerance_deg:
                lo, hi = t, nxt
                while (hi - lo).total_seconds() > 1.0:
                    mid = lo + (hi - lo) / 2
                    lo, hi = (mid, hi) if angle_deg(self.at(mid), sun_dir) <= tolerance_deg else (lo, mid)
                return hi
            t = nxt
        return t


class SunAhead:
    """Sun moves off the frame path: while frames flow, a worker thread builds the state of the next
    move (:meth:`Runner.stage_sun`) for the time it is due; the first frame at or past that time swaps it
    in (:meth:`Runner.take_sun`). A state not ready when due is swapped in at the first frame after it
    is (the frames between keep the last one, counted as ``late_frames``); no frame waits for one."""

    def __init__(self, runner: Runner, path: SunPath, tolerance_deg: float):
        self.runner, self.path, self.tolerance_deg = runner, path, tolerance_deg
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sunlit-sun-ahead", initializer=_in_background)
        self.job: Future | None = None
        self.due: datetime | None = None
        self.moves = 0
        self.late_frames = 0
        self.build_s: list[float] = []
        self._step = 0.0            # scene seconds between frames (the last two frames')
        self._last: datetime | None = None

    def begin(self, t: datetime) -> None:
        """The state of the sun at ``t``, built now (before the first frame), and the next one started."""
        staged = self.runner.stage_sun(self.path.at(t))
        self.runner.take_sun(staged)
        self._next(t)

    def frame(self, t: datetime) -> None:
        """Called with each frame's time before it is processed: swap the next state in when due and ready."""
        if self._last is not None:
            self._step = max((t - self._last).total_seconds(), 0.0)
        self._last = t
        if self.due is None or t < self.due - timedelta(seconds=self._step / 2):
            return
        if not self.job.done():
            self.late_frames += 1
            return
        staged, seconds = self.job.result()
        self.build_s.append(seconds)
        self.runner.take_sun(staged)
        self.moves += 1
        self._next(max(t, self.due))

    def _next(self, t: datetime) -> None:
        """Start building the next state: for when the sun will have moved ``tolerance_deg`` or, when frames
        are further apart than that (a time-lapse replayed), for the next frame's time."""
        current = self.runner.sun.state.sun_dir
        due = max(self.path.when_moved(current, t, self.tolerance_deg), t + timedelta(seconds=self._step))
        self.due = due
        self.job = self.pool.submit(self._build, self.path.at(due))

    def _build(self, sun_dir: NDArray) -> tuple[StagedSun, float]:
        t0 = time.perf_counter()
        return self.runner.stage_sun(sun_dir), time.perf_counter() - t0

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


SUN_AHEAD_NICE = 10    # the sun worker's niceness: the frames' threads first (Linux: per thread)


def _in_background() -> None:
    """The sun worker's thread: lower priority than the frames' threads, and its sparse products and rays
    on itself alone (not on every core, which would take the cores from the frames while a move is built)."""
    run_alone()
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + SUN_AHEAD_NICE))
    except (AttributeError, OSError):          # not Linux, or not allowed: the build only takes longer to yield
        pass


@dataclass
class LiveStats:
    """``live.json``: what a live run did, rewritten every few seconds and at its end."""

    url: str
    clock: str
    frames: int = 0
    dropped: int = 0              # frames decoded that were never processed or never encoded
    dropped_reader: int = 0
    dropped_writer: int = 0
    connections: int = 0
    sun_moves: int = 0
    sun_late_frames: int = 0
    sun_build_ms_median: float | None = None
    seconds: float = 0.0          # since the run began (connecting included)
    fps: float = 0.0              # frames processed over the time since the first one arrived
    rss_mb: dict | None = None    # the process's resident memory at the first frame and now
    process_ms_median: float | None = None
    latency_ms: dict | None = None
    events: list | None = None


def _median_ms(values: list[float]) -> float | None:
    return float(np.median(values) * 1e3) if values else None


@dataclass
class LiveOptions:
    """How a live run reads and what it writes: ``clock`` ``wall`` or ``stream`` (with ``start`` and
    ``speed``), ``duration`` in wall seconds (None: until Ctrl-C), the segments' length, the estimates'
    per-frame reconstruction error, the reader's backoff, and whether to go on from DIR's rows."""

    clock: str = "wall"
    start: datetime | None = None
    speed: float = 1.0
    duration: float | None = None
    segment_seconds: float = 60.0
    reconstruction: bool = True
    backoff: Backoff | None = None
    resume: bool = False
    fps: float = 30.0             # the output's rate until the stream gives its own
    start_given: bool = False     # --start was given (else a resumed stream clock goes on from DIR's rows)


def live_options(scene: Scene, *, clock: str = "wall", start: str | None = None, speed: float = 1.0,
                 duration: float | None = None, **kwargs) -> LiveOptions:
    """The command line's live flags checked (an :class:`InputError` naming the flag)."""
    if clock not in ("wall", "stream"):
        raise InputError(scene.root, "--clock", f"is {clock!r}: give wall or stream")
    if not (speed > 0 and math.isfinite(speed)):
        raise InputError(scene.root, "--speed", f"is {speed}: give a positive number")
    if duration is not None and not duration > 0:
        raise InputError(scene.root, "--duration", f"is {duration}: give a positive number of seconds")
    seg = kwargs.get("segment_seconds", 60.0)
    if not (seg > 0 and math.isfinite(seg)):
        raise InputError(scene.root, "--segment-seconds", f"is {seg}: give a positive number of seconds")
    if clock == "wall" and (start is not None or speed != 1.0):
        raise InputError(scene.root, "--start" if start is not None else "--speed",
                         "is for --clock stream: with --clock wall a frame's time is when it arrived")
    t0 = None
    if start is not None:
        from .solar import parse_time
        try:
            t0 = parse_time(start, timezone=scene.site.timezone, what="--start")
        except ValueError as exc:
            raise InputError(scene.root, "--start", str(exc)) from None
    elif clock == "stream":
        t0 = scene.frames.frames[0].time       # the scene's first frame: a recorded day replayed
    return LiveOptions(clock=clock, start=t0, speed=speed, duration=duration, start_given=start is not None, **kwargs)


def run_live(scene: Scene, out_dir: Path, url: str, options: LiveOptions, *, cache_dir: Path | None = None,
             estimation: EstimationOptions | None = None, progress: bool = True, runner: Runner | None = None,
             log=None, on_frame=None) -> LiveStats:
    """Estimate and composite the frames of ``url`` as they come, until ``options.duration`` or Ctrl-C.

    Writes under ``out_dir``: ``estimates.csv``/``.jsonl`` appended per frame, ``segments/NNNNNN.mp4`` (in
    ``segments.csv``), ``latest.jpg``, ``live.json`` (:class:`LiveStats`). ``on_frame(rec, row, composite,
    sun_dir)`` gets each frame's estimate, row, 8-bit composite (new per frame) and sun; it must not wait.

    Raises :class:`InputError` when the URL gives no frame within the backoff's ``give_up`` seconds, or
    frames of another size than the camera's.
    """
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    out_dir = output_folder(out_dir)
    cam = scene.camera.camera
    if runner is None:
        runner = Runner(scene, cache_dir=cache_dir, options=estimation, progress=progress)
    for line in found_lines(runner.prep.info):
        log(line)
    for w in runner.warnings:
        log(f"warning: {w}")
    first_index, start = _resumed(out_dir, options)
    clock = LiveClock(options.clock, start, options.speed)
    path = SunPath(scene)
    ahead = SunAhead(runner, path, runner.options.sun_tolerance_deg)
    stats = LiveStats(url=url, clock=options.clock)
    ahead.begin(start or datetime.now(timezone.utc))       # the first sun state, before any frame
    source = LiveSource(url, backoff=options.backoff, log=log)
    writer = SegmentWriter(out_dir, options.fps, segment_seconds=options.segment_seconds, append=first_index > 0)
    process_s: list[float] = []
    began = time.monotonic()
    last_stats = began
    n = first_index
    first = None                  # the first frame's arrival and the memory then
    with LiveRows(out_dir, append=first_index > 0) as rows:
        try:
            source.start()
            while options.duration is None or time.monotonic() - began < options.duration:
                if writer.error is not None:          # the encoder stopped (a full disk, say): stop with it
                    raise RuntimeError(f"the live output's encoder stopped: {writer.error}") from writer.error
                f = source.frames.get(timeout=0.25)
                if f is None:
                    if source.frames.closed:
                        break
                    continue
                if not writer.started:                # the stream's own rate: its key frames a second apart
                    writer.fps = source.rate or writer.fps
                    writer.start()
                if f.codes.shape[:2] != (cam.height, cam.width):
                    raise InputError(url, "--live", f"frames are {f.codes.shape[1]}x{f.codes.shape[0]}, the "
                                     f"camera is {cam.width}x{cam.height}: give the camera's stream")
                first = first or (f.arrived, _rss_mb())
                t0 = time.perf_counter()
                t = clock.time(f)
                ahead.frame(t)
                frame = Frame(index=n, time=t)
                codes = f.codes if runner.stabilizer is None else f.codes * np.float32(1.0 / 255.0)
                rec, out = runner.process(frame, codes, runner.sun.state.sun_dir,
                                          reconstruction=options.reconstruction)
                row, levels = rec.row(frame, path.at(t)), to_levels(out)
                rows.write(row)
                writer.put(levels, f.arrived)
                if on_frame is not None:
                    on_frame(rec, row, levels, runner.sun.state.sun_dir)
                process_s.append(time.perf_counter() - t0)
                del process_s[:-1000]
                n += 1
                if time.monotonic() - last_stats > STATS_EVERY_S:
                    _write_stats(out_dir, _fill(stats, n - first_index, began, first, source, writer, ahead, process_s))
                    last_stats = time.monotonic()
        finally:
            source.stop()
            writer.close()
            ahead.close()
            _write_stats(out_dir, _fill(stats, n - first_index, began, first, source, writer, ahead, process_s))
    if source.error and stats.frames == 0:
        raise InputError(url, "--live", source.error)
    if writer.error is not None:
        raise RuntimeError(f"the live output's encoder stopped: {writer.error}") from writer.error
    return stats


def _resumed(out_dir: Path, options: LiveOptions) -> tuple[int, datetime | None]:
    """With ``--resume``: the next frame's number after DIR's rows (both files rewritten from the complete
    ones first: a run killed mid-line leaves no damaged line for the appended rows to follow), and for a
    stream clock without ``--start``, the time to go on from: the last row's, plus the wall time since it
    was written times the speed. Otherwise 0 and ``options.start``."""
    if not (options.resume and (out_dir / "estimates.jsonl").is_file()):
        return 0, options.start
    done = read_estimates(out_dir)
    write_estimates(done, out_dir)
    if not done:
        return 0, options.start
    start = options.start
    if options.clock == "stream" and not options.start_given:     # as over a reconnect: the wall gap x speed
        gap = max(time.time() - (out_dir / "estimates.jsonl").stat().st_mtime, 0.0)
        start = datetime.fromisoformat(done[-1]["time"]) + timedelta(seconds=options.speed * gap)
    return int(done[-1]["frame"]) + 1, start


def _rss_mb() -> float:
    """The process's resident memory now (Linux's /proc; NaN elsewhere)."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return math.nan


def _fill(stats: LiveStats, frames: int, began: float, first: tuple[float, float] | None, source: LiveSource,
          writer: SegmentWriter, ahead: SunAhead, process_s: list[float]) -> LiveStats:
    now = time.monotonic()
    stats.frames = frames
    stats.seconds = now - began
    stats.fps = frames / (now - first[0]) if first is not None and now > first[0] else 0.0
    stats.rss_mb = {"first_frame": first[1], "now": _rss_mb()} if first is not None else None
    stats.dropped_reader, stats.dropped_writer = source.dropped, writer.dropped
    stats.dropped = source.dropped + writer.dropped
    stats.connections = source.stats.connections
    stats.sun_moves, stats.sun_late_frames = ahead.moves, ahead.late_frames
    stats.sun_build_ms_median = _median_ms(ahead.build_s[-100:])
    stats.process_ms_median = _median_ms(process_s)
    stats.latency_ms = writer.stats.latency.summary()
    stats.events = list(source.stats.events)
    return stats


def _write_stats(out_dir: Path, stats: LiveStats) -> None:
    write_text(out_dir / "live.json", json.dumps(asdict(stats), indent=2) + "\n")


__all__ = ["LiveClock", "SunPath", "SunAhead", "LiveStats", "LiveOptions", "live_options", "run_live"]
