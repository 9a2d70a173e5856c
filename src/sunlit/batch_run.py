"""Running a batch's chunks on Ray and merging their outputs (SPEC §16; the plan is :mod:`sunlit.batch`).

- Each job is prepared once, in the driver, into its scene's own cache (what
  ``sunlit prepare`` would make); its :class:`~sunlit.prepare.Prepared` is put
  into Ray's object store once and every chunk task of the job reads it from
  there (numpy arrays come back zero-copy, read-only).
- A chunk task builds a :class:`~sunlit.pipeline.Runner` on it, runs its warm-up
  frames unwritten and its own frames written, into ``DIR/NAME/chunks/NNNN/``
  (``estimates.jsonl``, ``composite.mp4``), and ends by writing ``chunk.json``
  atomically: a chunk with a ``chunk.json`` is done and is not run again.
- A failed task is retried (Ray's ``max_retries``); one that fails every time is
  reported with its error in ``batch.json`` and the other jobs go on.
- Each job's chunks, once all done, are merged in order: rows into
  ``DIR/NAME/estimates.csv``/``.jsonl``/``.png``, videos into
  ``DIR/NAME/composite.mp4`` by copying their packets (no re-encoding).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .batch import Chunk, Job
from .io.atomic import atomic_path, write_text

CHUNK_RETRIES = 2


def chunk_dir(out_dir: Path, chunk: Chunk) -> Path:
    return Path(out_dir) / chunk.job / "chunks" / f"{chunk.index:04d}"


def chunk_done(out_dir: Path, chunk: Chunk) -> bool:
    return (chunk_dir(out_dir, chunk) / "chunk.json").is_file()


def run_chunk(scene_path: str, prep, chunk: Chunk, out_dir: str) -> dict:
    """One chunk, in a Ray worker (or here): warm-up frames run unwritten, then its frames written."""
    from .estimate.record import write_estimates
    from .pipeline import RunOutput, Runner, frame_reader
    from .scene import load_scene

    t0 = time.perf_counter()
    scene = load_scene(scene_path)
    runner = Runner(scene, prepared=prep, progress=False)
    reader = frame_reader(scene, keep=1)
    folder = chunk_dir(Path(out_dir), chunk)
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    out = RunOutput(scene, folder, composite=True, save_frames=False, append=False)   # as sunlit run writes
    with out.stack:
        for i in [*chunk.warm, *chunk.frames]:
            frame = scene.frames.frames[i]
            codes, error = reader.read(i)
            rec, composite = runner.process(frame, codes, runner.suns[i], error=error)
            if i in chunk.frames:
                rows.append(rec.row(frame, runner.suns[i]))
                out.row(rows[-1])
                out.frame(i, composite)
    write_estimates(rows, folder)
    record = {"job": chunk.job, "chunk": chunk.index, "frames": [chunk.frames.start, chunk.frames.stop],
              "warm": [chunk.warm.start, chunk.warm.stop], "seconds": time.perf_counter() - t0}
    write_text(folder / "chunk.json", json.dumps(record) + "\n")
    return record


def merge_job(out_dir: Path, job: Job, chunks: list[Chunk]) -> int:
    """The job's chunks merged in order into ``DIR/NAME/``; returns the frames merged."""
    from .estimate.record import read_estimates, write_estimates
    from .report import plot_estimates

    folder = Path(out_dir) / job.name
    rows = [r for c in chunks for r in read_estimates(chunk_dir(out_dir, c))]
    write_estimates(rows, folder)
    plot_estimates(rows, folder / "estimates.png", title=f"{job.name}: batch of {len(chunks)} chunks")
    concat_videos([chunk_dir(out_dir, c) / "composite.mp4" for c in chunks], folder / "composite.mp4")
    return len(rows)


def concat_videos(parts: list[Path], path: Path) -> None:
    """MP4s of one encoder's settings joined by copying their packets (each part starts on a key frame)."""
    import av

    with atomic_path(path) as tmp, av.open(str(tmp), "w", format="mp4") as out:
        stream = None
        offset = 0
        for part in parts:
            with av.open(str(part)) as src:
                vin = src.streams.video[0]
                if stream is None:
                    stream = out.add_stream_from_template(vin)
                last = 0
                for packet in src.demux(vin):
                    if packet.dts is None:
                        continue
                    packet.stream = stream
                    packet.pts += offset
                    packet.dts += offset
                    last = max(last, packet.pts + (packet.duration or 0))
                    out.mux(packet)
                offset = last


def run_batch(jobs: list[Job], chunks: list[Chunk], out_dir: Path, *, workers: int | None = None,
              address: str | None = None, progress: bool = True) -> dict:
    """Run every chunk not yet done on Ray (local with ``workers`` CPUs, or the cluster at ``address``),
    merge each job whose chunks are all done, and write ``DIR/batch.json``."""
    import ray

    from .prepare import prepare

    out_dir = Path(out_dir)
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(max_retries=CHUNK_RETRIES, retry_exceptions=True)(run_chunk)
        t0 = time.perf_counter()
        pending, records, errors = {}, {}, {}
        for job in jobs:
            todo = [c for c in chunks if c.job == job.name and not chunk_done(out_dir, c)]
            if not todo:
                continue
            prep, _ = prepare(job.scene, cache_dir=job.cache_dir, progress=progress)
            ref = ray.put(prep)
            for c in todo:
                pending[remote.remote(str(job.scene_path), ref, c, str(out_dir))] = c
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            c = pending.pop(done[0])
            try:
                records[c.key] = ray.get(done[0])
            except Exception as exc:           # retried CHUNK_RETRIES times already: reported, the rest go on
                errors[c.key] = f"{type(exc).__name__}: {exc}"
            if progress:
                print(f"  {c.key} {'failed' if c.key in errors else 'done'} "
                      f"({len(records) + len(errors)} of {len(records) + len(errors) + len(pending)})", flush=True)
        summary = _summary(jobs, chunks, out_dir, errors, time.perf_counter() - t0)
    finally:
        ray.shutdown()
    write_text(out_dir / "batch.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _summary(jobs: list[Job], chunks: list[Chunk], out_dir: Path, errors: dict[str, str], seconds: float) -> dict:
    out = {"engine": "ray", "seconds": seconds, "jobs": []}
    for job in jobs:
        mine = [c for c in chunks if c.job == job.name]
        failed = {c.key: errors[c.key] for c in mine if c.key in errors}
        frames = merge_job(out_dir, job, mine) if all(chunk_done(out_dir, c) for c in mine) else 0
        spent = sum(json.loads((chunk_dir(out_dir, c) / "chunk.json").read_text())["seconds"]
                    for c in mine if chunk_done(out_dir, c))
        out["jobs"].append({"name": job.name, "chunks": len(mine), "frames": frames, "seconds": spent,
                            "status": "done" if not failed and frames == len(job.frames) else "failed",
                            **({"errors": failed} if failed else {})})
    return out


__all__ = ["run_batch", "run_chunk", "merge_job", "concat_videos", "chunk_dir", "chunk_done"]
