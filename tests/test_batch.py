"""sunlit batch (SPEC §16): the jobs file and the plan of chunks; the chunks on Ray, merged, resumed, retried."""

import subprocess
import sys
from pathlib import Path

import pytest

from sunlit.batch import load_jobs, plan
from sunlit.validate import InputError


def _jobs(tmp_path, text):
    f = tmp_path / "jobs.toml"
    f.write_text(text)
    return f


def test_two_scenes_in_chunks_of_12_cover_every_frame_once_in_order(courtyard, tmp_path):
    f = _jobs(tmp_path, f'[defaults]\nchunk_frames = 12\n\n[[job]]\nscene = "{courtyard}"\n\n'
                        f'[[job]]\nscene = "{courtyard}"\nname = "second"\nframes = "5:31"\nwarm_frames = 3\n')
    jobs = load_jobs(f)
    assert [j.name for j in jobs] == [courtyard.name, "second"]
    chunks = plan(jobs)
    for job in jobs:
        mine = [c for c in chunks if c.job == job.name]
        assert [i for c in mine for i in c.frames] == list(job.frames)      # every frame once, in order
        assert all(len(c.frames) <= 12 for c in mine) and len(mine[0].warm) == 0
        for c in mine[1:]:                           # the frames just before, re-run unwritten
            assert c.warm.stop == c.frames.start and len(c.warm) == job.warm_frames
    assert [c.key for c in chunks if c.job == "second"] == ["second/0000", "second/0001", "second/0002"]


@pytest.mark.parametrize("body, key", [
    ('[[job]]\nscene = "nowhere"\n', "job[0].scene"),
    ('[[job]]\nscene = "{c}"\n[[job]]\nscene = "{c}"\n', "job[1].name"),
    ('[[job]]\nscene = "{c}"\nframes = "10:99"\n', "job[0].frames"),
    ('[[job]]\nscene = "{c}"\nframes = "20:10"\n', "job[0].frames"),
    ('[[job]]\nscene = "{c}"\nframes = "all"\n', "job[0].frames"),
    ('[[job]]\nscene = "{c}"\nchunk_frames = 0\n', "job[0].chunk_frames"),
    ('[[job]]\nscene = "{c}"\nmemory_gb = 0\n', "job[0].memory_gb"),
    ('[[job]]\nscene = "{c}"\nmemory_gb = "4G"\n', "job[0].memory_gb"),
    ('[[job]]\nscene = "{c}"\nname = "../up"\n', "job[0].name"),
    ('[[job]]\nscene = "{c}"\nchunk = 3\n', "job[0].chunk"),
    ('[defaults]\nscene = "x"\n[[job]]\nscene = "{c}"\n', "defaults"),
    ('title = "x"\n', "title"),
    ('[[job]\n', None),
])
def test_a_bad_jobs_file_is_exit_2_naming_the_key_before_anything_runs(courtyard, tmp_path, body, key):
    f = _jobs(tmp_path, body.replace("{c}", str(courtyard)))
    with pytest.raises(InputError) as err:
        load_jobs(f)
    assert err.value.key == key
    p = subprocess.run([sys.executable, "-m", "sunlit", "batch", str(f), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr and not (tmp_path / "out").exists()


def test_a_job_without_chunk_frames_is_shared_out_over_the_workers(courtyard, tmp_path):
    from sunlit.batch import MAX_DEFAULT_CHUNK, Job, chunk_frames

    jobs = load_jobs(_jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\n'))
    assert [len(c.frames) for c in plan(jobs, workers=2)] == [18, 18]
    assert [len(c.frames) for c in plan(jobs, workers=5)] == [8, 8, 8, 8, 4]
    long = Job("year", jobs[0].scene_path, jobs[0].scene, range(500_000), None, 4)
    size = chunk_frames(long, 2)
    assert size <= MAX_DEFAULT_CHUNK and -(-500_000 // size) % 2 == 0     # whole rounds over the two workers
    assert chunk_frames(long, 3) <= MAX_DEFAULT_CHUNK


def test_a_chunk_asks_for_the_memory_its_camera_s_size_needs_or_the_job_s_memory_gb(courtyard, tmp_path):
    from dataclasses import replace

    from sunlit.batch import chunk_memory

    job = load_jobs(_jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\n'))[0]
    cam = job.scene.camera.camera
    big = replace(job.scene, camera=replace(job.scene.camera, camera=replace(cam, width=cam.width * 3,
                                                                             height=cam.height * 3)))
    assert chunk_memory(replace(job, scene=big)) > 2 * chunk_memory(job) > 0
    assert chunk_memory(replace(job, memory_gb=2.5)) == 2_500_000_000


def test_a_ray_address_that_nothing_answers_is_exit_2(courtyard, tmp_path):
    import socket

    with socket.socket() as s:          # a port just freed: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    f = _jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\n')
    for address, said in ((f"127.0.0.1:{port}", "no Ray head answers"), ("nowhere", "HOST:PORT")):
        p = subprocess.run([sys.executable, "-m", "sunlit", "batch", str(f), "--out", str(tmp_path / "out"),
                            "--ray", address], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and said in p.stderr and "--ray" in p.stderr and "Traceback" not in p.stderr


def test_dry_run_prints_the_plan(courtyard, tmp_path):
    f = _jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\nchunk_frames = 10\n')
    p = subprocess.run([sys.executable, "-m", "sunlit", "batch", str(f), "--out", str(tmp_path / "out"), "--dry-run"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert f"{courtyard.name}/0003: frames 30:36 after 26:30" in p.stdout
    assert p.stdout.strip().endswith("1 job(s), 4 chunk(s), 36 frames")
    assert "GB per chunk (estimated: memory_gb sets it)" in p.stdout


# ---------------------------------------------------------------- on Ray

def _ratio(rows):
    import numpy as np

    return np.array([np.mean([r[f"direct_{c}"] for c in "rgb"]) / np.mean([r[f"ambient_{c}"] for c in "rgb"])
                     for r in rows])


@pytest.fixture(scope="module")
def sequential(courtyard, cache, tmp_path_factory):
    from sunlit.pipeline import run_estimate
    from sunlit.scene import load_scene

    return run_estimate(load_scene(courtyard), tmp_path_factory.mktemp("seq"), cache_dir=cache, progress=False)


@pytest.fixture(scope="module")
def second_scene(courtyard, tmp_path_factory):
    """Another scene: the courtyard as a real camera gives it (JPEG, noise, white balance and exposure per
    frame, shake, a survey's pose error; tools/degrade_fixture.py), prepared, and its sequential estimates."""
    from sunlit.pipeline import run_estimate
    from sunlit.prepare import prepare
    from sunlit.scene import load_scene

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    import degrade_fixture

    bundle = tmp_path_factory.mktemp("mild") / "mild"
    degrade_fixture.degrade(courtyard, bundle, degrade_fixture.PRESETS["mild"], seed=0)
    scene = load_scene(bundle)
    prepare(scene, progress=False, report=False)
    return bundle, run_estimate(scene, tmp_path_factory.mktemp("seq_mild"), progress=False)


def test_two_scenes_on_a_local_ray_merge_like_their_sequential_runs_and_resume(courtyard, cache, sequential,
                                                                                second_scene, tmp_path):
    import av
    import numpy as np

    from sunlit.batch_run import chunk_dir, run_batch
    from sunlit.estimate.record import read_estimates

    mild, mild_rows = second_scene
    f = _jobs(tmp_path, f'[defaults]\nchunk_frames = 12\n\n[[job]]\nscene = "{courtyard}"\nname = "a"\n'
                        f'cache = "{cache}"\n\n[[job]]\nscene = "{mild}"\nname = "b"\nframes = "6:30"\n')
    jobs = load_jobs(f)
    chunks = plan(jobs)
    out = tmp_path / "out"
    summary = run_batch(jobs, chunks, out, workers=2, progress=False)
    assert summary["engine"] == "ray" and [j["status"] for j in summary["jobs"]] == ["done", "done"]
    for job, alone in zip(jobs, (sequential, mild_rows)):
        rows = read_estimates(out / job.name)
        assert [r["frame"] for r in rows] == list(job.frames)            # every frame once, in order
        seq = [alone[i] for i in job.frames]
        merged, alone_median = np.median(_ratio(rows)), np.median(_ratio(seq))
        worst = np.max(np.abs(_ratio(rows) / _ratio(seq) - 1))
        print(f"{job.name}: median Pd/Pa batch {merged:.4f}, sequential {alone_median:.4f}; "
              f"per frame at most {worst:.2%}")
        assert abs(merged / alone_median - 1) < 0.01
        assert worst < 0.01      # each frame draws its own samples: a chunk's frames are the run's, once warm
        with av.open(str(out / job.name / "composite.mp4")) as c:
            assert sum(1 for _ in c.decode(video=0)) == len(job.frames)
    # resumed: only the chunk whose record is gone runs again
    redo = chunks[1]
    (chunk_dir(out, redo) / "chunk.json").unlink()
    stamps = {c.key: (chunk_dir(out, c) / "chunk.json").stat().st_mtime_ns for c in chunks if c is not redo}
    run_batch(jobs, chunks, out, workers=2, progress=False)
    assert (chunk_dir(out, redo) / "chunk.json").is_file()
    assert stamps == {c.key: (chunk_dir(out, c) / "chunk.json").stat().st_mtime_ns for c in chunks if c is not redo}


def test_a_batch_joins_a_ray_head_by_address(courtyard, cache, tmp_path):
    import shutil
    import socket

    from sunlit.batch_run import run_batch

    ray_cli = shutil.which("ray") or str(Path(sys.executable).parent / "ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    subprocess.run([ray_cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
                    "--include-dashboard=false"], check=True, capture_output=True, timeout=120)
    try:
        # a chunk asking more memory than the node has would wait for ever: it asks the node's all
        f = _jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\nframes = "0:8"\nchunk_frames = 4\ncache = "{cache}"\n'
                            'memory_gb = 100000\n')
        jobs = load_jobs(f)
        summary = run_batch(jobs, plan(jobs), tmp_path / "out", address=f"127.0.0.1:{port}", progress=False)
        assert summary["jobs"][0]["status"] == "done" and summary["jobs"][0]["frames"] == 8
        assert summary["jobs"][0]["peak_rss_gb"] > 0.1
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)


def _pids_titled(title):
    """The processes whose command line starts with ``title`` (Ray names a task's worker ``ray::NAME``)."""
    pids = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and (d / "cmdline").read_bytes().startswith(title.encode()):
                pids.append(int(d.name))
        except OSError:
            continue
    return pids


def test_a_killed_worker_s_chunk_is_retried_and_nothing_is_lost_or_doubled(courtyard, cache, tmp_path):
    import json
    import os
    import signal
    import time

    from sunlit.batch_run import chunk_dir
    from sunlit.estimate.record import read_estimates

    f = _jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\nname = "k"\nframes = "0:24"\nchunk_frames = 12\n'
                        f'cache = "{cache}"\n')
    jobs = load_jobs(f)
    chunks = plan(jobs)
    out = tmp_path / "out"
    batch = subprocess.Popen([sys.executable, "-m", "sunlit", "batch", str(f), "--out", str(out), "--workers", "2",
                              "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim = None
    try:
        deadline = time.monotonic() + 240
        while victim is None and time.monotonic() < deadline and batch.poll() is None:
            for c in chunks:          # a chunk 2 frames in: its worker is killed mid-chunk
                rows = chunk_dir(out, c) / "estimates.jsonl"
                if rows.is_file() and len(rows.read_text().splitlines()) >= 2:
                    pid = json.loads((chunk_dir(out, c) / "start.json").read_text())["pid"]
                    if pid in _pids_titled("ray::run_chunk"):
                        os.kill(pid, signal.SIGKILL)
                        victim = (c, pid)
                        break
            time.sleep(0.02)
        stdout, stderr = batch.communicate(timeout=300)
    finally:
        batch.kill()
    assert victim is not None, "no chunk was seen running"
    assert batch.returncode == 0, stderr
    killed, pid = victim
    record = json.loads((chunk_dir(out, killed) / "chunk.json").read_text())
    assert record["tries"] == 2 and record["pid"] != pid          # run again, on another worker process
    assert [r["frame"] for r in read_estimates(out / "k")] == list(range(24))      # every frame once, in order
    for c in chunks:
        assert [r["frame"] for r in read_estimates(chunk_dir(out, c))] == list(c.frames)
    summary = json.loads((out / "batch.json").read_text())
    assert summary["jobs"][0]["status"] == "done" and summary["jobs"][0]["frames"] == 24


def test_a_chunk_that_fails_every_try_is_reported_and_the_other_jobs_finish(courtyard, cache, tmp_path):
    from sunlit.batch_run import chunk_dir, run_batch

    f = _jobs(tmp_path, f'[defaults]\ncache = "{cache}"\nchunk_frames = 4\n\n[[job]]\nscene = "{courtyard}"\n'
                        f'name = "bad"\nframes = "0:8"\n\n[[job]]\nscene = "{courtyard}"\nname = "good"\nframes = "0:4"\n')
    jobs = load_jobs(f)
    chunks = plan(jobs)
    out = tmp_path / "out"
    broken = chunk_dir(out, chunks[1])                 # bad/0001's folder is a file: its every try fails
    broken.parent.mkdir(parents=True)
    broken.write_text("not a folder")
    summary = run_batch(jobs, chunks, out, workers=2, progress=False)
    bad, good = summary["jobs"]
    assert bad["status"] == "failed" and list(bad["errors"]) == ["bad/0001"] and "Error" in bad["errors"]["bad/0001"]
    assert bad["frames"] == 0 and not (out / "bad" / "estimates.csv").exists()      # a job half done is not merged
    assert good["status"] == "done" and good["frames"] == 4 and (out / "good" / "composite.mp4").is_file()
    assert (chunk_dir(out, chunks[0]) / "chunk.json").is_file()                      # bad/0000 is kept for a rerun
