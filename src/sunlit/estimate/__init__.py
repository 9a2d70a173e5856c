"""Online light estimation (SPEC §6), in parts that change separately:

- :mod:`.solver`: the least-squares system of thesis eq. 6.14 solved robustly,
  pure functions on arrays (:func:`estimate_light`, the public entry of SPEC §10);
- :mod:`.samples`: which camera pixels can be samples, how a frame's are read
  and accepted, the per-frame sample table;
- :mod:`.regions`: image regions and their residual history (the consistency pass);
- :mod:`.filter`: the temporal filter on ``log Pa``, ``log Pd/Pa``;
- :mod:`.record`: :class:`FrameEstimate`, which also defines the estimate files' columns;
- :mod:`.estimator`: the test-then-update estimator of the thesis's pseudo code 1.
"""

from .estimator import Estimator, EstimatorState
from .filter import FILTERS, TemporalFilter
from .record import COLUMNS, EXTRA_COLUMNS, SPEC_COLUMNS, STATUS_ADVICE, FrameEstimate
from .samples import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED, SamplePool, Samples
from .solver import LightEstimate, estimate_light, solve_light

__all__ = ["estimate_light", "solve_light", "LightEstimate", "Estimator", "EstimatorState", "FrameEstimate",
           "TemporalFilter", "FILTERS", "SamplePool", "Samples", "SAMPLE_REJECTED", "SAMPLE_DIRECT",
           "SAMPLE_AMBIENT", "STATUS_ADVICE", "SPEC_COLUMNS", "EXTRA_COLUMNS", "COLUMNS"]
