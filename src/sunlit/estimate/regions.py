"""Image regions for the estimator's consistency pass, and each region's residual history.

A car, a person and the light they block or reflect spoil whole regions by a
few to tens of percent: too little, per pixel, for the robust solver to call
them outliers, but consistent within the region.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .samples import SampleTable
from .solver import LightEstimate, row_median

REGIONS_ACROSS = 15       # image regions for the consistency pass: about 15 along the shorter side
HISTORY_FRAMES = 30       # a region's residual history older than this many frames is forgotten
HISTORY_RATE = 0.3        # weight of a new frame in a region's history
MIN_REGION_SAMPLES = 3    # a region with fewer samples has no median
MIN_REGIONS = 8           # fewer regions than this: no consistency pass
MIN_SAMPLES = 30          # fewer samples than this: no consistency pass


class RegionHistory:
    """The image cut into square blocks, and each block's recent median relative residual.

    Parameters
    ----------
    pixel_index : (M,) int
        Flat image indices of the pool's samples.
    shape : (H, W)
        The camera image's size.
    """

    def __init__(self, pixel_index: NDArray, shape: tuple[int, int]):
        h, w = shape
        block = max(4, int(round(min(h, w) / REGIONS_ACROSS)))
        rows, cols = np.divmod(pixel_index, w)
        n_regions = (-(-h // block)) * (-(-w // block))
        self.of_pool = ((rows // block) * (-(-w // block)) + cols // block).astype(
            np.uint16 if n_regions <= 2 ** 16 else np.int64)
        self.residual = np.full(n_regions, np.nan)
        self.frame = np.full(n_regions, -10 ** 9, dtype=np.int64)

    def medians(self, linear: NDArray, sel: NDArray, est: LightEstimate, table: SampleTable
                ) -> tuple[NDArray, NDArray, NDArray[np.bool_]]:
        """Per image region with >= 3 samples: (region ids, median relative residual, lit majority)."""
        pred = table.predict(sel, est.ambient, est.direct)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = (linear - pred) / pred
            rel = (np.add.reduce(rel, axis=1) / 3.0 if (pred > 0).all()       # the mean, without its wrapper
                   else np.nanmean(np.where(pred > 0, rel, np.nan), axis=1))
        region, lit = table.region[sel], table.lit[sel]
        good = np.isfinite(rel)
        if not good.all():
            rel, region, lit = rel[good], region[good], lit[good]
        # by region, and by rel within one (the order of equal rel does not matter): a value sort
        # and a stable radix sort of the 16-bit region ids, four times faster than np.lexsort
        order = np.argsort(rel)
        order = order[np.argsort(region[order], kind="stable")]
        reg_sorted, rel_sorted = region[order], rel[order]
        if not len(reg_sorted):
            return reg_sorted, rel_sorted, np.zeros(0, bool)
        start = np.concatenate(([0], np.flatnonzero(reg_sorted[1:] != reg_sorted[:-1]) + 1))  # one region's run
        count = np.diff(np.concatenate((start, [len(reg_sorted)])))
        enough = count >= MIN_REGION_SAMPLES
        lit_count = np.add.reduceat(lit[order].astype(float), start)[enough]    # over each whole run
        start, count = start[enough], count[enough]
        uniq, med = reg_sorted[start], rel_sorted[start + (count - 1) // 2]
        lit_share = lit_count / count
        return uniq, med, lit_share > 0.5

    def inconsistent(self, linear: NDArray, sel: NDArray, est: LightEstimate, table: SampleTable, *,
                     frame: int, deviation: float) -> NDArray[np.bool_]:
        """Samples ``sel`` of the table in regions that disagree with the fit, or changed against
        their own history; the history is updated with this frame (number ``frame``).

        Each region has a median relative residual ``r``. A region is dropped
        when ``r`` is further than ``max(deviation, 3 robust scales)`` from the
        median of all regions, or when ``r`` moved that far from the region's
        own recent history (what the model gets wrong there for good, such as
        an albedo error, is in the history and is not a change); the common
        shift of each class (the fit's own error) is taken out first.
        """
        out = np.zeros(len(sel), bool)
        if deviation <= 0 or len(sel) < MIN_SAMPLES:
            return out
        regions, med, lit = self.medians(linear, sel, est, table)
        if len(regions) < MIN_REGIONS:
            return out
        inconsistent = _far(med, np.ones(len(regions), bool), deviation)
        fresh = (frame - self.frame[regions]) <= HISTORY_FRAMES
        change = med - self.residual[regions]
        changed = np.zeros(len(regions), bool)
        for cls in (lit, ~lit):
            changed |= _far(change, cls & fresh & np.isfinite(change), deviation)
        self._remember(regions[~changed], med[~changed], fresh[~changed], frame)
        drop = np.zeros(len(self.residual), bool)
        drop[regions[inconsistent | changed]] = True
        return drop[table.region[sel]]

    def _remember(self, regions: NDArray, med: NDArray, fresh: NDArray, frame: int) -> None:
        """The regions that did not change (inconsistent ones too: a lasting model error) go into
        the history."""
        old = self.residual[regions]
        known = fresh & np.isfinite(old)
        self.residual[regions] = np.where(known, (1 - HISTORY_RATE) * old + HISTORY_RATE * med, med)
        self.frame[regions] = frame


def _far(values: NDArray, mask: NDArray, deviation: float) -> NDArray[np.bool_]:
    """Where ``values[mask]`` lie further than ``max(deviation, 3 robust scales)`` from their median."""
    v = values[mask]
    if len(v) < 4:
        return np.zeros(len(values), bool)
    centre = float(row_median(v, finite=True))     # the regions' medians are finite
    spread = 1.4826 * float(row_median(np.abs(v - centre), finite=True))
    hit = np.zeros(len(values), bool)
    hit[mask] = np.abs(v - centre) > max(deviation, 3.0 * spread)
    return hit
