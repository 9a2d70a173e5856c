"""Live input (SPEC §15): the reader, the clocks, sun moves off the frame path, and runs on loopback streams."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import av
import numpy as np
import pytest

from sunlit.bench_live import camera_stream, free_port
from sunlit.estimate.record import read_estimates
from sunlit.io.frames import read_still
from sunlit.io.stream import Backoff, DropQueue, LatencyHistogram, LiveFrame, encode_fixture
from sunlit.live import LiveClock, LiveOptions, SunPath, run_live
from sunlit.pipeline import Runner, run_estimate, sun_at
from sunlit.scene import load_scene
from sunlit.validate import InputError

FPS = 4.0          # the test camera's rate: slow enough for a loaded CI machine to keep up


def _frame(t: float, connection: int = 1, start: float = 0.0, arrived: float = 0.0) -> LiveFrame:
    return LiveFrame(np.zeros((2, 2, 3), np.uint8), t, connection, start, arrived, datetime.now(timezone.utc))


def test_drop_queue_keeps_the_newest_and_counts_the_rest():
    q = DropQueue(2)
    for k in range(5):
        q.put(k)
    assert q.dropped == 3
    assert [q.get(0), q.get(0)] == [3, 4]
    assert q.get(0.01) is None
    q.close()
    assert q.get() is None and q.closed


def test_latency_histogram_percentiles_within_a_bin(rng):
    values = rng.gamma(2.0, 8.0, 5000)
    h = LatencyHistogram()
    for v in values:
        h.add(float(v))
    s = h.summary()
    assert s["count"] == 5000 and s["max"] == pytest.approx(values.max())
    for key, q in (("p50", 50), ("p99", 99)):
        assert abs(s[key] - np.percentile(values, q)) <= LatencyHistogram.BIN_MS + 1e-9
    assert LatencyHistogram().summary()["p50"] is None


def test_stream_clock_runs_at_speed_from_the_connections_first_frame_and_goes_on_over_a_reconnect():
    start = datetime(2005, 5, 27, 13, 0, tzinfo=timezone.utc)
    clock = LiveClock("stream", start, speed=60.0)
    # the first frame seen may not be the stream's first (dropped): the clock starts at the connection's first
    assert clock.time(_frame(10.5, start=10.0, arrived=100.0)) == start + timedelta(seconds=30)
    assert clock.time(_frame(11.0, start=10.0, arrived=100.5)) == start + timedelta(seconds=60)
    # reconnected 2 s later, the new stream's clock at 0: the time goes on by the wall gap x speed
    t = clock.time(_frame(0.0, connection=2, start=0.0, arrived=102.5))
    assert t == start + timedelta(seconds=60 + 120)
    assert clock.time(_frame(1.0, connection=2, start=0.0, arrived=103.5)) == t + timedelta(seconds=60)
    wall = LiveClock("wall", None)
    f = _frame(0.0)
    assert wall.time(f) == f.wall


def test_sun_path_follows_spa_and_finds_when_the_sun_has_moved(courtyard):
    scene = load_scene(courtyard)
    path = SunPath(scene)
    t0 = scene.frames.frames[0].time
    times = [t0 + timedelta(seconds=s) for s in (0, 17, 59, 61, 3599, 3601, 7300)]
    exact = sun_at(scene, times)
    got = np.array([path.at(t) for t in times])
    assert np.degrees(np.arccos(np.clip(np.sum(got * exact, axis=1), -1, 1))).max() < 1e-4
    due = path.when_moved(path.at(t0), t0, 0.1)
    angle = lambda t: np.degrees(np.arccos(np.clip(path.at(t) @ path.at(t0), -1, 1)))   # noqa: E731
    assert angle(due) > 0.1 >= angle(due - timedelta(seconds=1))
    assert 5 < (due - t0).total_seconds() < 120          # ~0.25 deg a minute


@pytest.fixture(scope="module")
def runner(courtyard, cache):
    return Runner(load_scene(courtyard), cache_dir=cache, progress=False)


def test_a_staged_sun_leaves_the_running_stages_alone_and_equals_an_update(courtyard, cache, runner):
    scene = runner.scene
    frame = scene.frames.frames[3]
    codes = read_still(frame.file, scene.camera.tone_curve)
    runner.sun_state(runner.suns[0])
    before = runner.composite(codes, runner.suns[0], np.full(3, 0.2), np.full(3, 2.0))
    staged = runner.stage_sun(runner.suns[20])
    again = runner.composite(codes, runner.suns[0], np.full(3, 0.2), np.full(3, 2.0))
    assert np.array_equal(before, again)                 # built beside the stages in use: nothing changed
    runner.take_sun(staged)
    swapped = runner.composite(codes, staged.state.sun_dir, np.full(3, 0.2), np.full(3, 2.0))
    usual = Runner(scene, cache_dir=cache, progress=False)       # the same suns in the same order, the usual way
    usual.sun_state(usual.suns[0])
    expected = usual.composite(codes, staged.state.sun_dir, np.full(3, 0.2), np.full(3, 2.0))
    assert np.array_equal(swapped, expected)
    assert not np.array_equal(swapped, before)           # the shadow moved with the sun
    assert runner.estimator.samples is staged.pool and runner.estimator.sun is staged.state


def test_8_bit_frames_give_the_float_frames_estimate_and_composite(courtyard, cache):
    scene = load_scene(courtyard)
    frame = scene.frames.frames[5]
    codes = read_still(frame.file, scene.camera.tone_curve)
    levels = np.rint(codes * 255).astype(np.uint8)
    runs = [Runner(scene, cache_dir=cache, progress=False) for _ in range(2)]
    rec_f, out_f = runs[0].process(frame, levels.astype(np.float32) / 255, runs[0].suns[5])
    rec_u, out_u = runs[1].process(frame, levels, runs[1].suns[5])
    assert out_u.dtype == np.uint8
    np.testing.assert_array_equal(rec_u.ambient, rec_f.ambient)
    np.testing.assert_array_equal(rec_u.direct, rec_f.direct)
    assert rec_u.recon_mean_levels == pytest.approx(rec_f.recon_mean_levels, abs=1e-6)   # levels, float32 sums
    # levels straight from linear by a table (io.images.encode_levels): one level off only where the exact
    # value is within 0.003 levels of a rounding boundary; the pixels not touched are the input's in both
    float_levels = np.rint(out_f * 255)
    assert np.abs(out_u.astype(float) - float_levels).max() <= 1.0
    touched = np.zeros(levels.shape[:2], bool).ravel()
    touched[runs[1].compositor.touched] = True
    touched = touched.reshape(levels.shape[:2])
    assert np.array_equal(out_u[~touched], levels[~touched]) and np.array_equal(float_levels[~touched], levels[~touched])
    assert (out_u[touched] != float_levels[touched]).mean() < 0.005


@pytest.fixture(scope="module")
def camera_file(courtyard, tmp_path_factory) -> Path:
    """The courtyard's frames as an H.264 stream, lossless: what is tested is sunlit after the decoder (a
    lossy stream adds the codec's own error, which the README's live section measures)."""
    frames = [np.rint(read_still(p, load_scene(courtyard).camera.tone_curve) * 255).astype(np.uint8)
              for p in sorted((courtyard / "frames").glob("*.png"))]
    return encode_fixture(frames, tmp_path_factory.mktemp("camera") / "camera.ts", fps=FPS, lossless=True)


@pytest.fixture(scope="module")
def file_rows(courtyard, cache, tmp_path_factory):
    return run_estimate(load_scene(courtyard), tmp_path_factory.mktemp("file-run"), cache_dir=cache, progress=False)


def _replay(scene) -> LiveOptions:
    """Stream clock replaying the bundle's day: one frame of the stream per frame interval."""
    frames = scene.frames.frames
    interval = (frames[-1].time - frames[0].time).total_seconds() / (len(frames) - 1)
    return LiveOptions(clock="stream", start=frames[0].time, speed=interval * FPS, fps=FPS,
                       backoff=Backoff(first=0.2, cap=0.5, give_up=20.0))


def test_live_on_a_loopback_stream_gives_the_file_runs_estimates(courtyard, cache, camera_file, file_rows, tmp_path):
    scene = load_scene(courtyard)
    n = len(scene.frames.frames)
    opts = _replay(scene)
    opts.duration = n / FPS + 20.0
    with camera_stream(camera_file, fps=FPS, seconds=n / FPS) as url:
        stats = run_live(scene, tmp_path, url, opts, cache_dir=cache, progress=False, log=lambda line: None)
    rows = read_estimates(tmp_path)
    assert stats.dropped == 0 and len(rows) == n, stats
    assert [r["frame"] for r in rows] == list(range(n))
    for r, f in zip(rows, file_rows):       # the replayed clock lands on each frame's time
        dt = datetime.fromisoformat(r["time"]) - datetime.fromisoformat(f["time"])
        assert abs(dt.total_seconds()) <= 1.0          # the bundle's times are to the second
    ratio = lambda r: np.mean([r[f"direct_{c}"] for c in "rgb"]) / np.mean([r[f"ambient_{c}"] for c in "rgb"])  # noqa: E731
    live, file = np.array([ratio(r) for r in rows]), np.array([ratio(r) for r in file_rows])
    print(f"median Pd/Pa: live {np.median(live):.4f}, file {np.median(file):.4f}; per frame live/file "
          f"{np.median(live / file):.4f}; sun moves {stats.sun_moves}, late frames {stats.sun_late_frames}")
    assert abs(np.median(live) / np.median(file) - 1) < 0.005
    assert abs(np.median(live / file) - 1) < 0.005
    assert stats.sun_moves >= n // 2                      # a time-lapse: (nearly) every frame a new sun
    # the composites: segments that decode to every frame, the latest frame, the stats
    listed = (tmp_path / "segments.csv").read_text().splitlines()
    decoded = 0
    for line in listed:
        with av.open(str(tmp_path / "segments" / line.split(",")[0])) as c:
            decoded += sum(1 for _ in c.decode(video=0))
    assert decoded == n
    assert (tmp_path / "latest.jpg").stat().st_size > 0
    assert json.loads((tmp_path / "live.json").read_text())["frames"] == n
    header = (tmp_path / "estimates.csv").read_text().splitlines()
    assert len(header) == n + 1 and header[0].startswith("frame,time,")


def test_a_stream_killed_and_restarted_is_reconnected_and_its_rows_go_on(courtyard, cache, camera_file, runner,
                                                                          tmp_path):
    scene = runner.scene
    opts = _replay(scene)
    opts.duration = 14.0
    port = free_port()
    logged: list[str] = []
    import threading

    def camera():                     # up 2.5 s, down ~1.5 s, up again
        with camera_stream(camera_file, fps=FPS, seconds=2.5, port=port) as _:
            time.sleep(3.0)
        time.sleep(1.0)
        with camera_stream(camera_file, fps=FPS, seconds=3.0, port=port) as _:
            time.sleep(6.0)

    t = threading.Thread(target=camera)
    t.start()
    time.sleep(0.5)
    stats = run_live(scene, tmp_path, f"tcp://127.0.0.1:{port}", opts, runner=runner, log=logged.append)
    t.join()
    rows = read_estimates(tmp_path)
    assert stats.connections >= 2
    assert any("reopening" in line for line in logged)
    assert [r["frame"] for r in rows] == list(range(len(rows)))
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    assert all(b > a for a, b in zip(times, times[1:]))
    assert len(rows) >= 0.8 * (2.5 + 3.0) * FPS


def test_sigterm_ends_a_live_run_with_its_outputs_closed(courtyard, cache, camera_file, tmp_path):
    import signal

    interval = (load_scene(courtyard).frames.frames[-1].time
                - load_scene(courtyard).frames.frames[0].time).total_seconds() / 35
    with camera_stream(camera_file, fps=FPS, seconds=30.0) as url:
        p = subprocess.Popen([sys.executable, "-m", "sunlit", "run", str(courtyard), "--out", str(tmp_path),
                              "--cache", str(cache), "--quiet", "--live", url, "--clock", "stream",
                              "--speed", str(interval * FPS), "--segment-seconds", "1"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not ((tmp_path / "estimates.jsonl").is_file()
                                                    and len(read_estimates(tmp_path)) >= 8):
            time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    assert "Traceback" not in err and "stopped" in err
    frames = 0
    for seg in sorted((tmp_path / "segments").glob("*.mp4")):      # every segment plays, the last one too
        with av.open(str(seg)) as c:
            frames += sum(1 for _ in c.decode(video=0))
    assert frames >= 8
    assert json.loads((tmp_path / "live.json").read_text())["frames"] == len(read_estimates(tmp_path))


def _silent_port() -> tuple[socket.socket, int]:
    """A port that takes the connection and never sends a byte."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(4)
    return s, s.getsockname()[1]


def test_a_url_that_never_answers_is_a_clear_error_after_the_backoff(courtyard, cache, tmp_path):
    silent, port = _silent_port()
    try:
        for url in (f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{free_port()}"):   # silent; refused
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "sunlit", "run", str(courtyard), "--out", str(tmp_path / "o"),
                                "--cache", str(cache), "--quiet", "--live", url, "--give-up", "2"],
                               capture_output=True, text=True, timeout=120)
            assert p.returncode == 2, p.stderr
            assert "Traceback" not in p.stderr
            assert url in p.stderr and "--live" in p.stderr and "no frame after 2 s" in p.stderr
            assert time.monotonic() - t0 < 90
    finally:
        silent.close()


def test_a_bundle_whose_frames_are_another_size_is_an_input_error(courtyard, cache, runner, tmp_path):
    frames = [np.zeros((120, 160, 3), np.uint8)] * 4
    fixture = encode_fixture(frames, tmp_path / "small.ts", fps=FPS)
    opts = LiveOptions(clock="wall", duration=10.0, backoff=Backoff(give_up=10.0))
    with camera_stream(fixture, fps=FPS, seconds=1.0) as url, pytest.raises(InputError, match="160x120"):
        run_live(runner.scene, tmp_path / "o", url, opts, runner=runner, log=lambda line: None)


@pytest.mark.parametrize("flags, key", [(["--speed", "0"], "--speed"), (["--start", "noon"], "--start"),
                                        (["--duration", "-1"], "--duration"), (["--save-frames"], "--save-frames"),
                                        (["--segment-seconds", "-1"], "--segment-seconds"),
                                        (["--clock", "wall", "--start", "2005-05-27T13:00:00+02:00"], "--start")])
def test_bad_live_flags_exit_2_naming_the_flag(courtyard, tmp_path, flags, key):
    p = subprocess.run([sys.executable, "-m", "sunlit", "run", str(courtyard), "--out", str(tmp_path),
                        "--live", "tcp://127.0.0.1:9", "--clock", "stream", *flags], capture_output=True, text=True)
    assert p.returncode == 2 and key in p.stderr and "Traceback" not in p.stderr
    assert p.stderr.startswith("sunlit: error:")        # sunlit's own check, not argparse's


def test_a_resumed_live_run_numbers_on_keeps_its_segments_and_its_clock(courtyard, cache, camera_file, runner,
                                                                       tmp_path):
    scene = runner.scene
    counts = []
    for k in range(2):
        opts = _replay(scene)
        opts.duration, opts.resume, opts.segment_seconds = 4.0, k > 0, 1.0
        with camera_stream(camera_file, fps=FPS, seconds=3.0) as url:
            run_live(scene, tmp_path, url, opts, runner=runner, log=lambda line: None)
        counts.append((len(read_estimates(tmp_path)), len(list((tmp_path / "segments").glob("*.mp4")))))
        if k == 0:                                       # killed mid-line: the damaged line is dropped on resume
            with open(tmp_path / "estimates.jsonl", "a") as fh:
                fh.write('{"frame": 99, "ti')
    rows = read_estimates(tmp_path)
    assert counts[1][0] > counts[0][0] and counts[1][1] > counts[0][1]
    assert [r["frame"] for r in rows] == list(range(len(rows)))
    times = [datetime.fromisoformat(r["time"]) for r in rows]
    assert all(b > a for a, b in zip(times, times[1:]))          # the stream clock went on from the last row
    listed = [line.split(",")[0] for line in (tmp_path / "segments.csv").read_text().splitlines()]
    assert listed == sorted(p.name for p in (tmp_path / "segments").glob("*.mp4"))
    csv_rows = (tmp_path / "estimates.csv").read_text().splitlines()
    assert len(csv_rows) == len(rows) + 1
    assert sum(bool(r["sun_update"]) for r in rows) >= len(rows) // 2     # a time-lapse: the moves are marked


def test_view_live_shows_each_frame_as_it_comes(courtyard, cache, camera_file, runner, tmp_path):
    # `sunlit view SCENE --live URL`: the live loop hands each frame to the page, whose own thread sends
    # the latest composite, the plot and the status to the browser
    from sunlit.viewer.live import PICTURE_EVERY_S, PLOT_EVERY_S, LivePage

    scene = runner.scene
    n = 12
    opts = _replay(scene)
    opts.duration = n / FPS + 3.0
    page = LivePage(scene, runner, "the test camera", host="127.0.0.1", port=free_port())
    try:
        with camera_stream(camera_file, fps=FPS, seconds=n / FPS) as url:
            stats = run_live(scene, tmp_path, url, opts, runner=runner, log=page.log, on_frame=page.shown)
        page.finish(stats)
        time.sleep(PLOT_EVERY_S + 3 * PICTURE_EVERY_S)          # the page sends what came last
    finally:
        page.close()
    rows = read_estimates(tmp_path)
    assert page.frames == len(rows) == stats.frames >= n - 2
    assert page.pictures >= page.frames // 2 and page.plots >= 2
    assert list(page.rows)[-1]["frame"] == rows[-1]["frame"]
    assert f"frame {rows[-1]['frame']} at {rows[-1]['time']}" in page.status.content
    assert stats.dropped == 0 and "ended:" in page.status.content and page.errors == 0
    assert page.composite.image.shape == (scene.camera.camera.height, scene.camera.camera.width, 3)


def test_view_live_needs_the_output_folder(courtyard):
    p = subprocess.run([sys.executable, "-m", "sunlit", "view", str(courtyard), "--live", "tcp://127.0.0.1:9"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "--out" in p.stderr and "Traceback" not in p.stderr
