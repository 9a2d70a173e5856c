"""The objects' cache (``SCENE/.sunlit/cache/objects.npz``): a run that reads it composites exactly what a run
that traced the rays does; it is remade when what the rays depend on changes, and never holds a moved object."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sunlit.objects_cache import FILE, load_traced, save_traced
from sunlit.pipeline import Runner, frame_reader
from sunlit.scene import load_scene


def _composites(runner, frames=(0, 20)):
    scene = runner.scene
    reader = frame_reader(scene, keep=1)
    out = []
    for i in frames:
        codes, error = reader.read(i)
        rec, comp = runner.process(scene.frames.frames[i], codes, runner.suns[i], error=error)
        out.append((rec.ambient, rec.direct, comp))
    return out


@pytest.fixture
def own_cache(cache, tmp_path):
    """The session's prepared courtyard, copied: the objects' cache this test writes is its own."""
    dst = tmp_path / "cache"
    shutil.copytree(cache, dst, ignore=shutil.ignore_patterns("objects.npz"))
    return dst


def _no_tracing(monkeypatch):
    """From here on, casting any of the objects' rays fails the test: the set-up must come from the cache."""
    def boom(*args, **kwargs):
        raise AssertionError("traced although the cache holds these rays")
    monkeypatch.setattr("sunlit.object_light.trace", boom)


def _same(a, b):
    return all(np.array_equal(x, y) for pa, pb in zip(a, b) for x, y in zip(pa, pb))


@pytest.mark.parametrize("material", [None, "roughness = 0.3\nmetallic = 1.0"])
def test_a_run_from_the_cache_composites_what_a_traced_run_does(courtyard, own_cache, tmp_path, material,
                                                                  monkeypatch):
    scene_dir = courtyard
    if material:                             # glossy: its GGX rays are kept too
        scene_dir = tmp_path / "bundle"
        shutil.copytree(courtyard, scene_dir, ignore=shutil.ignore_patterns(".sunlit"))
        toml = (scene_dir / "scene.toml").read_text()
        assert "albedo = [0.72, 0.7, 0.66]" in toml
        (scene_dir / "scene.toml").write_text(toml.replace("albedo = [0.72, 0.7, 0.66]",
                                                           "albedo = [0.72, 0.7, 0.66]\n" + material))
    traced = Runner(load_scene(scene_dir), cache_dir=own_cache, progress=False)
    assert (own_cache / FILE).is_file()
    assert bool(traced.compositor.traced["glossy"]) == bool(material)
    _no_tracing(monkeypatch)
    cached = Runner(load_scene(scene_dir), cache_dir=own_cache, progress=False)
    assert _same(_composites(traced), _composites(cached))


def test_the_cache_is_remade_for_another_placement_and_a_moved_object_is_not_kept(courtyard, own_cache,
                                                                                   monkeypatch):
    runner = Runner(load_scene(courtyard), cache_dir=own_cache, progress=False)
    stamp = (own_cache / FILE).stat().st_mtime_ns
    first = runner.compositor.traced
    runner.place({0: {"position": list(np.asarray(runner.scene.objects[0].position) + [0.3, 0.0, 0.0])}})
    assert runner.compositor.traced is not first                        # traced again for the moved statue
    assert (own_cache / FILE).stat().st_mtime_ns == stamp              # and not written over the bundle's
    moved = _composites(runner)
    _no_tracing(monkeypatch)
    runner.place(None)                                                  # back: read from the cache
    assert not _same(moved, _composites(runner))


def test_a_stale_or_broken_cache_is_traced_again(courtyard, own_cache):
    Runner(load_scene(courtyard), cache_dir=own_cache, progress=False)
    assert load_traced(own_cache, "another key") is None
    (own_cache / FILE).write_bytes(b"not a zip")
    assert load_traced(own_cache, "any") is None
    runner = Runner(load_scene(courtyard), cache_dir=own_cache, progress=False)   # traced, and written anew
    assert runner.compositor.traced and (own_cache / FILE).stat().st_size > 1000


def test_the_cache_holds_only_plain_arrays(own_cache):
    import scipy.sparse as sp

    with pytest.raises(TypeError, match="cannot hold traced.bad"):
        save_traced(own_cache, "k", {"bad": object()})
    save_traced(own_cache, "k", {"m": sp.csr_matrix(np.eye(3, dtype=np.float32)), "l": [1, (2.5, None)]})
    with np.load(own_cache / FILE, allow_pickle=False) as z:            # no pickle needed to read it
        assert "schema" in z
    back = load_traced(own_cache, "k")
    assert np.array_equal(back["m"].toarray(), np.eye(3)) and back["l"] == [1, (2.5, None)]
