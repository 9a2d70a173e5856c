"""Running a batch's chunks on Ray and merging their outputs (SPEC §16; the plan is :mod:`sunlit.batch`).

- Each job is prepared once, in the driver, into its scene's own cache (what
  ``sunlit prepare`` would make); its :class:`~sunlit.prepare.Prepared` is put
  into Ray's object store once and every chunk task of the job reads it from
  there (numpy arrays come back zero-copy, read-only).
- A chunk task builds a :class:`~sunlit.pipeline.Runner` on it, runs its warm-up
  frames unwritten and its own frames written, into ``DIR/NAME/chunks/NNNN/``
  (``estimates.jsonl``, ``composite.mp4``), and ends by writing ``chunk.json``
  atomically: a chunk with a ``chunk.json`` is done and is not run again.
- A chunk asks Ray for the memory it needs (:func:`~sunlit.batch.chunk_memory`,
  at most the largest node's), so Ray runs at once only as many as a node holds;
  ``chunk.json`` records the worker's measured peak.
- A failed task is retried (Ray's ``max_retries``); one that fails every time is
  reported with its error in ``batch.json`` and the other jobs go on.
- Each job's chunks, once all done, are merged in order: rows into
  ``DIR/NAME/estimates.csv``/``.jsonl``/``.png``, videos into
  ``DIR/NAME/composite.mp4`` by copying their packets (no re-encoding).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path

from .batch import Chunk, Job, chunk_memory
from .io.atomic import atomic_path, write_text
from .linalg import run_alone

CHUNK_RETRIES = 2
PROGRESS_EVERY_S = 0.5       # how often the bar counts the rows the running chunks have written


def chunk_dir(out_dir: Path, chunk: Chunk) -> Path:
    return Path(out_dir) / chunk.job / "chunks" / f"{chunk.index:04d}"


def chunk_done(out_dir: Path, chunk: Chunk) -> bool:
    """Whether the chunk's ``chunk.json`` is there and records its frames (a plan cut otherwise, by
    another ``chunk_frames``, runs again)."""
    try:
        record = json.loads((chunk_dir(out_dir, chunk) / "chunk.json").read_text())
    except (OSError, ValueError):
        return False
    return record.get("frames") == [chunk.frames.start, chunk.frames.stop] and \
        record.get("warm") == [chunk.warm.start, chunk.warm.stop]


def _rows_written(out_dir: Path, chunk: Chunk) -> int:
    """The frames a running chunk has written so far (its ``estimates.jsonl`` lines, warm-up not among them)."""
    try:
        with open(chunk_dir(out_dir, chunk) / "estimates.jsonl", "rb") as f:
            return min(sum(1 for _ in f), len(chunk.frames))
    except OSError:
        return 0


def run_chunk(scene_path: str, prep, chunk: Chunk, out_dir: str, alone: bool = False,
              cache_dir: str | None = None) -> dict:
    """One chunk, in a Ray worker (or here): warm-up frames run unwritten, then its frames written.
    ``alone``: on one core (the chunks fill the cores: matmul's and Embree's threads would only contend).
    ``cache_dir``: the job's prepare cache, where the objects' traced set-up is read (or left for the rest)."""
    from .estimate.record import write_estimates
    from .pipeline import RunOutput, Runner, frame_reader
    from .scene import load_scene

    t0 = time.perf_counter()
    folder = chunk_dir(Path(out_dir), chunk)
    folder.mkdir(parents=True, exist_ok=True)
    worker = _started(folder)
    if alone:
        run_alone()
    scene = load_scene(scene_path)
    runner = Runner(scene, prepared=prep, progress=False, cache_dir=cache_dir)
    reader = frame_reader(scene, keep=1)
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
              "warm": [chunk.warm.start, chunk.warm.stop], "seconds": time.perf_counter() - t0,
              "peak_rss_gb": round(_peak_rss() / 1e9, 3), **worker}
    write_text(folder / "chunk.json", json.dumps(record) + "\n")
    return record


def _peak_rss() -> float:
    """The process's peak resident memory in bytes (a reused worker's: over its tasks so far; the prepared
    arrays it reads from the object store are in it)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0      # Linux gives KiB


def _started(folder: Path) -> dict:
    """Note a chunk's start in ``start.json``: where it runs and its try, counting the tries before it that
    did not end (a killed worker, an interrupted batch)."""
    try:
        tries = int(json.loads((folder / "start.json").read_text())["tries"]) + 1
    except (OSError, ValueError, KeyError, TypeError):
        tries = 1
    worker = {"host": socket.gethostname(), "pid": os.getpid(), "tries": tries}
    write_text(folder / "start.json", json.dumps(worker) + "\n")
    return worker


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
    merge each job whose chunks are all done, and write ``DIR/batch.json``. ``progress``: one bar over
    the frames of every chunk to run, and a line for each chunk that fails."""
    out_dir = Path(out_dir)
    todo = {job.name: [c for c in chunks if c.job == job.name and not chunk_done(out_dir, c)] for job in jobs}
    t0 = time.perf_counter()
    errors: dict[str, str] = {}
    if any(todo.values()):
        _run_chunks(jobs, todo, out_dir, workers, address, progress, errors)
    summary = _summary(jobs, chunks, out_dir, errors, time.perf_counter() - t0)
    write_text(out_dir / "batch.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _run_chunks(jobs: list[Job], todo: dict[str, list[Chunk]], out_dir: Path, workers: int | None,
                address: str | None, progress: bool, errors: dict[str, str]) -> None:
    """Start Ray, put each job's prepared data in its object store once and its chunks to run as tasks;
    wait for them to end, noting in ``errors`` those that failed every try."""
    from concurrent.futures import ThreadPoolExecutor

    import ray

    from .prepare import prepare
    from .progress import Steps

    jobs = [job for job in jobs if todo[job.name]]
    with ThreadPoolExecutor(1) as pool:       # the first job's cache loads while Ray starts
        first = pool.submit(prepare, jobs[0].scene, cache_dir=jobs[0].cache_dir, progress=progress)
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        try:
            prepared = first.result()[0]
        except BaseException:
            ray.shutdown()
            raise
    try:
        remote = ray.remote(max_retries=CHUNK_RETRIES, retry_exceptions=True)(run_chunk)
        pending: dict = {}
        n_chunks = sum(map(len, todo.values()))
        total = sum(len(c.frames) for mine in todo.values() for c in mine)
        alone = n_chunks >= ray.cluster_resources().get("CPU", 1)
        largest = max((n["Resources"].get("memory", 0) for n in ray.nodes() if n.get("Alive")), default=0)
        with Steps(enabled=progress).step(f"{n_chunks} chunks", total=total) as advance:
            shown = finished = 0          # frames on the bar; frames of the chunks done
            for k, job in enumerate(jobs):
                if k and progress:           # (its own bars would fight this one: a cache built here is silent)
                    print(f"  {job.name}: preparing", file=sys.stderr, flush=True)
                prep = prepared if k == 0 else prepare(job.scene, cache_dir=job.cache_dir, progress=False)[0]
                ref = ray.put(prep)
                task = remote.options(memory=_memory_request(job, largest, progress))
                for c in todo[job.name]:
                    with contextlib.suppress(OSError):        # an earlier try's rows (the bar counts them)
                        (chunk_dir(out_dir, c) / "estimates.jsonl").unlink(missing_ok=True)
                    pending[task.remote(str(job.scene_path), ref, c, str(out_dir), alone,
                                        str(job.cache_dir) if job.cache_dir else None)] = c
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_EVERY_S)
                for result in done:
                    c = pending.pop(result)
                    try:
                        ray.get(result)
                        finished += len(c.frames)
                    except Exception as exc:      # retried CHUNK_RETRIES times already: reported, the rest go on
                        errors[c.key] = f"{type(exc).__name__}: {exc}"
                        if progress:
                            print(f"  {c.key} failed: {errors[c.key]}", file=sys.stderr, flush=True)
                now = finished + sum(_rows_written(out_dir, c) for c in pending.values())
                advance(now - shown)
                shown = now
    finally:
        ray.shutdown()


def _memory_request(job: Job, largest: float, progress: bool) -> int:
    """What each of the job's chunks asks Ray for: :func:`chunk_memory`, at most the largest node's memory
    (a task asking more would wait for ever)."""
    need = chunk_memory(job)
    if largest and need > largest:
        if progress:
            print(f"  {job.name}: a chunk needs ~{need / 1e9:.1f} GB, the largest node has {largest / 1e9:.1f} GB "
                  "for tasks: its chunks run one at a time per node", file=sys.stderr, flush=True)
        return int(largest)
    return need


def _summary(jobs: list[Job], chunks: list[Chunk], out_dir: Path, errors: dict[str, str], seconds: float) -> dict:
    out = {"engine": "ray", "seconds": seconds, "jobs": []}
    for job in jobs:
        mine = [c for c in chunks if c.job == job.name]
        failed = {c.key: errors[c.key] for c in mine if c.key in errors}
        frames = merge_job(out_dir, job, mine) if all(chunk_done(out_dir, c) for c in mine) else 0
        records = [json.loads((chunk_dir(out_dir, c) / "chunk.json").read_text()) for c in mine
                   if chunk_done(out_dir, c)]
        peak = max((r.get("peak_rss_gb", 0.0) for r in records), default=0.0)
        out["jobs"].append({"name": job.name, "chunks": len(mine), "frames": frames,
                            "seconds": sum(r["seconds"] for r in records), "peak_rss_gb": peak,
                            "status": "done" if not failed and frames == len(job.frames) else "failed",
                            **({"errors": failed} if failed else {})})
    return out


__all__ = ["run_batch", "run_chunk", "merge_job", "concat_videos", "chunk_dir", "chunk_done"]
