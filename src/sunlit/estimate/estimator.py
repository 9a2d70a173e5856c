"""The test-then-update estimator of the thesis's pseudo code 1 (SPEC §6), with sunlit's flight
envelope: a status and advice for every frame.

References
----------
Andersen, M., Jensen, T. (2005), ch. 6.6 (pseudo code 1), 9.4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..io.images import ToneCurve
from ..lighting import SunState
from ..linalg import weighted_median
from ..masks import difference_ok
from ..prepare import ViewMaps
from ..tolerances import tol
from .filter import TemporalFilter
from .record import STATUS_ADVICE, FrameEstimate
from .regions import RegionHistory
from .samples import SampleMarks, SamplePool, SampleTable, irradiance
from .solver import IRLS_ITERATIONS, LightEstimate, solve_channels

FIRST_PASS_ITERATIONS = 2  # the first pass only selects samples and starts the second
CANDIDATE_FACTOR = 1.3     # candidates drawn per wanted sample (some fail saturation or Delta)
POOR_FIT_KEPT = 0.25       # a fit keeping fewer of its derivation samples than this is poor-fit
OVER_EXPOSED_ACCEPTED = 0.1  # a frame accepting fewer of its candidates than this ...
OVER_EXPOSED_CENTRES = 0.9   # ... with more of their centres saturated than this is over-exposed


@dataclass
class EstimatorState:
    """What the estimator remembers between frames (in exposure-normalised units)."""

    ambient: NDArray[np.float64] | None = None
    direct: NDArray[np.float64] | None = None
    ratio: NDArray[np.float64] | None = None     # Pd / Pa, survives exposure changes
    frames_seen: int = 0
    residual: float = float("nan")               # the last derivation's robust relative residual (inf: it kept
                                                 # too few of its samples)


def deviation(linear: NDArray, pred: NDArray) -> float:
    """The test statistic: the largest over channels of the median signed relative deviation.

    Pixel noise and the albedo's own errors scatter each sample about its
    prediction with zero median: their spread (5-10 % per sample on
    path-traced or real frames) passes, while a change of the light shifts
    every sample of a class one way and moves the median by that change.
    The thesis's mean absolute deviation counts that scatter as change, so
    noise alone failed its test on 28 of 30 identical frames.

    Parameters
    ----------
    linear, pred : (M, 3) float
        Observed and predicted linear pixels of one class.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = (linear - pred) / pred
    finite = np.isfinite(rel)
    out = [np.median(rel[finite[:, k], k]) for k in range(rel.shape[1]) if finite[:, k].any()]
    return float(np.max(np.abs(out))) if out else np.nan


def solve_mode(lit: NDArray[np.bool_], below: bool, accept_min: int) -> tuple[str | None, str]:
    """Which unknowns samples of these classes can carry: (solve mode or None, status).

    A class with fewer than ``accept_min`` samples carries nothing; the other then gives its
    light and the missing one follows by the last ``Pd/Pa`` (SPEC §6.5)."""
    n_lit = int(np.count_nonzero(lit))
    n_sh = len(lit) - n_lit
    m = accept_min
    if below:
        return ("no_sun" if n_lit + n_sh >= m else None), "sun-below-horizon"
    if n_lit >= m and n_sh >= m:
        return "both", "ok"
    if n_sh >= m:
        return "ratio_direct", "no-lit-samples"
    if n_lit >= m:
        return "ratio_ambient", "no-shadow-samples"
    return None, "too-few-samples"


@dataclass
class _Drawn:
    """A frame's drawn candidates (pool indices) and their acceptance."""

    idx: NDArray
    ok: NDArray[np.bool_]
    linear: NDArray
    marks: SampleMarks
    over_exposed: bool = False


class Estimator:
    """Thesis pseudo code 1 with sunlit's flight envelope.

    Parameters
    ----------
    view, albedo, diffuse_mask, tone_curve
        The camera's maps, albedo, ``psi`` and tone curve, as :class:`SamplePool` takes them.
    options : sunlit.scene.EstimationOptions
    initial_ratio : (3,) float
        ``Pd/Pa`` before any estimate (the capture's), used when the first
        frame lacks a class.
    seed : int
        With ``frame_index`` given to :meth:`process`, a frame's samples are drawn from a stream
        of (``seed``, its index) alone: a run cut into chunks draws what the whole run draws.

    Each frame is handed the :class:`~sunlit.lighting.SunState` of its sun;
    a new state (the pipeline makes one per sun move) refreshes the samples'
    light terms and ``kappa``.
    """

    def __init__(self, view: ViewMaps, albedo: NDArray, diffuse_mask: NDArray | None, tone_curve: ToneCurve,
                 options, *, initial_ratio: NDArray, seed: int = 0):
        self.opts = options
        self.tone_curve = tone_curve
        self.samples = SamplePool(view, albedo, diffuse_mask, tone_curve, saturation=options.saturation,
                                  difference_deviation=options.difference_deviation)
        self.regions = RegionHistory(self.samples.pixel_index, self.samples.shape)
        self.seed = seed
        self.rng = np.random.default_rng(seed)      # the stream of frames given no index
        self.state = EstimatorState(ratio=np.asarray(initial_ratio, np.float64))
        self.filter = TemporalFilter(options.filter, options.filter_strength)
        self.sun: SunState | None = None
        self._taken = False             # a state swapped in by take_sun, not yet reported

    def update_sun(self, sun: SunState) -> bool:
        """Take the camera's terms of a sun state; False when it is the one already held."""
        if sun is self.sun:
            return False
        self.samples.update_sun(sun.camera, self.opts.penumbra_px)
        self.sun = sun
        return True

    def take_sun(self, sun: SunState, pool: SamplePool) -> None:
        """A sun state whose sample pool was refreshed elsewhere (off the frame path); the next frame's
        ``sun_update`` says so."""
        self.samples, self.sun = pool, sun
        self._taken = True

    # ---------------------------------------------------------- per frame

    def process(self, codes: NDArray | None, sun: SunState | None, *, exposure_stops: float | None = None,
                error: str | None = None, frame_index: int | None = None) -> FrameEstimate:
        """Estimate one frame. ``codes``: (H, W, 3) code values in [0, 1], or None if unreadable;
        ``sun``: the state of the frame's sun (may be None for an unreadable frame).

        Thesis pseudo code 1: the last estimate is tested on ``test_samples``
        per class; only when a class deviates by more than ``deviation`` are
        ``derivation_samples`` solved for, in two passes: a robust fit on
        ``psi & kappa & delta`` and ``Delta`` against the last estimate (per
        class, unless it rejects most of the class: then the light has changed
        colour); then ``Delta`` against that fit of this very frame and a refit
        without the image regions that disagree with it.

        ``frame_index``: the frame's number in its sequence; its samples are then drawn from
        ``(seed, frame_index)``, so that they do not depend on the frames run before it.

        Returns the frame's estimate (light in the frame's camera units, status, counts).
        """
        scale = float(2.0 ** exposure_stops) if exposure_stops is not None else 1.0
        rec = FrameEstimate()
        if codes is None:
            rec.status = "unreadable"
            return self._finish(rec, scale, error)
        self.state.frames_seen += 1
        below = bool(sun.sun_dir[2] <= 0)
        rec.sun_update = self.update_sun(sun) or self._taken
        self._taken = False
        rng = self.rng if frame_index is None else np.random.default_rng((self.seed, frame_index))
        drawn = self._draw(codes.reshape(-1, 3), scale, rec, rng)
        if drawn.over_exposed:
            return self._finish(rec, scale, marks=drawn.marks)
        test, derive = self._split(np.nonzero(drawn.ok)[0], drawn)
        need = self.state.ambient is None
        if not need and len(test):
            need = self._test(drawn, test, rec)
        lit_d = self.samples.lit[drawn.idx[derive]]
        rec.samples_lit, rec.samples_shadow = int(lit_d.sum()), int((~lit_d).sum())
        mode, rec.status = solve_mode(lit_d, below, self.opts.accept_min)
        if mode is None:
            drawn.marks.rejected(derive)
            return self._finish(rec, scale, marks=drawn.marks)
        if rec.status != "ok":
            need = True
        if not need:          # the last estimate still explains the frame: so does its fit (see _finish)
            return self._finish(rec, scale, marks=drawn.marks)
        self._derive(drawn, derive, mode, below, rec)
        return self._finish(rec, scale, marks=drawn.marks)

    def _draw(self, codes_flat: NDArray, scale: float, rec: FrameEstimate, rng: np.random.Generator) -> _Drawn:
        """Draw candidates and accept them as far as needed (an over-exposed frame: all rejected)."""
        opts = self.opts
        want = opts.test_samples + opts.derivation_samples
        pool = self.samples
        idx = pool.draw(rng, int(CANDIDATE_FACTOR * want))
        got = pool.accept_drawn(codes_flat, idx, scale, want)
        idx = idx[:len(got.ok)]
        rec.rejected_saturation = got.counts["rejected_saturation"]
        rec.rejected_penumbra = got.counts["rejected_penumbra"]
        marks = SampleMarks(idx)
        # candidates are drawn off the penumbra: report how much of the usable view kappa takes out
        rec.penumbra_pixels = int(len(pool) - len(pool.candidates))
        # an accepted sample's centre is not saturated: only a frame accepting few can be over-exposed
        if len(idx) and got.ok.mean() < OVER_EXPOSED_ACCEPTED and \
                np.mean(np.any(got.centre > opts.saturation[1], axis=1)) > OVER_EXPOSED_CENTRES:
            rec.status = "over-exposed"
            marks.rejected(np.arange(len(idx)))
            return _Drawn(idx, got.ok, got.linear, marks, over_exposed=True)
        return _Drawn(idx, got.ok, got.linear, marks)

    def _split(self, acc: NDArray, drawn: _Drawn) -> tuple[NDArray, NDArray]:
        """The accepted candidates' test and derivation samples (positions in the drawn ones);
        the candidates looked at before them and not accepted are marked rejected."""
        opts = self.opts
        if self.state.ambient is not None:
            test, derive = acc[:opts.test_samples], acc[opts.test_samples:opts.test_samples + opts.derivation_samples]
            if len(derive) < opts.derivation_samples // 2:
                derive = acc[:opts.derivation_samples]
        else:
            test, derive = acc[:0], acc[:opts.derivation_samples]
        last = max(test.max(initial=-1), derive.max(initial=-1))     # candidates looked at up to here
        drawn.marks.rejected(np.flatnonzero(~drawn.ok[:last + 1]) if last >= 0 else np.flatnonzero(~drawn.ok))
        return test, derive

    def _test(self, drawn: _Drawn, test: NDArray, rec: FrameEstimate) -> bool:
        """The test of the last estimate on the test samples, per class: True when it no longer
        explains the frame (its colours, or a class deviating by more than ``deviation``)."""
        opts = self.opts
        albedo_t, coef_t = self.samples.rows(drawn.idx[test])            # the test samples' rows, read once
        lin_t = drawn.linear[test]
        irr_t = irradiance(coef_t, self.state.ambient, self.state.direct)
        keep_t = difference_ok(lin_t, albedo_t, irr_t, opts.difference_deviation)
        t = test[keep_t]
        lit_t = self.samples.lit[drawn.idx[t]]
        drawn.marks.rejected(test)
        drawn.marks.used(t, lit_t)
        need = len(t) < len(test) // 2      # the last estimate no longer explains the frame's colours
        pred_t = albedo_t[keep_t] / np.pi * irr_t[keep_t]
        for name, cls in (("lit", lit_t), ("shadow", ~lit_t)):
            if cls.sum() >= max(3, opts.accept_min // 4):
                dev = deviation(lin_t[keep_t][cls], pred_t[cls])
                setattr(rec, f"test_deviation_{name}", dev)
                need |= bool(dev > opts.deviation)
        return need

    def _derive(self, drawn: _Drawn, derive: NDArray, mode: str, below: bool, rec: FrameEstimate) -> None:
        """The two passes of a derivation and the update of the state from their fit."""
        lin = drawn.linear[derive]
        pool_idx = drawn.idx[derive]
        table = SampleTable(self.samples, pool_idx, lin, self.regions.of_pool[pool_idx])
        sel, mode, first = self._first_pass(table, mode, below, rec)
        sel, mode = self._second_pass(table, lin, sel, mode, first, below, rec)
        est = self._solve(table, sel, mode, start=(first.ambient, first.direct))
        lit_final = table.lit[sel]
        drawn.marks.rejected(derive)
        drawn.marks.used(derive[sel], lit_final)
        rec.samples_lit, rec.samples_shadow = int(lit_final.sum()), int((~lit_final).sum())
        rec.residual = self._view_residual(table, sel, est)
        # a fit that leaves a large residual, or that explains only a small part of the samples it drew,
        # is a poor one (a wrong time or place: the shadows the model casts are not the frame's)
        kept = len(sel) / max(1, len(derive))
        self.state.residual = rec.residual if kept >= POOR_FIT_KEPT else np.inf
        rec.rejected_outliers = int(np.max(est.outliers))
        rec.updated = self._update(est, mode)

    def _class_weights(self, lit: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Per sample, its class's share of the view over its share of the samples (the draw gives a small
        class half of them, :meth:`SamplePool.draw`). Not in the fit: weighed back there, the plaza's few
        shadowed samples, lit mostly by bounce light, lost to the lit ones again (Pd/Pa 8 % -> 19 %)."""
        view_lit = self.samples.lit_share
        drawn_lit = float(lit.mean()) if len(lit) else 0.0
        return np.where(lit, view_lit / max(drawn_lit, tol.tiny), (1.0 - view_lit) / max(1.0 - drawn_lit, tol.tiny))

    def _view_residual(self, table: SampleTable, sel: NDArray, est: LightEstimate) -> float:
        """The fit's robust relative residual (1.4826 MAD, mean over channels) over the view: each class
        weighed by its share of the view over its share of the samples (the draw gives a small class
        half of them, :meth:`SamplePool.draw`), so that ``poor_fit`` judges what it was set on."""
        y, valid, coef, _, _ = table.solver_inputs(sel)
        pred = coef[0] * est.ambient[:, None] + coef[1] * est.direct[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(valid, (y - pred) / np.maximum(np.abs(pred), tol.tiny), np.nan).T     # (M, C)
        w = self._class_weights(table.lit[sel])
        scales = []
        for c in range(r.shape[1]):
            ok = np.isfinite(r[:, c])
            if ok.sum() < 2:
                continue
            rc, wc = r[ok, c:c + 1], w[ok]
            centre = weighted_median(rc, wc)
            scales.append(1.4826 * float(weighted_median(np.abs(rc - centre), wc)[0]))
        return float(np.mean(scales)) if scales else float(np.mean(est.residual))

    def _first_pass(self, table: SampleTable, mode: str, below: bool, rec: FrameEstimate
                    ) -> tuple[NDArray, str, LightEstimate]:
        """``Delta`` against the last estimate (per class, unless it has gone stale), robust fit."""
        sel = np.arange(len(table.lit))            # indices into the table
        if self.state.ambient is not None:
            keep, bypassed = table.delta_by_class(sel, self.state.ambient, self.state.direct)
            mode1, _ = solve_mode(table.lit[keep], below, self.opts.accept_min)
            if mode1 == mode:
                sel = sel[keep]
            rec.difference_bypassed = ",".join(bypassed)
        return sel, mode, self._solve(table, sel, mode, iterations=FIRST_PASS_ITERATIONS)

    def _second_pass(self, table: SampleTable, lin: NDArray, sel: NDArray, mode: str, first: LightEstimate,
                     below: bool, rec: FrameEstimate) -> tuple[NDArray, str]:
        """``Delta`` against this frame's own first fit, and without the image regions that
        disagree with it: the samples and the mode of the refit."""
        keep = table.difference(sel, first.ambient, first.direct)
        rec.rejected_difference = int((~keep).sum())
        mode2, status2 = solve_mode(table.lit[sel[keep]], below, self.opts.accept_min)
        if mode2 is not None:
            sel, mode, rec.status = sel[keep], mode2, status2
        bad = self.regions.inconsistent(lin[sel], sel, first, table, frame=self.state.frames_seen,
                                        deviation=self.opts.region_deviation)
        if bad.any():
            mode3, _ = solve_mode(table.lit[sel[~bad]], below, self.opts.accept_min)
            if mode3 == mode:
                sel = sel[~bad]
                rec.rejected_region = int(bad.sum())
        return sel, mode

    def _update(self, est: LightEstimate, mode: str) -> str:
        """The state after a fit of ``mode``; which light was updated."""
        self.state.ambient, self.state.direct = est.ambient, est.direct
        if mode == "both":
            with np.errstate(divide="ignore", invalid="ignore"):
                r = est.direct / est.ambient
            self.state.ratio = np.where(np.isfinite(r), r, self.state.ratio)
            return "both"
        return "ambient" if mode in ("ratio_direct", "no_sun") else "direct"

    def _solve(self, table: SampleTable, sel: NDArray, mode: str, start: tuple[NDArray, NDArray] | None = None,
               iterations: int = IRLS_ITERATIONS) -> LightEstimate:
        """A robust fit of samples ``sel`` of the table, from ``start`` (this frame's first pass,
        taken as it is) or else the last estimate (rescaled to this frame's exposure)."""
        rescale = start is None
        if start is None and self.state.ambient is not None:
            start = (self.state.ambient, self.state.direct)
        y, valid, coef, bounce, design = table.solver_inputs(sel)
        return solve_channels(y, valid, coef, bounce, mode=mode, ratio=self.state.ratio, start=start,
                              iterations=iterations, rescale=rescale, design=design)

    def _finish(self, rec: FrameEstimate, scale: float, error: str | None = None,
                marks: SampleMarks | None = None) -> FrameEstimate:
        """The frame's light (filtered, in its camera units), the last fit's verdict, the advice."""
        if rec.status == "ok" and self.state.residual > self.opts.poor_fit:
            rec.status = "poor-fit"
        rec.samples = marks.result(self.samples.pixel_index) if marks is not None else None
        if self.state.ambient is not None:
            pa, pd = self.filter(self.state.ambient, self.state.direct) if rec.status != "unreadable" \
                else (self.state.ambient, self.state.direct)
            rec.ambient, rec.direct = np.asarray(pa) * scale, np.asarray(pd) * scale
        advice = STATUS_ADVICE[rec.status]
        rec.advice = f"{advice} ({error})" if error else advice
        return rec

    def reconstruction_levels(self, codes: NDArray, ambient: NDArray, direct: NDArray,
                              exposure_stops: float | None = None) -> tuple[float, float, int]:
        """:meth:`SamplePool.reconstruction_levels` of this estimator's samples."""
        return self.samples.reconstruction_levels(codes, ambient, direct, exposure_stops)
