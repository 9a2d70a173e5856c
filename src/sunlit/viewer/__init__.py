"""``sunlit view SCENE``: the web viewer (SPEC §8), a viser page served on localhost.

Everything it shows is computed by :mod:`sunlit.pipeline` (the same
:class:`~sunlit.pipeline.Runner` that ``sunlit run`` uses); this package only
lays out controls and pictures and turns the user's input into calls.
"""

from .app import Viewer, check_port, serve

# Debian's chromium, headless, as the tests and tools/viewer_screenshot.py drive it (software WebGL)
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ("--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run")

__all__ = ["CHROMIUM", "CHROMIUM_FLAGS", "Viewer", "check_port", "serve"]
