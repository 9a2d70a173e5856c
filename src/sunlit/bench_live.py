"""``sunlit bench live``: the live loop on a loopback stream, against a plain transcode of it (SPEC §15).

A camera is simulated by a process of its own that sends the courtyard's frames (resampled to the
size, H.264, looped) as MPEG-TS over TCP on 127.0.0.1 at the target rate, without re-encoding. In the
same run, the same stream is read twice: once decoded and encoded again with nothing in between
(the transcode, the baseline: what reading and writing the stream costs on this machine), once
through ``sunlit run --live`` (estimate, composite, the same encoder). The scene clock runs fast
enough (``--clock stream --speed``) for the sun to move several times inside the run, each move built
off the frame path.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import socket
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from .io.images import read_ldr_codes
from .io.stream import Backoff, LiveSource, SegmentWriter, encode_fixture, serve_file
from .live import LiveOptions, SunPath, run_live

SUN_MOVES_WANTED = 4       # sun moves the scene clock's speed is chosen to give inside the run


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def camera_stream(fixture: Path, *, fps: float, seconds: float, port: int | None = None) -> Iterator[str]:
    """A simulated camera: ``fixture``'s packets served at ``fps`` for ``seconds`` on a loopback port (a free
    one unless given), in a process of its own; yields its URL."""
    port = port or free_port()
    proc = multiprocessing.get_context("spawn").Process(target=serve_file, args=(fixture, port),
                                                        kwargs={"rate": fps, "seconds": seconds}, daemon=True)
    proc.start()
    try:
        yield f"tcp://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.join(5)


def transcode(url: str, out_dir: Path, *, seconds: float, fps: float) -> dict:
    """Decode ``url`` and encode it again (the live output's encoder and threads, nothing between) for
    ``seconds`` of frames: the baseline's rate, drops and latency."""
    source = LiveSource(url, backoff=Backoff(give_up=30.0), log=lambda line: None).start()
    writer = SegmentWriter(out_dir, fps, latest=False).start()
    first = None
    try:
        while True:
            f = source.frames.get(timeout=0.25)
            if f is None:
                if source.frames.closed or (first is not None and time.monotonic() - first > seconds + 5):
                    break
                continue
            first = f.arrived if first is None else first
            if f.arrived - first > seconds:
                break
            writer.put(f.codes, f.arrived)
    finally:
        source.stop()
        writer.close()
        last = time.monotonic()
    frames = writer.stats.frames
    span = (last - first) if first is not None else 0.0
    return {"fps": frames / span if span > 0 else 0.0, "frames": frames, "dropped": source.dropped + writer.dropped,
            "latency_ms": writer.stats.latency.summary()}


def _fixture_frames(folder: Path) -> list[np.ndarray]:
    return [np.rint(read_ldr_codes(f) * 255).astype(np.uint8) for f in sorted((folder / "frames").glob("*.png"))]


def bench_live(*, size: tuple[int, int] | None = None, seconds: float = 30.0, fps: float = 30.0,
               out: Path | None = None, small: bool = False, keep: Path | None = None) -> int:
    """``sunlit bench live``: sunlit's live rate, drops, latency and sun moves against the transcode's,
    in the same run (SPEC §15's keys). ``keep``: a folder where the resampled courtyard and its prepared
    cache are kept between runs (set-up at 1080p is minutes)."""
    from .bench import _write_result, kept_courtyard
    from .pipeline import Runner
    from .scene import load_scene

    width, height = size or ((160, 120) if small else (1920, 1080))
    pano_h = 64 if small else 512
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-live-") as tmp:
        folder = kept_courtyard(keep if keep is not None else tmp, width, height, pano_h)
        scene = load_scene(folder)
        print(f"benchmark: live loop on a loopback stream of the courtyard at {width}x{height}, {fps:g} frames/s, "
              f"{seconds:g} s; preparing (not timed) ...", flush=True)
        runner = Runner(scene, cache_dir=folder / ".sunlit", progress=False)
        fixture = encode_fixture(_fixture_frames(folder), Path(tmp) / "camera.ts", fps=fps)
        start = scene.frames.frames[0].time
        path = SunPath(scene)
        tol = runner.options.sun_tolerance_deg
        move_s = (path.when_moved(path.at(start), start, tol) - start).total_seconds()
        speed = SUN_MOVES_WANTED * move_s / seconds
        serve_s = seconds + 20.0                       # the stream outlasts the run (its connection is timed)
        with camera_stream(fixture, fps=fps, seconds=serve_s) as url, _cpu() as base_cpu:
            base_run = transcode(url, Path(tmp) / "transcode", seconds=seconds, fps=fps)
        print(f"  transcode: {base_run['fps']:.1f} frames/s, {base_run['dropped']} dropped, latency p99 "
              f"{base_run['latency_ms']['p99']} ms, {base_cpu['cores']:.2f} cores busy", flush=True)
        with camera_stream(fixture, fps=fps, seconds=serve_s) as url:
            opts = LiveOptions(clock="stream", start=start, speed=speed, duration=seconds, fps=fps,
                               backoff=Backoff(give_up=30.0))
            with _cpu() as live_cpu:
                stats = run_live(scene, Path(tmp) / "live", url, opts, runner=runner, log=lambda line: None)
    result = {"benchmark": "live", "size": [width, height], "target_fps": fps, "seconds": seconds,
              "sunlit_fps": stats.fps, "transcode_fps": base_run["fps"], "dropped": stats.dropped,
              "dropped_reader": stats.dropped_reader, "dropped_writer": stats.dropped_writer,
              "latency_ms": stats.latency_ms, "sun_moves": stats.sun_moves,
              "sun_late_frames": stats.sun_late_frames, "sun_build_ms_median": stats.sun_build_ms_median,
              "process_ms_median": stats.process_ms_median, "frames": stats.frames,
              "scene_speed": speed, "transcode": base_run, "cpu_cores_busy": {"transcode": base_cpu["cores"],
                                                                              "sunlit": live_cpu["cores"]}, "machine": platform.platform(), "cpus": os.cpu_count()}
    lat = stats.latency_ms or {}
    print(f"  sunlit:    {stats.fps:.1f} frames/s ({stats.fps / max(base_run['fps'], 1e-9):.0%} of the transcode), "
          f"{stats.dropped} dropped, latency p50 {lat.get('p50')} / p99 {lat.get('p99')} / max "
          f"{_ms(lat.get('max'))} ms, {stats.sun_moves} sun moves (built in a median {_ms(stats.sun_build_ms_median)} "
          f"ms, {stats.sun_late_frames} frames waited for one), frame work median {_ms(stats.process_ms_median)} ms, "
          f"{live_cpu['cores']:.2f} cores busy")
    _write_result(result, out)
    return 0


@contextmanager
def _cpu() -> Iterator[dict]:
    """This process's CPU time over the block, as cores kept busy (CPU seconds per wall second)."""
    got: dict = {}
    t0, w0 = os.times(), time.monotonic()
    try:
        yield got
    finally:
        t1, w1 = os.times(), time.monotonic()
        got["cores"] = (t1.user + t1.system - t0.user - t0.system) / max(w1 - w0, 1e-9)


def _ms(value) -> str:
    return "-" if value is None else f"{value:.1f}"


__all__ = ["bench_live", "camera_stream", "transcode", "free_port"]
