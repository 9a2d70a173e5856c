"""Online light estimation (SPEC §6): ``estimate_light`` on arrays and the
test-then-update estimator of the thesis's pseudo code 1.

Per colour channel, the accepted samples give the least-squares system of
thesis eq. 6.14, ``pi*P/rho = ambient*Pa + direct*Pd``; it is solved
non-negatively by iteratively reweighted least squares on relative residuals
with Tukey's biweight, so that passing cars, people and their shadows (which
the masks do not all catch) fall out as outliers.

References
----------
Andersen, M., Jensen, T. (2005), ch. 6.4-6.6 (eq. 6.14, pseudo code 1), 9.4.
Holland, P., Welsch, R. (1977). Robust regression using iteratively
reweighted least-squares. Communications in Statistics 6(9).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .masks import chromaticity_matches, difference_ok, observed_chromaticity, penumbra_ok, saturation_ok
from .tolerances import tol

TUKEY_C = 4.685
PATCH_NORMAL_COS = 0.995  # a sample patch lies on one flat surface: normals within ~6 degrees
BOUNCE_UNCERTAINTY = 3.0  # the bounce part of a prediction counts as this many times less certain than the pixel
REGIONS_ACROSS = 15       # image regions for the consistency pass: about 15 along the shorter side
HISTORY_FRAMES = 30       # a region's residual history older than this many frames is forgotten
HISTORY_RATE = 0.3        # weight of a new frame in a region's history
MIN_SCALE = 0.01          # floor of the robust residual scale (relative)
IRLS_ITERATIONS = 8
IRLS_TOLERANCE = 5e-3     # relative change of the solution that ends the iterations
FIRST_PASS_ITERATIONS = 2 # the first pass only selects samples and starts the second
CANDIDATE_FACTOR = 1.3    # candidates drawn per wanted sample (some fail saturation or Delta)
POOR_FIT_KEPT = 0.25      # a fit keeping fewer of its derivation samples than this is poor-fit

STATUS_ADVICE = {
    "ok": "",
    "no-lit-samples": "no usable sunlit pixels: Pa was estimated from the shadowed ones and Pd carried "
                      "by the last Pd/Pa ratio; keep some sunlit, diffuse surface in view",
    "no-shadow-samples": "no usable shadowed pixels: Pd was estimated from the sunlit ones and Pa carried "
                         "by the last Pd/Pa ratio; keep some shadowed, diffuse surface in view",
    "too-few-samples": "too few usable pixels in both classes: the last estimate is kept; check the diffuse "
                       "mask, the exposure and [estimation] saturation",
    "sun-below-horizon": "the sun is below the horizon: Pd = 0 and only the sky is estimated",
    "over-exposed": "most pixels are saturated: the last estimate is kept; lower the exposure or widen "
                    "[estimation] saturation",
    "unreadable": "the frame could not be read and was skipped",
    "poor-fit": "the light model explains this frame poorly (its fit leaves a relative residual above "
                "[estimation] poor_fit, or keeps under a quarter of its samples): the shadows it casts may not "
                "fall where the frame's do; check the "
                "frame times (and their UTC offset), [site] latitude/longitude, the camera pose and the geometry",
}


SAMPLE_REJECTED = 0   # drawn and examined, then rejected (a mask, Delta or an inconsistent region)
SAMPLE_DIRECT = 1     # used, in sunlight: carries Pd and Pa
SAMPLE_AMBIENT = 2    # used, in shadow: carries Pa only


@dataclass
class Samples:
    """Where a frame's samples were and what became of them (for the viewer and reports).

    Attributes
    ----------
    pixels : (M,) int64
        Flat camera-image indices (``row * width + col``) of the examined samples.
    kind : (M,) int8
        ``SAMPLE_DIRECT``, ``SAMPLE_AMBIENT`` or ``SAMPLE_REJECTED``.
    """

    pixels: NDArray[np.int64]
    kind: NDArray[np.int8]


class _SampleMarks:
    """The fate of each drawn candidate while a frame is processed (-1: not examined)."""

    def __init__(self, idx: NDArray):
        self.idx = idx
        self.kind = np.full(len(idx), -1, np.int8)

    def used(self, positions: NDArray, lit: NDArray) -> None:
        self.kind[positions] = np.where(lit, SAMPLE_DIRECT, SAMPLE_AMBIENT)

    def rejected(self, positions: NDArray) -> None:
        self.kind[positions] = SAMPLE_REJECTED

    def result(self, pixel_index: NDArray) -> Samples:
        shown = self.kind >= 0
        return Samples(pixel_index[self.idx[shown]], self.kind[shown])


@dataclass
class LightEstimate:
    """Sun and sky strength in camera units (SPEC §1).

    Attributes
    ----------
    ambient : (3,) float64
        ``Pa``: the sky's irradiance on open horizontal ground.
    direct : (3,) float64
        ``Pd``: the sun's irradiance on a surface facing it.
    residual : (3,) float64
        Robust scale of the relative residuals per channel.
    used : (3,) int
        Samples that carried information per channel (albedo > 0).
    outliers : (3,) int
        Samples the robust solver rejected per channel.
    """

    ambient: NDArray[np.float64]
    direct: NDArray[np.float64]
    residual: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    used: NDArray[np.int64] = field(default_factory=lambda: np.zeros(3, np.int64))
    outliers: NDArray[np.int64] = field(default_factory=lambda: np.zeros(3, np.int64))


def _wls(g: list, k: int) -> list[tuple[float, ...]]:
    """Non-negative weighted least squares in one or two unknowns, per channel, from the
    weighted sums of the column products.

    Parameters
    ----------
    g : (C, P, 1) nested list
        Per channel, ``sum(w*a*a), sum(w*a*y)`` (one unknown) or ``sum(w*a*a), sum(w*a*d),
        sum(w*d*d), sum(w*a*y), sum(w*d*y), sum(w*y*y)`` (two).

    Returns
    -------
    (C, k) nested list of floats: the solution per channel (NaN as 0, as ``np.nan_to_num``).

    Plain floats: ten times faster than numpy on arrays of three.
    """
    out = []
    if k == 1:
        for (saa,), (sya,), _ in g:
            out.append((_finite(max(sya / saa, 0.0)) if saa > 0 else 0.0,))
        return out
    for (saa,), (sad,), (sdd,), (sya,), (syd,), (syy,) in g:
        det = saa * sdd - sad * sad
        if det > 1e-12 * max(saa * sdd, 1e-300):
            xa, xd = (sdd * sya - sad * syd) / det, (saa * syd - sad * sya) / det
            if xa >= 0 and xd >= 0:
                out.append((_finite(xa), _finite(xd)))
                continue
        # the constrained optimum lies on an axis: the one of the smaller weighted cost
        only_a = max(sya / saa, 0.0) if saa > 0 else 0.0
        only_d = max(syd / sdd, 0.0) if sdd > 0 else 0.0
        cost_a = syy - 2.0 * only_a * sya + only_a * only_a * saa
        cost_d = syy - 2.0 * only_d * syd + only_d * only_d * sdd
        out.append((_finite(only_a), 0.0) if cost_a <= cost_d else (0.0, _finite(only_d)))
    return out


def _finite(v: float) -> float:
    """``np.nan_to_num`` of one float."""
    if math.isfinite(v):
        return v
    return 0.0 if math.isnan(v) else math.copysign(sys.float_info.max, v)


def _row_median(values: NDArray, valid: NDArray | None = None, *, finite: bool = False) -> NDArray:
    """Median along the last axis, per row (a channel's samples); where ``valid`` is given and
    not all true, of the valid ones (the lower middle), 0 for a row without any.

    ``finite=True``: the caller knows there is no NaN (NaN in, NaN out otherwise, as
    ``np.median``). Long rows by a partition (twice as fast as a sort, which short ones take).
    """
    m = values.shape[-1]
    if m == 0:
        return np.zeros(values.shape[:-1])
    if valid is None or valid.all():
        h = m // 2
        if m < 512:
            p = np.sort(values, axis=-1)
            out = 0.5 * (p[..., (m - 1) // 2] + p[..., h])
            return out if finite else np.where(np.isnan(p[..., -1]), np.nan, out)
        p = np.partition(values, h, axis=-1)
        out = p[..., h] if m % 2 else 0.5 * (np.maximum.reduce(p[..., :h], axis=-1) + p[..., h])
        return out if finite else np.where(np.isnan(values).any(axis=-1), np.nan, out)
    s = np.sort(np.where(valid, values, np.inf), axis=-1)
    n = valid.sum(axis=-1)
    k = np.maximum((n - 1) // 2, 0)
    out = np.take_along_axis(s, k[..., None], axis=-1)[..., 0]
    return np.where(n > 0, out, 0.0)


def _median_start(y: NDArray, cols: NDArray, valid: NDArray) -> NDArray:
    """A start for IRLS that half the samples cannot spoil: medians of ratios, per channel.

    One unknown: ``median(y / c)``. Two: ``Pa`` from the quarter of samples
    with the least direct share (``d/a``), then ``Pd`` from the quarter with
    the most, given that ``Pa``. ``y``, ``valid``: (C, M); ``cols``: (K, C, M).
    """
    if y.shape[-1] == 0:
        return np.zeros((len(cols), y.shape[0]))
    with np.errstate(divide="ignore", invalid="ignore"):
        if len(cols) == 1:
            r = y / cols[0]
            return np.maximum(_row_median(r, valid & np.isfinite(r)), 0.0)[None, :]
        a, d = cols
        share = np.where(valid, d / np.maximum(a, 1e-12), np.nan)
        lo = np.nanquantile(share, 0.25, axis=-1)[:, None]
        hi = np.nanquantile(share, 0.75, axis=-1)[:, None]
        low = valid & (share <= lo)
        high = valid & (share >= hi)
        pa = _row_median(y / a, low & np.isfinite(y / a))
        rd = (y - a * pa[:, None]) / d
        pd = np.where(hi[:, 0] > lo[:, 0], _row_median(rd, high & np.isfinite(rd)), 0.0)
    return np.stack([np.maximum(pa, 0.0), np.maximum(pd, 0.0)])


def _design(y: NDArray, x_cols: NDArray, unc: NDArray | None) -> NDArray[np.float64]:
    """What the IRLS steps multiply, (C, K [+ K] + P, M), from ``y`` (C, M) and the columns and
    their bounce parts (K, C, M), each 0 where a sample is not valid: per channel the columns,
    the bounce parts times their uncertainty, then the products that the weighted sums of
    :func:`_wls` are of (a*a, a*d, d*d, a*y, d*y, y*y; or a*a, a*y, y*y)."""
    k, (c, m) = len(x_cols), y.shape
    nb = k if unc is not None else 0
    pairs = [(0, 0), (0, 1), (1, 1)] if k == 2 else [(0, 0)]
    out = np.empty((c, k + nb + len(pairs) + k + 1, m))
    out[:, :k] = x_cols.transpose(1, 0, 2)
    if nb:
        np.multiply(unc.transpose(1, 0, 2), BOUNCE_UNCERTAINTY, out=out[:, k:k + nb])
    cols, prods = out[:, :k], out[:, k + nb:]
    for n, (i, j) in enumerate(pairs):
        np.multiply(cols[:, i], cols[:, j], out=prods[:, n])
    for i in range(k):
        np.multiply(cols[:, i], y, out=prods[:, len(pairs) + i])
    np.square(y, out=prods[:, -1])
    return out


@np.errstate(divide="ignore", invalid="ignore")     # guarded where it matters (det, fac, empty classes)
def _irls(y: NDArray, x_cols: NDArray, unc: NDArray | None, valid: NDArray, *, robust: bool = True,
          start: NDArray | None = None, iterations: int | None = None, rescale: bool = True,
          design: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """IRLS with Tukey's biweight on relative residuals; non-negative; every channel at once.

    Parameters
    ----------
    y : (C, M) float
        ``pi * P / rho`` (irradiance seen by the samples).
    x_cols : (K, C, M) float
        Coefficients of the K unknowns.
    unc : (K, C, M) float or None
        The part of each column that the model knows least well (the bounce
        terms). A sample's variance is that of its pixel plus
        ``BOUNCE_UNCERTAINTY^2`` times that of its predicted bounce light, so a
        shadowed wall lit mostly by the sunny ground in front of it weighs less
        on ``Pa`` than open shadowed ground does.
    valid : (C, M) bool
        Samples that carry information in a channel (albedo > 0).
    start : (K, C) float, optional
        A prior solution (the last frame's); it is rescaled by the median
        ratio of ``y`` to its prediction (exposure changes) and used to start
        the iterations. Without it, medians of ratios (:func:`_median_start`).
    rescale : bool
        False: start at ``start`` as it is (a fit of the same frame: no exposure change).
    design : optional
        :func:`_design` of these inputs, when the caller has it.

    Returns
    -------
    x : (K, C) float64
    scale : (C,) float64
        Robust scale (1.4826 MAD) of the relative residuals.
    outliers : (C,) int

    Channel-major so that each channel's samples are contiguous for the medians
    and the products. The products of the normal equations are formed once, so
    a step's weighted sums are one batched product with its weights, and one
    more gives its prediction and the bounce part of it. The inputs are not modified.
    """
    every = bool(valid.all())
    yt = y if every else np.where(valid, y, 0.0)
    if not every:
        x_cols = np.where(valid, x_cols, 0.0)
        unc = np.where(valid, unc, 0.0) if unc is not None else None
    mask = None if every else valid
    k, (c, m) = len(x_cols), yt.shape
    noise2 = np.abs(yt)
    level = np.maximum(_row_median(noise2, mask, finite=True), 1e-12)[:, None]
    noise2 += 0.05 * level
    np.square(noise2, out=noise2)                      # relative errors: noise grows with the signal
    vw = None if every else valid.astype(np.float64)
    plain = np.divide(1.0 if vw is None else vw, noise2)
    floor = 0.05 * level
    nb = k if unc is not None else 0
    if design is None:
        design = _design(yt, x_cols, unc)
    cols, prods = design[:, :k + nb], design[:, k + nb:]
    xm = np.zeros((c, 2 if nb else 1, k + nb))

    def predict(x):                                  # (C, 1 or 2, M): the prediction and its bounce part
        xm[:, 0, :k] = x                             # x: (C, K), a channel's unknowns per row
        if nb:
            xm[:, 1, k:] = x
        return np.matmul(xm, cols)

    def residual(pb):                                # relative to the prediction (floored)
        pred = pb[:, 0]
        den = np.abs(pred)
        np.maximum(den, floor, out=den)
        r = np.subtract(yt, pred)
        return np.divide(r, den, out=r)

    def fit(pb, tukey):                              # the weights, in tukey's array: biweight / variance
        if not nb:
            w = np.multiply(plain, tukey, out=tukey)
        else:
            var = pb[:, 1]
            np.square(var, out=var)
            var += noise2
            w = np.divide(tukey, var, out=tukey)
            if vw is not None:
                w *= vw
        return _wls(np.matmul(prods, w[:, :, None]).tolist(), k)

    def scale_of(r):                                 # 1.4826 MAD (the residuals are finite)
        med = _row_median(r, mask, finite=True)
        return 1.4826 * _row_median(np.abs(r - med[:, None]), mask, finite=True)

    if not robust:
        x = fit(predict(np.zeros((c, k))), np.ones((c, m)))
        return np.array(x).T, scale_of(residual(predict(x))), np.zeros(c, np.int64)
    s0 = [] if start is None else np.asarray(start, np.float64).ravel().tolist()
    if all(map(math.isfinite, s0)) and any(v > 0 for v in s0):     # plain floats: six of them
        x = np.asarray(start, np.float64).reshape(k, -1)
        if rescale:
            ratio = yt / predict(x.T)[:, 0]
            fac = _row_median(ratio, valid & np.isfinite(ratio) & (ratio > 0))
            x = x * np.where(fac > 0, fac, 1.0)[None, :]
    else:
        x = _median_start(yt, x_cols, valid)
    x = x.T.tolist()
    for it in range(iterations or IRLS_ITERATIONS):
        pb = predict(x)
        r = residual(pb)
        if it < 2:   # the scale settles with the first fits; later steps keep it (and save two medians)
            scale = np.maximum(scale_of(r), MIN_SCALE)
            inv = (1.0 / (TUKEY_C * scale))[:, None]
        w = np.multiply(r, inv, out=r)               # Tukey's biweight, in place
        np.square(w, out=w)
        np.subtract(1.0, w, out=w)
        np.maximum(w, 0.0, out=w)
        np.square(w, out=w)
        x_new = fit(pb, w)                           # w: the weights now, 0 where the biweight is
        done = all(abs(a - b) <= IRLS_TOLERANCE * abs(b) + 1e-12
                   for ra, rb in zip(x_new, x) for a, b in zip(ra, rb))
        x = x_new
        if done:
            break
    return np.array(x).T, scale, np.sum(valid & (w <= 0), axis=1)


def solve_light(pixels: NDArray, albedo: NDArray, ambient_coef: NDArray, direct_coef: NDArray, *,
                mode: str = "both", ratio: NDArray | None = None, robust: bool = True,
                start: tuple[NDArray, NDArray] | None = None,
                bounce: tuple[NDArray, NDArray] | None = None, iterations: int | None = None) -> LightEstimate:
    """Solve ``pi*P/rho = ambient_coef*Pa + direct_coef*Pd`` per channel.

    Parameters
    ----------
    pixels, albedo, ambient_coef, direct_coef : (M, 3) float
        Linear pixels, albedo, and the coefficients of ``Pa`` and ``Pd``.
    mode : str
        ``"both"``; ``"no_sun"`` (``Pd = 0``); ``"ratio_direct"`` (``Pd =
        ratio * Pa``, Pa fitted); ``"ratio_ambient"`` (``Pa = Pd / ratio``, Pd fitted).
    ratio : (3,) float
        ``Pd/Pa`` for the ratio modes.
    start : ((3,), (3,)) float, optional
        A prior (Pa, Pd) to start the robust iterations from.
    bounce : ((M, 3), (M, 3)) float, optional
        The ``b_a``, ``b_d`` parts of the coefficients (see :func:`_irls`).
    iterations : int, optional
        At most this many IRLS steps (default ``IRLS_ITERATIONS``).

    Samples whose albedo is 0 in a channel are skipped in that channel.
    """
    if mode not in ("both", "no_sun", "ratio_direct", "ratio_ambient"):
        raise ValueError(f"mode must be 'both', 'no_sun', 'ratio_direct' or 'ratio_ambient', got {mode!r}")
    if mode.startswith("ratio") and ratio is None:
        raise ValueError(f"mode {mode!r} needs the Pd/Pa ratio")
    p = np.asarray(pixels, dtype=np.float64)
    rho = np.asarray(albedo, dtype=np.float64)
    A = np.asarray(ambient_coef, dtype=np.float64)
    D = np.asarray(direct_coef, dtype=np.float64)
    y, valid = _observations(p, rho, A, D)
    coef = np.stack([A.T, D.T])
    bounce_cm = np.stack([np.asarray(bounce[0], np.float64).T, np.asarray(bounce[1], np.float64).T]) \
        if bounce is not None else None
    return _solve_channels(y.T, valid.T, coef, bounce_cm, mode=mode, ratio=ratio, robust=robust, start=start,
                           iterations=iterations)


def _observations(pixels: NDArray, albedo: NDArray, ambient_coef: NDArray, direct_coef: NDArray
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``y = pi*P/rho`` (0 where unusable) and where a sample carries information in a channel
    (albedo above ``tol.min_albedo``, everything finite); any layout, element by element."""
    valid = (albedo > tol.min_albedo) & np.isfinite(pixels) & np.isfinite(ambient_coef) & np.isfinite(direct_coef)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(valid, np.pi * pixels / np.where(valid, albedo, 1.0), 0.0), valid


def _solve_channels(y: NDArray, valid: NDArray, coef: NDArray, bounce: NDArray | None, *, mode: str,
                    ratio: NDArray | None, robust: bool = True, start: tuple[NDArray, NDArray] | None = None,
                    iterations: int | None = None, rescale: bool = True,
                    design: NDArray | None = None) -> LightEstimate:
    """:func:`solve_light` channel-major: ``y = pi*P/rho`` and ``valid`` (C, M); ``coef`` = the
    ambient and direct coefficients (2, C, M); ``bounce`` their ``b_a``, ``b_d`` parts (2, C, M);
    ``rescale``: see :func:`_irls`; ``design``: :func:`_design` of mode ``both``, when known."""
    fit = dict(robust=robust, iterations=iterations, rescale=rescale)
    pa0 = np.asarray(start[0], np.float64) if start is not None else None
    pd0 = np.asarray(start[1], np.float64) if start is not None else None
    r = np.asarray(ratio, np.float64)[:, None] if ratio is not None else None
    a, d = coef
    if mode == "both":
        x, scale, nout = _irls(y, coef, bounce, valid, **fit, design=design,
                               start=None if pa0 is None else np.stack([pa0, pd0]))
        pa, pd = x
    elif mode == "no_sun":
        x, scale, nout = _irls(y, coef[:1], None if bounce is None else bounce[:1], valid, **fit,
                               start=None if pa0 is None else pa0[None])
        pa, pd = x[0], np.zeros(3)
    elif mode == "ratio_direct":
        unc = None if bounce is None else (bounce[0] + r * bounce[1])[None]
        x, scale, nout = _irls(y, (a + r * d)[None], unc, valid, **fit,
                               start=None if pa0 is None else pa0[None])
        pa = x[0]
        pd = r[:, 0] * pa
    else:
        safe = np.where(r > 0, r, 1.0)
        unc = None if bounce is None else (bounce[0] / safe + bounce[1])[None]
        x, scale, nout = _irls(y, (a / safe + d)[None], unc, valid, **fit,
                               start=None if pd0 is None else pd0[None])
        pd = x[0]
        pa = np.where(r[:, 0] > 0, pd / safe[:, 0], 0.0)
    return LightEstimate(np.asarray(pa, np.float64), np.asarray(pd, np.float64), np.asarray(scale, np.float64),
                         valid.sum(axis=1).astype(np.int64), np.asarray(nout, np.int64))


def estimate_light(pixels: NDArray, albedo: NDArray, ambient_weight: NDArray, sun_visibility: NDArray,
                   normals: NDArray, sun_dir: NDArray, *, ambient_bounce: NDArray | None = None,
                   direct_bounce: NDArray | None = None, robust: bool = True) -> LightEstimate:
    """``Pa`` and ``Pd`` from samples (SPEC §6, §10).

    Parameters
    ----------
    pixels : (M, 3) float
        Linear, decoded pixel values.
    albedo : (M, 3) float
        Diffuse albedo, 0..1.
    ambient_weight : (M,) or (M, 3) float
        ``c`` (thesis model) or the sky weight ``w``.
    sun_visibility : (M,) float
        ``s``: 1 = sunlit, 0 = shadowed by scene geometry.
    normals : (M, 3) float
        Unit surface normals, world ENU.
    sun_dir : (3,) float
        Unit vector towards the sun, world ENU.
    ambient_bounce, direct_bounce : (M, 3) float, optional
        ``b_a``, ``b_d`` of the GI-aware model; without them the thesis model.

    Returns
    -------
    LightEstimate
        ``.ambient`` = ``Pa`` and ``.direct`` = ``Pd``, each (3,), in the pixels' units.

    Raises
    ------
    ValueError
        On mismatched shapes or a non-unit ``sun_dir``.
    """
    p = np.asarray(pixels, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"pixels: expected shape (M, 3), got {p.shape}")
    m = len(p)

    def check(name, a, shapes):
        a = np.asarray(a, dtype=np.float64)
        if a.shape not in shapes:
            raise ValueError(f"{name}: expected shape {' or '.join(map(str, shapes))}, got {a.shape}")
        return a

    rho = check("albedo", albedo, [(m, 3)])
    w = check("ambient_weight", ambient_weight, [(m,), (m, 3)])
    s = check("sun_visibility", sun_visibility, [(m,)])
    n = check("normals", normals, [(m, 3)])
    l = check("sun_dir", sun_dir, [(3,)])
    if abs(np.linalg.norm(l) - 1.0) > tol.unit_norm:
        raise ValueError(f"sun_dir: expected a unit vector, got {l.tolist()}")
    A = np.broadcast_to(w[:, None] if w.ndim == 1 else w, (m, 3)).copy()
    D = np.repeat((s * np.maximum(n @ l, 0.0))[:, None], 3, axis=1)
    bounce = None
    if ambient_bounce is not None or direct_bounce is not None:
        b_a = check("ambient_bounce", ambient_bounce, [(m, 3)]) if ambient_bounce is not None else np.zeros((m, 3))
        b_d = check("direct_bounce", direct_bounce, [(m, 3)]) if direct_bounce is not None else np.zeros((m, 3))
        A += b_a
        D += b_d
        bounce = (b_a, b_d)
    return solve_light(p, rho, A, D, mode="both" if l[2] > 0 else "no_sun", robust=robust, bounce=bounce)


# ---------------------------------------------------------------- temporal filter


class TemporalFilter:
    """Smoothing of ``log Pa`` and ``log(Pd/Pa)`` over frames (SPEC §6.7).

    ``kind``: ``"off"``, ``"ema"`` (``m = s*m + (1-s)*x`` with strength ``s``)
    or ``"kalman"`` (random walk; the process-to-measurement noise ratio is
    ``((1-s)/s)^2``). Exposure changes move ``Pa`` in camera units: filter only
    when the exposure is fixed or known.
    """

    def __init__(self, kind: str = "off", strength: float = 0.5):
        if kind not in ("off", "ema", "kalman"):
            raise ValueError(f"filter must be 'off', 'ema' or 'kalman', got {kind!r}")
        self.kind = kind
        self.strength = float(np.clip(strength, 0.0, 0.999))
        self.mean: NDArray | None = None
        self.var: NDArray | None = None

    def __call__(self, ambient: NDArray, direct: NDArray) -> tuple[NDArray, NDArray]:
        if self.kind == "off":
            return ambient, direct
        pa = np.maximum(np.asarray(ambient, np.float64), 1e-12)
        ratio = np.maximum(np.asarray(direct, np.float64), 0.0) / pa
        x = np.concatenate([np.log(pa), np.log(np.maximum(ratio, 1e-6))])
        if self.mean is None:
            self.mean, self.var = x, np.ones_like(x)
        elif self.kind == "ema":
            self.mean = self.strength * self.mean + (1.0 - self.strength) * x
        else:
            s = max(self.strength, 1e-3)
            q = ((1.0 - s) / s) ** 2
            self.var = self.var + q
            gain = self.var / (self.var + 1.0)
            self.mean = self.mean + gain * (x - self.mean)
            self.var = (1.0 - gain) * self.var
        pa_f = np.exp(self.mean[:3])
        ratio_f = np.exp(self.mean[3:])
        ratio_f = np.where(ratio > 1e-6, ratio_f, 0.0)
        return pa_f, pa_f * ratio_f


# ---------------------------------------------------------------- the estimator


@dataclass
class EstimatorState:
    """What the estimator remembers between frames (in exposure-normalised units)."""

    ambient: NDArray[np.float64] | None = None
    direct: NDArray[np.float64] | None = None
    ratio: NDArray[np.float64] | None = None     # Pd / Pa, survives exposure changes
    frames_seen: int = 0
    residual: float = float("nan")               # the last derivation's robust relative residual (inf: it kept
                                                 # too few of its samples)


class _Table:
    """The per-sample arrays of a set of pool samples, gathered once per frame.

    The passes of a derivation index these small arrays (cache-friendly)
    instead of the whole pool's.
    """

    def __init__(self, est: "Estimator", idx: NDArray, linear: NDArray):
        self.max_difference = est.opts.difference_deviation
        self.coef = est.coefficients(idx)        # (M, 12): ambient, direct, their bounce parts
        self.albedo = np.take(est.albedo, idx, axis=0)   # rows by np.take: 3x faster than est.albedo[idx]
        self.bounce = est.terms.ambient_bounce is not None
        self.lit = est.lit[idx]
        self.region_of_pool = est.region_of_pool[idx]
        # the solver's inputs channel-major, (C, M) blocks of one array that a fit slices once:
        # ambient and direct coefficients, their bounce parts, y = pi*P/rho, valid
        cm = np.empty((18, len(idx)))
        cm[0:12] = self.coef.T
        cm[12:15], cm[15:18] = _observations(np.asarray(linear, np.float64).T, self.albedo.T, cm[0:3], cm[3:6])
        self.channels = cm
        self.chromaticity = observed_chromaticity(linear, self.albedo)   # what each Delta compares
        # the two-unknown solver's products, once for all samples (each fit takes its own)
        valid = cm[15:18] > 0.5
        coef, bounce = cm[0:6].reshape(2, 3, -1), cm[6:12].reshape(2, 3, -1) if self.bounce else None
        if not valid.all():
            coef = np.where(valid, coef, 0.0)
            bounce = np.where(valid, bounce, 0.0) if bounce is not None else None
        self.design = _design(cm[12:15], coef, bounce)           # y is 0 where not valid already

    def solver_inputs(self, sel: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray | None, NDArray]:
        """``y``, ``valid`` (C, M), the coefficients and their bounce parts (2, C, M) of samples
        ``sel``, and their :func:`_design` for two unknowns."""
        every = len(sel) == self.channels.shape[1]            # sel is an arange of the table
        b = self.channels if every else self.channels[:, sel]
        bounce = b[6:12].reshape(2, 3, -1) if self.bounce else None
        design = self.design if every else self.design[:, :, sel]
        return b[12:15], b[15:18] > 0.5, b[0:6].reshape(2, 3, -1), bounce, design

    def rows(self, sel: NDArray) -> tuple[NDArray, NDArray]:
        """Albedo (M, 3) and coefficient rows (M, 12) of samples ``sel`` of the table."""
        return np.take(self.albedo, sel, axis=0), np.take(self.coef, sel, axis=0)

    def predict(self, sel: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
        return _predict(*self.rows(sel), ambient, direct)

    def difference(self, sel: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.bool_]:
        """``Delta`` at samples ``sel`` of the table against the prediction of (Pa, Pd)."""
        q, total = self.chromaticity
        return chromaticity_matches(q[sel], total[sel], _irradiance(np.take(self.coef, sel, axis=0), ambient, direct),
                                    self.max_difference)


def _irradiance(coef: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
    """``ambient_coef*Pa + direct_coef*Pd``, (M, 3), from coefficient rows (M, 12)
    (:meth:`Estimator.coefficients`)."""
    return coef[:, 0:3] * np.asarray(ambient) + coef[:, 3:6] * np.asarray(direct)


def _predict(albedo: NDArray, coef: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
    """Predicted linear pixels ``rho/pi * (ambient_coef*Pa + direct_coef*Pd)``, (M, 3), from
    albedo (M, 3) and coefficient rows (M, 12)."""
    return albedo / np.pi * _irradiance(coef, ambient, direct)


def _deviation(linear: NDArray, pred: NDArray) -> float:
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


def _patch_albedo(albedo: NDArray, normal: NDArray, diffuse_mask: NDArray | None
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """3x3 mean albedo, and where the whole 3x3 patch lies on one flat, diffuse surface."""
    h, w = albedo.shape[:2]
    ok = np.all(np.isfinite(albedo), axis=-1) & np.all(np.isfinite(normal), axis=-1)
    if diffuse_mask is not None:
        ok &= diffuse_mask
    a = np.where(ok[..., None], albedo, 0.0).astype(np.float64)
    n = np.where(ok[..., None], normal, 0.0).astype(np.float64)
    acc = np.zeros_like(a)
    usable = ok.copy()
    usable[0, :] = usable[-1, :] = usable[:, 0] = usable[:, -1] = False
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            sa = np.roll(np.roll(a, dy, 0), dx, 1)
            acc += sa
            same = np.roll(np.roll(ok, dy, 0), dx, 1) & (np.sum(np.roll(np.roll(n, dy, 0), dx, 1) * n, axis=-1)
                                                         > PATCH_NORMAL_COS)
            usable &= same
    return acc / 9.0, usable


class Estimator:
    """Thesis pseudo code 1 with sunlit's flight envelope.

    Parameters
    ----------
    light_model : sunlit.lighting.LightModel
        Gives the per-pixel coefficients for a sun position.
    albedo : (H, W, 3) float32
        Camera albedo map (NaN where unknown).
    diffuse_mask : (H, W) bool or None
        ``psi``.
    transfer : sunlit.io.images.ToneCurve
        Decodes code values.
    options : sunlit.scene.EstimationOptions
    initial_ratio : (3,) float
        ``Pd/Pa`` before any estimate (the capture's), used when the first
        frame lacks a class.
    seed : int
    """

    def __init__(self, light_model, albedo: NDArray, diffuse_mask: NDArray | None, transfer, options,
                 *, initial_ratio: NDArray, seed: int = 0):
        self.model = light_model
        self.opts = options
        self.transfer = transfer
        view = light_model.prep.camera
        self.shape = view.depth.shape
        self.surface = np.isfinite(view.depth)
        h, w = self.shape
        # a sample is a 3x3 patch on one flat, diffuse surface: a ninth of the pixel noise, and
        # the blur of an albedo resampled from the panorama averages out with the texture
        patch_albedo, usable = _patch_albedo(albedo, view.normal, diffuse_mask)
        surf_albedo = patch_albedo[self.surface]
        pool = usable[self.surface] & (np.max(surf_albedo, axis=1) > tol.min_albedo)
        self.pool = np.nonzero(pool)[0]                       # indices into the surface pixels
        self.pixel_index = np.flatnonzero(self.surface)[self.pool]   # flat image indices
        self.albedo = surf_albedo[self.pool].astype(np.float64)
        self.pixel_albedo = albedo[self.surface][self.pool].astype(np.float64)
        # a patch as 27 flat indices (9 pixels x 3 channels) and its channel means as one product
        # (a reduction over the middle axis of (M, 9, 3) costs 15x more)
        offsets = (np.arange(-1, 2)[:, None] * w + np.arange(-1, 2)[None, :]).ravel()
        self._patch_channels = (offsets[:, None] * 3 + np.arange(3)[None, :]).ravel()
        self._patch_mean = np.tile(np.eye(3), (9, 1)) / 9.0
        levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
        in_range = (levels >= options.saturation[0]) & (levels <= options.saturation[1])
        self._lut_in_range = np.where(in_range, transfer.decode(levels).astype(np.float64), np.nan)
        self._ones3 = np.ones(3)
        self.rng = np.random.default_rng(seed)
        self.state = EstimatorState(ratio=np.asarray(initial_ratio, np.float64))
        self.filter = TemporalFilter(options.filter, options.filter_strength)
        self.terms_sun: NDArray | None = None
        self.terms = None
        self.kappa: NDArray[np.bool_] | None = None
        block = max(4, int(round(min(h, w) / REGIONS_ACROSS)))
        rows, cols = np.divmod(self.pixel_index, w)
        n_regions = (-(-h // block)) * (-(-w // block))
        self.region_of_pool = ((rows // block) * (-(-w // block)) + cols // block).astype(
            np.uint16 if n_regions <= 2 ** 16 else np.int64)
        self.region_hist = np.full(n_regions, np.nan)
        self.region_hist_frame = np.full(n_regions, -10 ** 9, dtype=np.int64)

    # ---------------------------------------------------------- sun-dependent part

    def update_sun(self, sun_dir: NDArray, *, force: bool = False) -> bool:
        """Refresh the light terms and ``kappa`` when the sun moved more than the tolerance."""
        sun_dir = np.asarray(sun_dir, np.float64)
        if not force and self.terms_sun is not None:
            cos = sum(a * b for a, b in zip(sun_dir.tolist(), self.terms_sun.tolist()))   # plain floats
            if math.degrees(math.acos(min(max(cos, -1.0), 1.0))) <= self.opts.sun_tolerance_deg:
                return False
        terms = self.model.terms(sun_dir, views=("camera",))["camera"]
        shadow = np.zeros(self.shape, bool)
        shadow[self.surface] = terms.sun_visibility < 0.5
        kappa = penumbra_ok(shadow, self.opts.penumbra_px, self.surface)
        self.kappa = kappa.ravel()[self.pixel_index]
        self.lit = terms.sun_visibility[self.pool] > 0.5
        self.candidates = np.flatnonzero(self.kappa)   # off the penumbra: the only samples worth drawing
        self.terms = terms           # its table holds the coefficients; the compositor's shadow ratio reads them
        self.terms_sun = sun_dir
        return True

    # ---------------------------------------------------------- per frame

    def coefficients(self, idx: NDArray) -> NDArray[np.float32]:
        """Coefficient rows of pool samples ``idx``, (M, 12): ambient, direct, and their bounce
        parts (:attr:`LightTerms.table`; one gather, nothing copied on a sun move)."""
        return np.take(self.terms.table, self.pool[idx], axis=0)

    def rows(self, idx: NDArray) -> tuple[NDArray, NDArray]:
        """Albedo (M, 3) and coefficient rows (M, 12) of pool samples ``idx``."""
        return np.take(self.albedo, idx, axis=0), self.coefficients(idx)

    def accepted(self, codes_flat: NDArray, idx: NDArray, exposure_scale: float,
                 reference: tuple[NDArray, NDArray] | None = None) -> tuple[NDArray, dict, NDArray]:
        """Acceptance at pool samples ``idx``: ``delta & kappa`` (and ``Delta`` against
        ``reference = (Pa, Pd)`` when given); the rejection counts; the linear pixels (NaN where
        ``delta`` fails)."""
        ok, counts, linear, _ = self._accept(codes_flat, idx, exposure_scale, reference)
        return ok, counts, linear

    def _accept(self, codes_flat: NDArray, idx: NDArray, exposure_scale: float,
                reference: tuple[NDArray, NDArray] | None = None) -> tuple[NDArray, dict, NDArray, NDArray]:
        """:meth:`accepted`, and the code values of the samples' own pixels, (M, 3).

        The linear pixels are NaN where ``delta`` fails (a saturated code has no known value).
        """
        codes = codes_flat.reshape(-1)[(self.pixel_index[idx] * 3)[:, None] + self._patch_channels]   # (M, 27)
        probe = codes.reshape(-1)[:256] * 255.0
        if np.all(np.abs(probe - np.rint(probe)) < 1e-3):     # 8-bit codes (checked on a few): tables
            q = (codes * 255.0 + 0.5).astype(np.intp)
            # a code outside the saturation range decodes to NaN, and NaN stays in its channel's mean
            linear = np.take(self._lut_in_range, q) @ self._patch_mean / exposure_scale
            delta = np.isfinite(linear @ self._ones3)
        else:
            linear = self.transfer.decode(codes).astype(np.float64) @ self._patch_mean / exposure_scale
            delta = saturation_ok(codes, self.opts.saturation)
            linear[~delta] = np.nan
        kappa = self.kappa[idx]
        ok = delta & kappa
        counts = {"rejected_saturation": int((~delta).sum()), "rejected_penumbra": int((delta & ~kappa).sum())}
        if reference is not None:
            diff = self.difference(linear, idx, *reference)
            counts["rejected_difference"] = int((ok & ~diff).sum())
            ok &= diff
        return ok, counts, linear, codes[:, 12:15]

    def _accept_drawn(self, codes_flat: NDArray, idx: NDArray, exposure_scale: float, want: int
                      ) -> tuple[NDArray, dict, NDArray, NDArray]:
        """:meth:`_accept` of the drawn candidates ``idx`` in order, as far as it takes to accept
        ``want`` of them (or all): reading the frame's patches is most of the acceptance's time,
        and most frames accept nearly every candidate. Returns the arrays of the candidates looked at.

        The first batch has a few spare (a batch is ~20 array operations); later ones are sized
        by the acceptance rate so far."""
        n = min(int(want * 1.04) + 16, len(idx))
        parts = [self._accept(codes_flat, idx[:n], exposure_scale)]
        got = int(parts[0][0].sum())
        while got < want and n < len(idx):
            rate = max(got / n, 0.05)          # the next batch from the acceptance rate so far
            m = min(len(idx), n + int((want - got) / rate * 1.2) + 32)
            parts.append(self._accept(codes_flat, idx[n:m], exposure_scale))
            got += int(parts[-1][0].sum())
            n = m
        if len(parts) == 1:
            return parts[0]
        ok, counts, linear, centre = zip(*parts)
        return (np.concatenate(ok), {k: sum(c[k] for c in counts) for k in counts[0]}, np.concatenate(linear),
                np.concatenate(centre))

    def difference(self, linear: NDArray, idx: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.bool_]:
        """``Delta`` at pool samples: chromaticity of ``P/rho`` against the prediction of (Pa, Pd)."""
        albedo, coef = self.rows(idx)
        return difference_ok(linear, albedo, _irradiance(coef, ambient, direct), self.opts.difference_deviation)

    def _mode(self, lit: NDArray[np.bool_], below: bool) -> tuple[str | None, str]:
        """Which unknowns the samples can carry: (solve mode or None, status)."""
        n_lit = int(np.count_nonzero(lit))
        n_sh = len(lit) - n_lit
        m = self.opts.accept_min
        if below:
            return ("no_sun" if n_lit + n_sh >= m else None), "sun-below-horizon"
        if n_lit >= m and n_sh >= m:
            return "both", "ok"
        if n_sh >= m:
            return "ratio_direct", "no-lit-samples"
        if n_lit >= m:
            return "ratio_ambient", "no-shadow-samples"
        return None, "too-few-samples"

    def _solve(self, table: _Table, sel: NDArray, mode: str, start: tuple[NDArray, NDArray] | None = None,
               iterations: int = IRLS_ITERATIONS) -> LightEstimate:
        """A robust fit of samples ``sel`` of the table, from ``start`` (this frame's first pass,
        taken as it is) or else the last estimate (rescaled to this frame's exposure)."""
        rescale = start is None
        if start is None and self.state.ambient is not None:
            start = (self.state.ambient, self.state.direct)
        y, valid, coef, bounce, design = table.solver_inputs(sel)
        return _solve_channels(y, valid, coef, bounce, mode=mode, ratio=self.state.ratio, start=start,
                               iterations=iterations, rescale=rescale, design=design)

    def _delta_pass(self, table: _Table, sel: NDArray, ambient: NDArray, direct: NDArray
                    ) -> tuple[NDArray[np.bool_], list[str]]:
        """``Delta`` against (Pa, Pd) per class, except where it rejects most of a class.

        Delta is there for people and cars, a minority: when it rejects most
        of a class, the reference no longer fits this frame's light (a cloud,
        a change of colour) and the robust solver decides for that class instead.
        """
        diff = table.difference(sel, ambient, direct)
        lit = table.lit[sel]
        keep = np.ones(len(sel), bool)
        bypassed = []
        for name, cls in (("lit", lit), ("shadow", ~lit)):
            rejected = cls & ~diff
            if rejected.sum() > 0.5 * max(cls.sum(), 1):
                bypassed.append(name)
            else:
                keep &= ~rejected
        return keep, bypassed

    def _region_medians(self, linear: NDArray, sel: NDArray, est: LightEstimate, table: _Table):
        """Per image region with >= 3 samples: (region ids, median relative residual, lit majority)."""
        pred = table.predict(sel, est.ambient, est.direct)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = (linear - pred) / pred
            rel = (np.add.reduce(rel, axis=1) / 3.0 if (pred > 0).all()       # the mean, without its wrapper
                   else np.nanmean(np.where(pred > 0, rel, np.nan), axis=1))
        region, lit = table.region_of_pool[sel], table.lit[sel]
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
        enough = count >= 3
        lit_count = np.add.reduceat(lit[order].astype(float), start)[enough]    # over each whole run
        start, count = start[enough], count[enough]
        uniq, med = reg_sorted[start], rel_sorted[start + (count - 1) // 2]
        lit_share = lit_count / count
        return uniq, med, lit_share > 0.5

    def _inconsistent_regions(self, linear: NDArray, sel: NDArray, est: LightEstimate,
                              table: _Table) -> NDArray[np.bool_]:
        """Samples in image regions that disagree with the fit, or changed against their own history.

        A car, a person and the light they block or reflect spoil whole
        regions by a few to tens of percent: too little, per pixel, for the
        robust solver to call them outliers, but consistent within the
        region. Each region (a block of the image) has a median relative
        residual ``r``. A region is dropped when ``r`` is further than
        ``max(region_deviation, 3 robust scales)`` from the median of all
        regions, or when ``r`` moved that far from the region's own recent
        history (what the model gets wrong there for good, such as an albedo
        error, is in the history and is not a change); the common shift of
        each class (the fit's own error) is taken out first.
        """
        out = np.zeros(len(sel), bool)
        rd = self.opts.region_deviation
        if rd <= 0 or len(sel) < 30:
            return out
        regions, med, lit = self._region_medians(linear, sel, est, table)
        if len(regions) < 8:
            return out

        def far(values, mask):
            v = values[mask]
            if len(v) < 4:
                return np.zeros(len(values), bool)
            centre = float(_row_median(v, finite=True))     # the regions' medians are finite
            spread = 1.4826 * float(_row_median(np.abs(v - centre), finite=True))
            hit = np.zeros(len(values), bool)
            hit[mask] = np.abs(v - centre) > max(rd, 3.0 * spread)
            return hit

        everything = np.ones(len(regions), bool)
        inconsistent = far(med, everything)
        fresh = (self.state.frames_seen - self.region_hist_frame[regions]) <= HISTORY_FRAMES
        change = med - self.region_hist[regions]
        changed = np.zeros(len(regions), bool)
        for cls in (lit, ~lit):
            changed |= far(change, cls & fresh & np.isfinite(change))
        # remember the regions that did not change (inconsistent ones too: a lasting model error)
        steady = ~changed
        r = regions[steady]
        old = self.region_hist[r]
        known = fresh[steady] & np.isfinite(old)
        self.region_hist[r] = np.where(known, (1 - HISTORY_RATE) * old + HISTORY_RATE * med[steady], med[steady])
        self.region_hist_frame[r] = self.state.frames_seen
        drop = np.zeros(len(self.region_hist), bool)
        drop[regions[inconsistent | changed]] = True
        return drop[table.region_of_pool[sel]]

    def process(self, codes: NDArray | None, sun_dir: NDArray, *, exposure_stops: float | None = None,
                error: str | None = None) -> dict[str, Any]:
        """Estimate one frame. ``codes``: (H, W, 3) code values in [0, 1], or None if unreadable.

        Thesis pseudo code 1: the last estimate is tested on ``test_samples``
        per class; only when a class deviates by more than ``deviation`` are
        ``derivation_samples`` solved for, in two passes: a robust fit on
        ``psi & kappa & delta`` and ``Delta`` against the last estimate (per
        class, unless it rejects most of the class: then the light has changed
        colour); then ``Delta`` against that fit of this very frame and a refit
        without the image regions that disagree with it.

        Returns the frame's record (light in the frame's camera units, status, counts).
        """
        opts = self.opts
        scale = float(2.0 ** exposure_stops) if exposure_stops is not None else 1.0
        rec: dict[str, Any] = {"status": "ok", "updated": "none", "samples_lit": 0, "samples_shadow": 0,
                               "rejected_saturation": 0, "rejected_penumbra": 0, "rejected_difference": 0,
                               "rejected_region": 0, "rejected_outliers": 0, "difference_bypassed": "",
                               "residual": np.nan,
                               "test_deviation_lit": np.nan, "test_deviation_shadow": np.nan, "sun_update": False}
        if codes is None:
            rec["status"] = "unreadable"
            return self._finish(rec, scale, error)
        self.state.frames_seen += 1
        below = bool(sun_dir[2] <= 0)
        rec["sun_update"] = self.update_sun(sun_dir)
        codes_flat = codes.reshape(-1, 3)
        want = opts.test_samples + opts.derivation_samples
        n_cand = int(CANDIDATE_FACTOR * want) if len(self.candidates) else 0
        idx = self.candidates[self.rng.integers(0, len(self.candidates), size=n_cand)] if n_cand \
            else np.zeros(0, np.int64)
        ok, counts, linear, centre = self._accept_drawn(codes_flat, idx, scale, want)
        idx = idx[:len(ok)]
        rec.update(counts)
        marks = _SampleMarks(idx)
        # candidates are drawn off the penumbra: report how much of the usable view kappa takes out
        rec["penumbra_pixels"] = int(len(self.pool) - len(self.candidates))
        # an accepted sample's centre is not saturated: only a frame accepting < 10 % can be over-exposed
        if len(idx) and ok.mean() < 0.1 and np.mean(np.any(centre > opts.saturation[1], axis=1)) > 0.9:
            rec["status"] = "over-exposed"
            marks.rejected(np.arange(len(idx)))
            return self._finish(rec, scale, marks=marks)
        acc = np.nonzero(ok)[0]
        have = self.state.ambient is not None
        if have:
            test, derive = acc[:opts.test_samples], acc[opts.test_samples:opts.test_samples + opts.derivation_samples]
            if len(derive) < opts.derivation_samples // 2:
                derive = acc[:opts.derivation_samples]
        else:
            test, derive = acc[:0], acc[:opts.derivation_samples]
        last = max(test.max(initial=-1), derive.max(initial=-1))     # candidates looked at up to here
        marks.rejected(np.flatnonzero(~ok[:last + 1]) if last >= 0 else np.flatnonzero(~ok))
        need = not have
        if have and len(test):
            albedo_t, coef_t = self.rows(idx[test])            # the test samples' rows, read once
            lin_t = linear[test]
            irr_t = _irradiance(coef_t, self.state.ambient, self.state.direct)
            keep_t = difference_ok(lin_t, albedo_t, irr_t, opts.difference_deviation)
            t = test[keep_t]
            lit_t = self.lit[idx[t]]
            marks.rejected(test)
            marks.used(t, lit_t)
            need |= len(t) < len(test) // 2      # the last estimate no longer explains the frame's colours
            pred_t = albedo_t[keep_t] / np.pi * irr_t[keep_t]
            for name, cls in (("lit", lit_t), ("shadow", ~lit_t)):
                if cls.sum() >= max(3, opts.accept_min // 4):
                    dev = _deviation(lin_t[keep_t][cls], pred_t[cls])
                    rec[f"test_deviation_{name}"] = dev
                    need |= bool(dev > opts.deviation)
        lit_d = self.lit[idx[derive]]
        rec["samples_lit"], rec["samples_shadow"] = int(lit_d.sum()), int((~lit_d).sum())
        mode, status = self._mode(lit_d, below)
        rec["status"] = status
        if mode is None:
            marks.rejected(derive)
            return self._finish(rec, scale, marks=marks)
        if status != "ok":
            need = True
        if not need:          # the last estimate still explains the frame: so does its fit (see _finish)
            return self._finish(rec, scale, marks=marks)
        # pass 1: Delta against the last estimate (per class, unless it has gone stale), robust fit
        lin = linear[derive]
        table = _Table(self, idx[derive], lin)
        sel = np.arange(len(derive))            # indices into the table
        if have:
            keep, bypassed = self._delta_pass(table, sel, self.state.ambient, self.state.direct)
            mode1, _ = self._mode(table.lit[keep], below)
            if mode1 == mode:
                sel = sel[keep]
            rec["difference_bypassed"] = ",".join(bypassed)
        first = self._solve(table, sel, mode, iterations=FIRST_PASS_ITERATIONS)
        # pass 2: Delta against this frame's own first fit, and without the image regions that
        # disagree with it; one refit
        keep = table.difference(sel, first.ambient, first.direct)
        rec["rejected_difference"] = int((~keep).sum())
        mode2, status2 = self._mode(table.lit[sel[keep]], below)
        if mode2 is not None:
            sel, mode, rec["status"] = sel[keep], mode2, status2
        bad = self._inconsistent_regions(lin[sel], sel, first, table)
        if bad.any():
            mode3, _ = self._mode(table.lit[sel[~bad]], below)
            if mode3 == mode:
                sel = sel[~bad]
                rec["rejected_region"] = int(bad.sum())
        est = self._solve(table, sel, mode, start=(first.ambient, first.direct))
        lit_final = table.lit[sel]
        marks.rejected(derive)
        marks.used(derive[sel], lit_final)
        rec["samples_lit"], rec["samples_shadow"] = int(lit_final.sum()), int((~lit_final).sum())
        rec["residual"] = float(np.mean(est.residual))
        # a fit that leaves a large residual, or that explains only a small part of the samples it drew,
        # is a poor one (a wrong time or place: the shadows the model casts are not the frame's)
        kept = len(sel) / max(1, len(derive))
        self.state.residual = rec["residual"] if kept >= POOR_FIT_KEPT else np.inf
        rec["rejected_outliers"] = int(np.max(est.outliers))
        self.state.ambient, self.state.direct = est.ambient, est.direct
        if mode == "both":
            with np.errstate(divide="ignore", invalid="ignore"):
                r = est.direct / est.ambient
            self.state.ratio = np.where(np.isfinite(r), r, self.state.ratio)
            rec["updated"] = "both"
        elif mode in ("ratio_direct", "no_sun"):
            rec["updated"] = "ambient"
        else:
            rec["updated"] = "direct"
        return self._finish(rec, scale, marks=marks)

    def _finish(self, rec: dict, scale: float, error: str | None = None, marks: _SampleMarks | None = None) -> dict:
        # a frame estimated (or passed) with the last fit takes that fit's verdict
        if rec["status"] == "ok" and self.state.residual > self.opts.poor_fit:
            rec["status"] = "poor-fit"
        rec["samples"] = marks.result(self.pixel_index) if marks is not None else None
        if self.state.ambient is None:
            pa, pd = np.full(3, np.nan), np.full(3, np.nan)
        else:
            pa, pd = self.filter(self.state.ambient, self.state.direct) if rec["status"] != "unreadable" \
                else (self.state.ambient, self.state.direct)
            pa, pd = np.asarray(pa) * scale, np.asarray(pd) * scale
        rec["ambient"], rec["direct"] = pa, pd
        advice = STATUS_ADVICE[rec["status"]]
        rec["advice"] = f"{advice} ({error})" if error else advice
        return rec

    # ---------------------------------------------------------- evaluation helper

    def reconstruction_levels(self, codes: NDArray, ambient: NDArray, direct: NDArray,
                              exposure_stops: float | None = None) -> tuple[float, float, int]:
        """Signed mean and std of (reconstruction - frame) in 8-bit levels over the accepted pixels
        of the whole frame (SPEC §9), for an estimate in the frame's units."""
        all_idx = np.arange(len(self.pool))
        scale = float(2.0 ** exposure_stops) if exposure_stops is not None else 1.0
        ref = (np.asarray(ambient) / scale, np.asarray(direct) / scale)
        ok, _, _ = self.accepted(codes.reshape(-1, 3), all_idx, scale, reference=ref)
        if not ok.any():
            return np.nan, np.nan, 0
        sel = all_idx[ok]
        pred = _predict(self.pixel_albedo[sel], self.coefficients(sel), ambient, direct)   # each pixel's own albedo
        pred_codes = self.transfer.encode(pred) * 255.0
        obs = codes.reshape(-1, 3)[self.pixel_index[all_idx[ok]]] * 255.0
        err = (pred_codes - obs).ravel()
        return float(err.mean()), float(err.std()), int(ok.sum())
