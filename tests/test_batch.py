"""sunlit batch (SPEC §16): the jobs file and the plan of chunks (issue #16; the Ray run builds on it)."""

import subprocess
import sys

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


def test_dry_run_prints_the_plan(courtyard, tmp_path):
    f = _jobs(tmp_path, f'[[job]]\nscene = "{courtyard}"\nchunk_frames = 10\n')
    p = subprocess.run([sys.executable, "-m", "sunlit", "batch", str(f), "--out", str(tmp_path / "out"), "--dry-run"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert f"{courtyard.name}/0003: frames 30:36 after 26:30" in p.stdout
    assert p.stdout.strip().endswith("1 job(s), 4 chunk(s), 36 frames")
