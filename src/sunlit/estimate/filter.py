"""The optional temporal filter of SPEC §6.7 on ``log Pa`` and ``log(Pd/Pa)``, against the
20-second flicker the thesis reported (ch. 9.4)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..options import FILTER_CHOICES as FILTERS
from ..tolerances import tol

MIN_RATIO = 1e-6       # Pd/Pa below this is no sun: the filter keeps it 0 (and logs are taken above it)
MIN_STRENGTH = 1e-3    # the Kalman filter's strength floor (its noise ratio divides by it)


class TemporalFilter:
    """Smoothing of ``log Pa`` and ``log(Pd/Pa)`` over frames (SPEC §6.7).

    ``kind``: ``"off"``, ``"ema"`` (``m = s*m + (1-s)*x`` with strength ``s``)
    or ``"kalman"`` (random walk; the process-to-measurement noise ratio is
    ``((1-s)/s)^2``). Exposure changes move ``Pa`` in camera units: filter only
    when the exposure is fixed or known.
    """

    def __init__(self, kind: str = "off", strength: float = 0.5):
        if kind not in FILTERS:
            raise ValueError(f"filter must be 'off', 'ema' or 'kalman', got {kind!r}")
        self.kind = kind
        if not 0.0 <= strength < 1.0:       # at 1 neither filter would ever move off its first frame
            raise ValueError(f"filter strength must be in [0, 1), got {strength!r}")
        self.strength = float(strength)
        self.mean: NDArray | None = None
        self.var: NDArray | None = None

    def __call__(self, ambient: NDArray, direct: NDArray) -> tuple[NDArray, NDArray]:
        """The filtered (Pa, Pd), each (3,), after this frame's (Pa, Pd)."""
        if self.kind == "off":
            return ambient, direct
        pa = np.maximum(np.asarray(ambient, np.float64), tol.tiny)
        ratio = np.maximum(np.asarray(direct, np.float64), 0.0) / pa
        x = np.concatenate([np.log(pa), np.log(np.maximum(ratio, MIN_RATIO))])
        if self.mean is None:
            self.mean, self.var = x, np.ones_like(x)
        elif self.kind == "ema":
            self.mean = self.strength * self.mean + (1.0 - self.strength) * x
        else:
            s = max(self.strength, MIN_STRENGTH)
            q = ((1.0 - s) / s) ** 2
            self.var = self.var + q
            gain = self.var / (self.var + 1.0)
            self.mean = self.mean + gain * (x - self.mean)
            self.var = (1.0 - gain) * self.var
        pa_f = np.exp(self.mean[:3])
        ratio_f = np.exp(self.mean[3:])
        ratio_f = np.where(ratio > MIN_RATIO, ratio_f, 0.0)
        return pa_f, pa_f * ratio_f
