"""A simulated day on a live stream: memory and drops over 24 hours of scene time.

    python benchmarks/live_day.py FOLDER [--seconds 180] [--fps 30]

FOLDER: a courtyard made by ``sunlit bench live --size WxH --keep DIR`` (``DIR/courtyard_WxH``, prepared).
The courtyard's frames are streamed in a loop over loopback TCP and run through ``run_live`` with
``--clock stream`` at ``86400 / seconds``, so the sun goes round once (night included). Prints
``live.json`` every 5 s (seconds, frames, resident memory, sun moves, drops) and the final figures.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

from sunlit.bench_live import _fixture_frames, camera_stream
from sunlit.io.stream import Backoff, encode_fixture
from sunlit.live import LiveOptions, run_live
from sunlit.pipeline import Runner
from sunlit.scene import load_scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", type=Path)
    ap.add_argument("--seconds", type=float, default=180.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=Path("live-day"))
    args = ap.parse_args()
    scene = load_scene(args.folder)
    runner = Runner(scene, cache_dir=args.folder / ".sunlit", progress=False)
    args.out.mkdir(parents=True, exist_ok=True)
    fixture = encode_fixture(_fixture_frames(args.folder), args.out / "camera.ts", fps=args.fps)
    stop = threading.Event()

    def poll():
        while not stop.wait(5):
            try:
                d = json.loads((args.out / "live.json").read_text())
            except (OSError, ValueError):
                continue
            print(round(d["seconds"]), d["frames"], d["rss_mb"], d["sun_moves"], d["dropped"], flush=True)

    watcher = threading.Thread(target=poll)
    watcher.start()
    try:
        with camera_stream(fixture, fps=args.fps, seconds=args.seconds + 10) as url:
            opts = LiveOptions(clock="stream", start=scene.frames.frames[0].time, speed=86400 / args.seconds,
                               duration=args.seconds, fps=args.fps, backoff=Backoff(give_up=30.0))
            st = run_live(scene, args.out, url, opts, runner=runner, log=lambda line: None)
    finally:
        stop.set()
        watcher.join()
    print(f"frames {st.frames}, dropped {st.dropped}, sun moves {st.sun_moves} ({st.sun_late_frames} frames on the "
          f"last state), memory {st.rss_mb}, latency {st.latency_ms}")


if __name__ == "__main__":
    main()
