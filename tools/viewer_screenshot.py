"""Screenshot of `sunlit view` on a scene (the README's docs/viewer.png), in Debian's chromium, headless.

    python tools/viewer_screenshot.py examples/courtyard docs/viewer.png --frame 18
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    from playwright.sync_api import sync_playwright

    from sunlit.viewer import CHROMIUM, CHROMIUM_FLAGS

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("scene")
    ap.add_argument("out")
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--probes", action="store_true", help="show the probe grid")
    ap.add_argument("--size", default="1600x1150")
    args = ap.parse_args()
    width, height = (int(x) for x in args.size.split("x"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "sunlit", "view", args.scene, "--port", str(port), "--quiet"],
                            stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if "serving http://" in line:
                break
        with tempfile.TemporaryDirectory() as profile, sync_playwright() as pw:
            browser = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True,
                                                            args=list(CHROMIUM_FLAGS),
                                                            viewport={"width": width, "height": height})
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_selector("text=frames estimated", timeout=600_000)
            if args.frame:
                box = page.locator("input[type=text][value='0']").first.element_handle()   # the frame slider's box
                box.fill(str(args.frame))
                box.press("Enter")
                page.wait_for_function(f"() => document.body.innerText.includes('frame {args.frame} of')",
                                       timeout=120_000)
            if args.probes:
                page.get_by_label("probe grid").check()
            close = page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button")
            if close.count():
                close.first.click()                                   # the "software WebGL" notice
            time.sleep(4.0)
            page.screenshot(path=args.out)
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    print(Path(args.out).resolve())
    return 0


if __name__ == "__main__":
    sys.exit(main())
