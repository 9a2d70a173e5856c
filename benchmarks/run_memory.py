"""A run's set-up time and resident memory, without the prepare that ``sunlit bench run`` counts in its peak.

    python benchmarks/run_memory.py FOLDER [--frames 0,1,36,72] [--fresh]

FOLDER: a prepared bundle (``sunlit bench batch --keep DIR`` leaves ``DIR/courtyard_WxH_360``). Loads its
prepare cache, builds the ``Runner`` (reading the objects' cache, or with ``--fresh`` tracing the objects'
set-up and not writing it) and runs the given frames (the sun moves on every 36th). Prints the set-up's
seconds and the process's peak resident memory after each step, as JSON: what one ``sunlit run`` or one
batch chunk holds (a chunk reads the prepared arrays from Ray's object store instead).
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path


def _peak_gb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, 3)       # Linux: KiB


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", type=Path)
    ap.add_argument("--frames", default="0,1,36,72")
    ap.add_argument("--fresh", action="store_true", help="trace the objects' set-up (not read, not written)")
    args = ap.parse_args()

    from sunlit.pipeline import Runner, frame_reader
    from sunlit.prepare import prepare
    from sunlit.scene import load_scene

    scene = load_scene(args.folder)
    prep, _ = prepare(scene, progress=False)
    out = {"folder": str(args.folder), "pixels": scene.camera.camera.width * scene.camera.camera.height,
           "peak_gb_prepared_loaded": _peak_gb()}
    import sunlit.pipeline as pipeline
    if args.fresh and hasattr(pipeline, "load_traced"):   # (code before the objects' cache always traces)
        pipeline.load_traced = lambda *a, **k: None
        pipeline.save_traced = lambda *a, **k: None
    t = time.perf_counter()
    runner = Runner(scene, prepared=prep, progress=False)
    out["setup_s"] = round(time.perf_counter() - t, 2)
    out["peak_gb_after_setup"] = _peak_gb()
    reader = frame_reader(scene, keep=1)
    for i in (int(x) for x in args.frames.split(",")):
        codes, error = reader.read(i)
        runner.process(scene.frames.frames[i], codes, runner.suns[i], error=error)
    out["frames"] = args.frames
    out["peak_gb_after_frames"] = _peak_gb()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
