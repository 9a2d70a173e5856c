"""The synthetic view fixture of the estimator's tests (see synthetic_view.py)."""

import pytest
from synthetic_view import make_synthetic


@pytest.fixture
def synthetic(rng):
    return make_synthetic(rng)
