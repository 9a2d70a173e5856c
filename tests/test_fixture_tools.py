"""The Mitsuba fixture tools render in sunlit's conventions (markers land where SPEC §3 says)."""

import sys
from pathlib import Path

import pytest

pytest.importorskip("mitsuba", reason="the fixture tools need the 'fixtures' extra (Mitsuba 3)")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def test_markers_land_where_the_conventions_put_them():
    import check_orientation

    assert check_orientation.check() == []
