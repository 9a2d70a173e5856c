import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from sunlit.cli import attach_negative_values, build_parser, main, parse_args

COMMANDS = ["prepare", "estimate", "run", "view", "eval", "demo", "bench", "calibrate", "init"]


@pytest.mark.parametrize("command", COMMANDS)
def test_every_subcommand_has_help(command):
    result = subprocess.run([sys.executable, "-m", "sunlit", command, "--help"], capture_output=True, text=True)
    assert result.returncode == 0
    assert "usage: sunlit" in result.stdout


def test_missing_scene_is_exit_code_2(tmp_path, capsys):
    assert main(["prepare", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene.toml" in err[0] and "not found" in err[0]


def _comma_flags():
    """(subcommand, its parser, flag action) for every flag whose value is a comma list (X,Y,Z, T1,T2,...)."""
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return [(name, sp, a) for name, sp in sub.choices.items() for a in sp._actions
            if a.option_strings and a.metavar and "," in a.metavar]


def test_the_comma_flags_are_found():
    assert {(name, a.dest) for name, _, a in _comma_flags()} >= {
        ("init", "envmap_position"), ("init", "camera_position"), ("init", "look_at"), ("hdr", "exposures")}


@pytest.mark.parametrize("name, flag", [(name, a.option_strings[-1]) for name, _, a in _comma_flags()])
def test_every_comma_flag_takes_a_negative_value_as_typed(name, flag):
    """``--envmap-position -1,-6,1.6`` was argparse's "expected one argument" (it starts with a minus)."""
    sp, action = next((sp, a) for n, sp, a in _comma_flags() if n == name and flag in a.option_strings)
    needed = []                                   # the subcommand's required arguments, any value
    for a in sp._actions:
        if not a.option_strings and a.dest != "help":
            needed.append("x")
        elif a.required:
            needed += [a.option_strings[-1], "x"]
    args = parse_args([name, *needed, flag, "-1,-6,1.6"])
    value = getattr(args, action.dest)
    assert value == [-1.0, -6.0, 1.6] if action.type is not None else value == "-1,-6,1.6"


def test_negative_values_are_attached_only_where_argparse_refused_them():
    assert attach_negative_values(["init", "d", "--look-at", "-0.5,3,0.8", "--fov-deg", "62"]) == \
        ["init", "d", "--look-at=-0.5,3,0.8", "--fov-deg", "62"]
    assert attach_negative_values(["--heading", "-2.5e-1"]) == ["--heading=-2.5e-1"]
    for kept in (["--latitude", "-33.9"], ["--look-at=-1,2,3"], ["-h", "-1,2,3"], ["--", "--x", "-1,2,3"],
                 ["--look-at", "-x,2,3"]):
        assert attach_negative_values(kept) == kept
    assert parse_args(["init", "d", "--latitude", "-33.9", "--heading", "-2.5e-1"]).heading == -0.25


def test_argument_errors_are_exit_code_2():
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(["bench", "everything"])
    assert info.value.code == 2


@pytest.mark.slow
def test_prepare_cli_writes_the_outputs_and_reuses_its_cache(bundle_copy, tmp_path):
    cache = tmp_path / "cache"
    args = [sys.executable, "-m", "sunlit", "prepare", str(bundle_copy), "--cache", str(cache), "--quiet"]
    first = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr
    assert "sun irradiance at capture (measured from" in first.stdout
    assert (cache / "prepare.json").is_file() and (cache / "maps" / "camera_albedo.exr").is_file()
    second = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0 and "cache is current" in second.stdout


FOUND = {"heading": {"heading_deg": 37.21, "heading_uncertainty_deg": 0.3, "start_deg": None, "contrast": 1.031,
                     "source": "auto"},
         "pose_correction": {"angle_deg": 0.4213, "shift_m": [0.0, 0.0, 0.0], "shift_px": [1.31, -0.42],
                             "roll_deg": 0.0209, "residual_px": 0.214, "edge_points": 412, "frames": 8,
                             "applied": True}}
FOUND_LINES = ["heading: 37.2 deg +- 0.3 (found from the capture's shadows, contrast 1.03)",
               "camera pose: turned by 0.42 deg (shift 1.3, -0.4 px, roll 0.02 deg), residual 0.214 px, "
               "412 edge points, 8 frames"]


def test_prepare_prints_the_heading_and_pose_it_found(courtyard, tmp_path, capsys, monkeypatch):
    """``heading_deg = "auto"`` and ``refine_pose`` were found and kept in prepare.json only."""
    from types import SimpleNamespace

    import sunlit.cli

    def found(scene, *, cache_dir, **kwargs):      # what prepare returns, without its minutes of work
        (cache_dir / "prepare.json").parent.mkdir(parents=True, exist_ok=True)
        (cache_dir / "prepare.json").write_text(json.dumps({"seconds": {"total": 1.0}}))
        return SimpleNamespace(sun_irradiance=np.ones(3), sun_irradiance_source="given",
                               info=dict(FOUND, warnings=[])), False

    monkeypatch.setattr(sunlit.cli, "prepare", found)
    assert main(["prepare", str(courtyard), "--cache", str(tmp_path / "cache")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [f"  {line}" for line in FOUND_LINES] == [line for line in out if line.startswith(("  heading", "  camera"))]


def test_estimate_prints_the_heading_and_pose_its_prepare_found(bundle_copy, cache, tmp_path, capsys):
    """``sunlit run`` and ``estimate`` prepare first (here a current cache, read back): they say it too."""
    import shutil

    scene = bundle_copy / "scene.toml"
    scene.write_text(scene.read_text().replace('timestamps = "frames.csv"', 'timestamps = "frames.csv"\ncount = 2'))
    mine = tmp_path / "cache"
    shutil.copytree(cache, mine)
    record = json.loads((mine / "prepare.json").read_text())
    record["info"].update(FOUND)
    (mine / "prepare.json").write_text(json.dumps(record))
    assert main(["estimate", str(bundle_copy), "--cache", str(mine), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines()[:2] == FOUND_LINES


def test_estimate_cli_bad_options_are_exit_code_2(courtyard, tmp_path, capsys):
    assert main(["estimate", str(courtyard), "--out", str(tmp_path), "--albedo", "nowhere.exr", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--albedo" in err[0] and "not found" in err[0]
    assert main(["eval", str(courtyard), "--out", str(tmp_path), "--filter-strength", "2", "--quiet"]) == 2


def test_bench_prepare_smoke(tmp_path):
    # a benchmark run on a tiny site: checks the harness works, asserts nothing about speed
    out = tmp_path / "bench.json"
    assert main(["bench", "prepare", "--small", "--repeats", "1", "--out", str(out)]) == 0
    import json

    record = json.loads(out.read_text())
    assert record["prepare_median_s"] > 0 and record["ray_casting"]["all_cores"]["rays_per_s"] > 0


def test_bench_estimate_and_run_smoke(tmp_path):
    # the two per-frame benchmarks on tiny scenes: the harness runs and records every figure
    # (including the sun moves that build a new sky basis); nothing about speed is asserted
    import json

    est, run = tmp_path / "estimate.json", tmp_path / "run.json"
    assert main(["bench", "estimate", "--small", "--repeats", "1", "--out", str(est)]) == 0
    assert main(["bench", "run", "--small", "--repeats", "1", "--no-path-tracer", "--out", str(run)]) == 0
    e, r = json.loads(est.read_text()), json.loads(run.read_text())
    assert e["frames"]["derivation"] > 0 and e["medians"]["derivation_ms"] > 0
    # the derivation frames are what the target names: each solves over (nearly) all its samples
    assert e["derivation_samples_used_median"] >= 0.9 * e["derivation_samples"]
    assert r["frames"]["sun_move"] >= 3 and r["frames"]["sun_move_new_basis"] >= 2
    assert r["medians"]["sun_move_new_basis_ms"] > 0 and r["sun_move_mean_over_a_basis_ms"] > 0


def test_bench_export_smoke_and_sizes(tmp_path):
    # bench export on a tiny courtyard: the harness runs both commands and records the ratio (no speed asserted);
    # bench run --size crops the 4:3 frames with the same camera (a model point moves by the crop's offset only)
    import json

    from sunlit.bench import _courtyard_at
    from sunlit.conventions import project
    from sunlit.scene import load_scene

    out = tmp_path / "export.json"
    assert main(["bench", "export", "--small", "--repeats", "1", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["export_over_run"] > 0 and len(record["seconds"]["export_s"]) == 1
    cropped = load_scene(_courtyard_at(tmp_path / "c", 320, 64, 180)).camera.camera
    full = load_scene(_courtyard_at(tmp_path / "f", 320, 64)).camera.camera
    points = np.array([[3.0, 10.0, 1.0], [-3.0, 5.0, 7.0], [8.0, 0.0, 2.0]])
    (u1, v1), (u0, v0) = project(cropped, points)[:2], project(full, points)[:2]
    np.testing.assert_allclose(u1, u0, atol=1e-9)
    np.testing.assert_allclose(v1, v0 - 30.0, atol=1e-9)
    for bad in ("19x20", "1920", "axb"):
        assert main(["bench", "run", "--size", bad]) == 2


def test_bench_live_smoke(tmp_path):
    # bench live on a tiny courtyard for a few seconds: both runs happen and every SPEC §15 key is there
    import json

    out = tmp_path / "live.json"
    assert main(["bench", "live", "--small", "--seconds", "4", "--fps", "10", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    for key in ("sunlit_fps", "transcode_fps", "dropped", "sun_moves"):
        assert isinstance(record[key], (int, float)), key
    assert set(record["latency_ms"]) >= {"p50", "p99", "max"}
    assert record["transcode_fps"] > 0 and record["sunlit_fps"] > 0 and record["sun_moves"] >= 1
    for bad in (["--seconds", "-1"], ["--fps", "0"], ["--size", "19x20"]):     # before any work
        assert main(["bench", "live", "--small", *bad]) == 2


def test_bench_batch_smoke(tmp_path):
    # bench batch on a tiny courtyard: both commands run, in the same run, and the ceiling is said
    import json

    out = tmp_path / "batch.json"
    assert main(["bench", "batch", "--small", "--frames", "40", "--repeats", "1", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["frames"] == 40 and record["workers"] == 2 and record["chunks"] == 2
    assert record["sequential_s"] > 0 and record["batch_s"] > 0
    assert record["speedup"] == record["sequential_s"] / record["batch_s"]
    assert 0 < record["ceiling"] <= 2 and record["sequential_cores_busy"] > 0.5
    for bad in (["--frames", "1"], ["--workers", "0"], ["--size", "19x20"]):     # before any work
        assert main(["bench", "batch", "--small", *bad]) == 2


def test_out_naming_a_file_is_exit_2_before_any_work(bundle_copy, tmp_path, capsys):
    target = tmp_path / "results.txt"
    target.write_text("mine")
    assert main(["estimate", str(bundle_copy), "--out", str(target), "--quiet"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "results.txt" in err[0] and "--out" in err[0] and "is a file" in err[0]
    assert target.read_text() == "mine" and not (bundle_copy / ".sunlit").exists()


def test_resume_into_another_scenes_outputs_is_exit_2(bundle_copy, tmp_path, capsys):
    """--resume into a folder holding another sequence's rows used to keep them silently."""
    import json

    out = tmp_path / "out"
    out.mkdir()
    row = {"frame": 0, "time": "2019-03-01T09:00:00+01:00", "ambient_r": 0.1, "ambient_g": 0.1, "ambient_b": 0.1,
           "direct_r": 1.0, "direct_g": 1.0, "direct_b": 1.0, "status": "ok"}
    (out / "estimates.jsonl").write_text(json.dumps(row) + "\n")
    assert main(["estimate", str(bundle_copy), "--out", str(out), "--resume", "--quiet"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "estimates.jsonl" in err[0] and "--resume" in err[0] and "another sequence" in err[0]
    assert not (bundle_copy / ".sunlit").exists()            # nothing was prepared
