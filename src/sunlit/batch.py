"""``sunlit batch JOBS.toml --out DIR``: many scenes and long sequences cut into chunks (SPEC §16).

This module is the plan: the jobs file read and checked (every problem an
:class:`~sunlit.validate.InputError` naming the file and the job's key, before
anything runs), each job's frames cut into chunks of ``chunk_frames``, and
each chunk's warm-up: the frames before its range that it re-runs, unwritten,
so that its estimator starts from the state a sequential run would have had
there. Running the chunks (on Ray) and merging their outputs build on it.

JOBS.toml::

    [defaults]                 # optional: any job key but scene and name
    chunk_frames = 120

    [[job]]
    scene = "courtyard"        # a bundle folder (or its scene.toml), relative to this file
    name = "courtyard"         # the output folder DIR/NAME (default: the scene folder's name)
    frames = "0:360"           # optional: frames A to B - 1 (default: all)
    chunk_frames = 12          # optional (default: the frames shared out evenly over the workers, at most 1000)
    warm_frames = 4            # optional: frames re-run before each chunk's range
    cache = "prepared"         # optional: the prepare cache folder (default SCENE/.sunlit), shared by the chunks
    memory_gb = 4              # optional: the memory one chunk needs (default: estimated from the camera's size)

Ray runs as many chunks at once on a node as its CPUs and its memory allow:
each chunk asks for :func:`chunk_memory` (the prepared data is not in it: it
sits once in the object store).
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .scene import Scene, load_scene
from .validate import InputError, expect_number, expect_string

MAX_DEFAULT_CHUNK = 1000       # frames: a chunk's Runner set-up (seconds) is then a few % of its work, and an
                               # interrupt loses at most this many frames' work per worker
DEFAULT_WARM_FRAMES = 4        # frames a chunk re-runs before its range (the estimator's filters settle)
CHUNK_MEMORY_BASE = 0.3e9     # bytes a chunk's worker needs besides the prepared data, measured on the
CHUNK_MEMORY_PER_PIXEL = 1.6e3  # courtyard (peak less the prepared data: 0.31, 0.74, 3.43 GB at 320x240,
                               # 640x480, 1920x1080), rounded up: the light model's per-pixel operators and
                               # the objects' contact rays grow with the camera's pixels
JOB_KEYS = {"scene", "name", "frames", "chunk_frames", "warm_frames", "cache", "memory_gb"}
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
RANGE = re.compile(r"^\s*(\d*)\s*:\s*(\d*)\s*$")


@dataclass(frozen=True)
class Job:
    """One scene's frames to run: ``frames`` of its bundle, in chunks of ``chunk_frames``."""

    name: str
    scene_path: Path
    scene: Scene
    frames: range
    chunk_frames: int | None       # None: cut for the workers (:func:`plan`)
    warm_frames: int
    cache_dir: Path | None = None
    memory_gb: float | None = None   # None: :func:`chunk_memory` estimates it


@dataclass(frozen=True)
class Chunk:
    """A piece of a job: it runs ``warm`` (not written) then ``frames`` (written), in order."""

    job: str
    index: int
    frames: range
    warm: range

    @property
    def key(self) -> str:
        """The chunk's name in outputs and logs: ``JOB/NNNN``."""
        return f"{self.job}/{self.index:04d}"


def load_jobs(path: str | Path) -> list[Job]:
    """Read and check ``JOBS.toml``: every scene loads, names are unique folder names, ranges lie within
    their scene's frames. Raises :class:`InputError` naming the file and the key (``job[2].frames``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "jobs file not found")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, f"not valid TOML: {exc}") from None
    unknown = set(raw) - {"job", "defaults"}
    if unknown:
        raise InputError(path, sorted(unknown)[0], "unknown table: a jobs file has [defaults] and [[job]] tables")
    defaults = raw.get("defaults", {})
    if not isinstance(defaults, dict) or {"scene", "name"} & set(defaults) or set(defaults) - JOB_KEYS:
        raise InputError(path, "defaults", f"a table of job keys other than scene and name "
                         f"({', '.join(sorted(JOB_KEYS - {'scene', 'name'}))})")
    tables = raw.get("job")
    if not isinstance(tables, list) or not tables:
        raise InputError(path, "job", "no [[job]] tables: give at least one, with its scene")
    jobs: list[Job] = []
    for i, table in enumerate(tables):
        jobs.append(_job(path, i, {**defaults, **table}))
    seen: dict[str, int] = {}
    for i, job in enumerate(jobs):
        if job.name in seen:
            raise InputError(path, f"job[{i}].name", f"{job.name!r} is also job[{seen[job.name]}]'s: each job "
                             "writes DIR/NAME, so names must differ (give name = ...)")
        seen[job.name] = i
    return jobs


def _job(path: Path, i: int, table: dict[str, Any]) -> Job:
    key = f"job[{i}]"
    unknown = set(table) - JOB_KEYS
    if unknown:
        raise InputError(path, f"{key}.{sorted(unknown)[0]}", f"unknown key (a job has {', '.join(sorted(JOB_KEYS))})")
    if "scene" not in table:
        raise InputError(path, f"{key}.scene", "missing: the scene bundle folder, relative to the jobs file")
    scene_path = (path.parent / expect_string(table["scene"], path, f"{key}.scene")).resolve()
    if not (scene_path.is_dir() and (scene_path / "scene.toml").is_file()) and not scene_path.is_file():
        raise InputError(path, f"{key}.scene", f"no scene bundle at {scene_path} (a folder holding scene.toml)")
    scene = load_scene(scene_path)                     # its own problems name its own scene.toml
    name = expect_string(table.get("name", scene.root.name), path, f"{key}.name")
    if not NAME.match(name):
        raise InputError(path, f"{key}.name", f"{name!r}: letters, digits, '.', '_' and '-' (a folder name)")
    n = len(scene.frames.frames)
    frames = _frame_range(table.get("frames"), n, path, f"{key}.frames")
    chunk = table.get("chunk_frames")
    if chunk is not None:
        chunk = int(expect_number(chunk, path, f"{key}.chunk_frames", integer=True, lo=1))
    warm = int(expect_number(table.get("warm_frames", DEFAULT_WARM_FRAMES), path, f"{key}.warm_frames",
                             integer=True, lo=0))
    cache = (path.parent / expect_string(table["cache"], path, f"{key}.cache")).resolve() if "cache" in table else None
    if cache is not None and cache.exists() and not cache.is_dir():
        raise InputError(path, f"{key}.cache", f"{cache} is a file: give a folder for the prepare cache")
    memory = table.get("memory_gb")
    if memory is not None:
        memory = float(expect_number(memory, path, f"{key}.memory_gb", positive=True))
    return Job(name, scene_path, scene, frames, chunk, warm, cache, memory)


def _frame_range(value: Any, n: int, path: Path, key: str) -> range:
    """``"A:B"`` (frames A to B - 1; either end may be left out) within the scene's ``n`` frames."""
    if value is None:
        return range(n)
    m = RANGE.match(value) if isinstance(value, str) else None
    if m is None:
        raise InputError(path, key, f"expected \"A:B\" (frames A to B - 1, e.g. \"0:360\"), got {value!r}")
    a = int(m.group(1)) if m.group(1) else 0
    b = int(m.group(2)) if m.group(2) else n
    if not a < b <= n:
        raise InputError(path, key, f"{value!r}: the scene has {n} frames (0 to {n - 1}); give A < B <= {n}")
    return range(a, b)


def chunk_frames(job: Job, workers: int) -> int:
    """The job's ``chunk_frames``, or by default its frames shared out evenly over ``workers`` (each
    chunk pays a set-up of a few seconds, so fewer chunks is faster) in chunks of at most
    :data:`MAX_DEFAULT_CHUNK` frames."""
    if job.chunk_frames is not None:
        return job.chunk_frames
    n = len(job.frames)
    rounds = -(-n // (max(1, workers) * MAX_DEFAULT_CHUNK))       # the chunks per worker
    return -(-n // (max(1, workers) * rounds))


def chunk_memory(job: Job) -> int:
    """The bytes one of the job's chunks asks Ray for: its ``memory_gb``, else :data:`CHUNK_MEMORY_BASE` and
    :data:`CHUNK_MEMORY_PER_PIXEL` per camera pixel (``chunk.json`` records each chunk's measured peak)."""
    if job.memory_gb is not None:
        return int(job.memory_gb * 1e9)
    camera = job.scene.camera.camera
    return int(CHUNK_MEMORY_BASE + CHUNK_MEMORY_PER_PIXEL * camera.width * camera.height)


def plan(jobs: list[Job], workers: int = 1) -> list[Chunk]:
    """Every job's chunks, in order: :func:`chunk_frames` frames each (the last may be shorter), each after
    up to ``warm_frames`` frames of its job's range re-run unwritten (none for a job's first chunk)."""
    chunks = []
    for job in jobs:
        size = chunk_frames(job, workers)
        starts = range(job.frames.start, job.frames.stop, size)
        for k, a in enumerate(starts):
            b = min(a + size, job.frames.stop)
            w = max(job.frames.start, a - job.warm_frames)
            chunks.append(Chunk(job.name, k, range(a, b), range(w, a)))
    return chunks


def plan_lines(jobs: list[Job], chunks: list[Chunk]) -> list[str]:
    """``sunlit batch --dry-run``'s plan: per job its scene, frames and chunks; the totals."""
    lines = []
    for job in jobs:
        mine = [c for c in chunks if c.job == job.name]
        warm = sum(len(c.warm) for c in mine)
        size = max(len(c.frames) for c in mine)
        memory = "" if job.memory_gb is not None else " (estimated: memory_gb sets it)"
        lines.append(f"{job.name}: {job.scene_path} frames {job.frames.start}:{job.frames.stop} "
                     f"({len(job.frames)}), {len(mine)} chunk(s) of {size}, "
                     f"{warm} warm-up frame(s) re-run, {chunk_memory(job) / 1e9:.1f} GB per chunk{memory}")
        for c in mine:
            lines.append(f"  {c.key}: frames {c.frames.start}:{c.frames.stop}"
                         + (f" after {c.warm.start}:{c.warm.stop}" if len(c.warm) else ""))
    total = sum(len(c.frames) for c in chunks)
    lines.append(f"{len(jobs)} job(s), {len(chunks)} chunk(s), {total} frames")
    return lines


__all__ = ["Job", "Chunk", "load_jobs", "chunk_frames", "chunk_memory", "plan", "plan_lines"]
