"""The web viewer: `sunlit view` served on localhost, driven in Debian's chromium (headless)."""

import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sunlit.viewer import CHROMIUM_FLAGS
from sunlit.viewer import CHROMIUM as CHROMIUM_PATH

CHROMIUM = Path(CHROMIUM_PATH)
SAMPLES = re.compile(r"samples: (\d+) direct \(blue\), (\d+) ambient \(green\), (\d+) rejected")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def used_samples(text: str) -> int:
    m = SAMPLES.search(text)
    assert m, text
    return int(m.group(1)) + int(m.group(2))


def test_check_port_names_the_option_when_the_port_is_taken():
    from sunlit.validate import InputError
    from sunlit.viewer import check_port

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(InputError, match=rf"--port.*127.0.0.1:{port} is already in use"):
            check_port("127.0.0.1", port)
    check_port("127.0.0.1", port)            # free again: no error
    with pytest.raises(InputError, match="--port"):
        check_port("127.0.0.1", 70000)


def test_second_viewer_on_a_busy_port_is_a_clear_error(courtyard):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        result = subprocess.run([sys.executable, "-m", "sunlit", "view", str(courtyard), "--port", str(port),
                                 "--quiet"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and "--port" in err[0] and f"{port} is already in use" in err[0], result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.slow
def test_viewer_in_process_knob_and_gizmo_update_the_composite(courtyard, cache):
    """Without a browser: a knob (derivation_samples) re-runs the frame with fewer samples; moving the
    object with its gizmo moves it in the composite."""
    from sunlit.scene import load_scene
    from sunlit.viewer import Viewer

    viewer = Viewer(load_scene(courtyard), port=free_port(), cache_dir=cache, progress=False)
    try:
        def settle(count, timeout=120):
            end = time.time() + timeout
            while time.time() < end:
                if viewer.frames_processed >= count and not viewer.jobs.pending and not viewer.jobs.busy:
                    return
                time.sleep(0.05)
            raise AssertionError(f"viewer did not process frame {count} in {timeout} s")

        settle(1)
        first = viewer.current
        assert first["rec"].status == "ok" and first["composite"] is not None
        assert len(first["rec"].samples.kind) > 1500
        viewer.knobs["derivation_samples"].value = 600
        settle(2)
        assert viewer.runner.estimator.opts.derivation_samples == 600
        assert np.sum(viewer.current["rec"].samples.kind > 0) <= 600

        before = viewer.current["composite"].copy()
        gizmo = viewer.gizmos[0]
        gizmo.position = tuple(np.asarray(gizmo.position) + np.array([-1.5, 0.0, 0.0]))
        viewer.jobs.post("place")
        end = time.time() + 120
        while not np.any(viewer.current["composite"] != before):
            assert time.time() < end, "the composite did not change after the object moved"
            time.sleep(0.1)
        settle(2)
        assert viewer.runner.overrides[0]["position"][0] == pytest.approx(1.5)
        changed = np.any(np.abs(viewer.current["composite"] - before) > 2 / 255, axis=2)
        assert changed.sum() > 500            # the statue (and its shadow) left one place for another
        assert "position (1.50, 10.00, 0.00)" in viewer.placement.content
    finally:
        viewer.close()


@pytest.mark.slow
def test_viewer_page_in_chromium(courtyard, cache, tmp_path):
    """`sunlit view` on the fixture, opened in headless chromium: composite, plot, knobs; a knob
    changed in the page re-runs the frame; screenshot saved; Ctrl-C ends it cleanly."""
    from playwright.sync_api import sync_playwright

    assert CHROMIUM.is_file(), "Debian's chromium is needed (apt-get install chromium; `make test` does it)"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sunlit", "view", str(courtyard), "--port", str(port),
                             "--cache", str(cache), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    out: list[str] = []
    err: list[str] = []
    serving = threading.Event()

    def read(stream, into, watch):
        for line in stream:
            into.append(line)
            if watch and "serving http://" in line:
                serving.set()

    threads = [threading.Thread(target=read, args=(proc.stdout, out, True), daemon=True),
               threading.Thread(target=read, args=(proc.stderr, err, False), daemon=True)]
    for t in threads:
        t.start()
    try:
        assert serving.wait(300), f"viewer did not start: {''.join(out)} {''.join(err)}"
        assert f"http://127.0.0.1:{port}" in "".join(out)
        with sync_playwright() as pw:
            browser = pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True, args=list(CHROMIUM_FLAGS),
                viewport={"width": 1600, "height": 1150})
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/")
            for text in ("composite (with the sample points)", "re-lit environment map",
                         "Pa and Pd over time", "derivation_samples", "penumbra_px", "difference_deviation"):
                page.wait_for_selector(f"text={text}", timeout=120_000)
            page.wait_for_function("() => document.body.innerText.includes('frames processed: 1')", timeout=120_000)

            def composite_src():
                return page.evaluate("""() => Array.from(document.querySelectorAll('img')).find(
                    i => i.parentElement.parentElement.textContent.startsWith('composite')).src""")

            src_before = composite_src()
            assert src_before.startswith("blob:")
            assert used_samples(page.inner_text("body")) > 1500
            knob = page.get_by_label("derivation_samples")
            knob.fill("800")
            knob.press("Enter")
            page.wait_for_function("() => document.body.innerText.includes('frames processed: 2')", timeout=120_000)
            page.wait_for_selector("text=plot: all 36 frames estimated", timeout=300_000)
            time.sleep(2.0)                   # the last images reach the page
            assert composite_src() != src_before
            assert used_samples(page.inner_text("body")) <= 800
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))
            browser.close()
        from PIL import Image

        img = np.asarray(Image.open(shot).convert("RGB"), float)
        assert img.shape[:2] == (1150, 1600) and img.std() > 20
        print(f"\nviewer screenshot: {shot}")
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
        for t in threads:
            t.join(timeout=5)
    assert rc == 0, "".join(err)
    assert "Traceback" not in "".join(err), "".join(err)
    assert "sunlit view: stopped" in "".join(out)
