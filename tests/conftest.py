"""Shared fixtures: a seeded RNG, the committed courtyard bundle, a scratch copy of it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
COURTYARD = REPO / "examples" / "courtyard"


def pytest_addoption(parser):
    parser.addoption("--regenerate-fixtures", action="store_true",
                     help="re-render the Mitsuba fixtures before the tests (slow)")
    parser.addoption("--clients", action="store_true",
                     help="also run the checks against real clients (three.js in Node; needs npm's registry)")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--clients"):
        return
    skip = pytest.mark.skip(reason="a real-client check: run with --clients")
    for item in items:
        if "clients" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def courtyard(request) -> Path:
    if request.config.getoption("--regenerate-fixtures"):
        import subprocess
        import sys

        subprocess.run([sys.executable, str(REPO / "tools" / "render_fixture.py"), str(COURTYARD)], check=True)
    return COURTYARD


@pytest.fixture
def bundle_copy(tmp_path, courtyard) -> Path:
    """A writable copy of the courtyard bundle (without its cache)."""
    dst = tmp_path / "bundle"
    shutil.copytree(courtyard, dst, ignore=shutil.ignore_patterns(".sunlit"))
    return dst


@pytest.fixture(scope="session")
def cache(courtyard, tmp_path_factory) -> Path:
    """The courtyard prepared once for the session (its offline stage is the slow part of the tests)."""
    from sunlit.prepare import prepare
    from sunlit.scene import load_scene

    path = tmp_path_factory.mktemp("prepared")
    prepare(load_scene(courtyard), cache_dir=path, progress=False, report=False)
    return path
