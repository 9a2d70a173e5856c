"""``sunlit bench batch``: one long sequence run by a sequential ``sunlit run`` and by ``sunlit batch`` on
``N`` workers, in the same run, as a user runs them (issue #16: 360 frames, 2 workers, >= 1.7x).

The sequence is the bundled courtyard resampled to the frame size, its two hours of frames cut into
``frames`` timestamps (its 36 images in turn, each shown at the times nearest it), so the sun moves as
it does over a real time-lapse of that length. It is prepared once, untimed, and its objects' set-up
traced once (the objects' cache a first run leaves, :mod:`sunlit.objects_cache`); each repeat then times
both commands as child processes, wall clock from start to exit (imports, the cache's loading, Ray's
start and the merge included), in alternating order. The CPU time of the sequential run gives the
ceiling of any speed-up on this machine: its cores, over the cores the sequential run already keeps busy.
"""

from __future__ import annotations

import csv
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

TARGET_SPEEDUP = 1.7


def long_sequence(folder: Path, frames: int) -> None:
    """Rewrite the bundle's ``frames.csv`` as ``frames`` timestamps over the same span, each naming the
    image taken nearest it (fewer frames than images: the first ones, the others removed)."""
    path = folder / "frames.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    m = len(rows)
    with open(path, "w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["file", "time"])
        if frames <= m:
            for r in rows[frames:]:
                (folder / r["file"]).unlink()
            out.writerows([r["file"], r["time"]] for r in rows[:frames])
            return
        for k in range(frames):
            x = k * (m - 1) / max(1, frames - 1)
            i = min(int(x), m - 2)
            when = times[i] + (times[i + 1] - times[i]) * (x - i)
            out.writerow([rows[round(x)]["file"], when.isoformat(timespec="seconds")])


def _timed(cmd: list[str]) -> tuple[float, float]:
    """Wall seconds of a child process, and the CPU seconds of it and the children it waited for."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def bench_batch(*, frames: int = 360, workers: int = 2, size: tuple[int, int] | None = None, repeats: int = 3,
                out: Path | None = None, small: bool = False, keep: Path | None = None) -> int:
    """``sunlit bench batch``: the sequence of ``frames`` at ``size`` (default 640x480) by ``sunlit run``
    and by ``sunlit batch --workers N`` (its default chunks: the frames shared out over the workers),
    medians of ``repeats``. ``keep``: a folder where the sequence and its prepared cache are kept."""
    from .bench import _write_result, kept_courtyard
    from .linalg import cores
    from .pipeline import Runner
    from .prepare import prepare
    from .scene import load_scene

    width, height = size or ((160, 120) if small else (640, 480))
    pano_h = 64 if small else 512
    with tempfile.TemporaryDirectory(prefix="sunlit-bench-batch-") as tmp:
        folder = kept_courtyard(keep if keep is not None else tmp, width, height, pano_h, frames=frames)
        print(f"benchmark: the courtyard at {width}x{height}, {frames} frames, sunlit run against sunlit batch "
              f"--workers {workers}, {repeats} repeat(s); preparing (not timed) ...", flush=True)
        prepare(load_scene(folder), progress=False, report=False)
        Runner(load_scene(folder), progress=False)          # writes the objects' cache, as a first run does
        jobs = Path(tmp) / "jobs.toml"
        jobs.write_text(f'[[job]]\nscene = "{folder}"\nname = "sequence"\n')
        sunlit = [sys.executable, "-m", "sunlit"]
        seq, bat, seq_cpu, chunks = [], [], [], None
        for k in range(repeats):
            order = ("run", "batch") if k % 2 == 0 else ("batch", "run")
            for which in order:
                dest = Path(tmp) / f"{which}_{k}"
                if which == "run":
                    wall, cpu = _timed([*sunlit, "run", str(folder), "--out", str(dest), "--quiet"])
                    seq.append(wall)
                    seq_cpu.append(cpu)
                else:
                    wall, _ = _timed([*sunlit, "batch", str(jobs), "--out", str(dest), "--workers", str(workers),
                                      "--quiet"])
                    bat.append(wall)
                    chunks = len(list((dest / "sequence" / "chunks").iterdir()))
            print(f"  repeat {k + 1}: sunlit run {seq[-1]:.1f} s, sunlit batch {bat[-1]:.1f} s", flush=True)
    s, b = statistics.median(seq), statistics.median(bat)
    busy = statistics.median(c / w for c, w in zip(seq_cpu, seq))
    machine = cores()
    result = {"benchmark": "batch", "size": [width, height], "frames": frames, "workers": workers, "chunks": chunks,
              "repeats": repeats, "sequential_s": s, "batch_s": b, "speedup": s / b, "target_speedup": TARGET_SPEEDUP,
              "sequential_cores_busy": busy, "ceiling": min(workers, machine / busy), "cpus": machine,
              "series_s": {"sequential": seq, "batch": bat}, "objects_cache": True, "machine": platform.platform(),
              "load_average": os.getloadavg()[0]}
    print(f"  medians: sunlit run {s:.1f} s, sunlit batch {b:.1f} s ({chunks} chunks): {s / b:.2f}x "
          f"(target {TARGET_SPEEDUP}x)")
    print(f"  the sequential run keeps {busy:.2f} cores busy: on {machine} core(s), {workers} workers can be at "
          f"most {result['ceiling']:.2f}x faster, before any set-up or Ray cost")
    _write_result(result, out)
    return 0


__all__ = ["bench_batch", "long_sequence"]
