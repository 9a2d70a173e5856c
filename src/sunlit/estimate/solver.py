"""The least-squares solver of thesis eq. 6.14, pure functions on arrays (SPEC §6).

Per colour channel, samples give ``pi*P/rho = ambient*Pa + direct*Pd``; it
is solved non-negatively by iteratively reweighted least squares on relative
residuals with Tukey's biweight, so that passing cars, people and their
shadows (which the masks do not all catch) fall out as outliers.
:func:`estimate_light` is the public entry on plain arrays; the estimator
calls :func:`solve_channels` on its channel-major sample tables.

References
----------
Andersen, M., Jensen, T. (2005), ch. 6.4-6.6 (eq. 6.14).
Holland, P., Welsch, R. (1977). Robust regression using iteratively
reweighted least-squares. Communications in Statistics 6(9).
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..tolerances import tol

TUKEY_C = 4.685
BOUNCE_UNCERTAINTY = 3.0  # the bounce part of a prediction counts as this many times less certain than the pixel
MIN_SCALE = 0.01          # floor of the robust residual scale (relative)
IRLS_ITERATIONS = 8
IRLS_TOLERANCE = 5e-3     # relative change of the solution that ends the iterations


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
        if det > tol.singular_rel * max(saa * sdd, 1e-300):     # 1e-300: a product of tiny sums is not 0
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


def row_median(values: NDArray, valid: NDArray | None = None, *, finite: bool = False) -> NDArray:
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
            return np.maximum(row_median(r, valid & np.isfinite(r)), 0.0)[None, :]
        a, d = cols
        share = np.where(valid, d / np.maximum(a, tol.tiny), np.nan)
        lo = np.nanquantile(share, 0.25, axis=-1)[:, None]
        hi = np.nanquantile(share, 0.75, axis=-1)[:, None]
        low = valid & (share <= lo)
        high = valid & (share >= hi)
        pa = row_median(y / a, low & np.isfinite(y / a))
        rd = (y - a * pa[:, None]) / d
        pd = np.where(hi[:, 0] > lo[:, 0], row_median(rd, high & np.isfinite(rd)), 0.0)
    return np.stack([np.maximum(pa, 0.0), np.maximum(pd, 0.0)])


def design_products(y: NDArray, x_cols: NDArray, unc: NDArray | None) -> NDArray[np.float64]:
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


class _Irls:
    """The arrays one IRLS run works on, channel-major, built once: the observations with their
    relative noise model, the products of the normal equations (:func:`design_products`) and
    scratch for predictions. The inputs are not modified.

    A sample's variance is its pixel's (``|y|`` plus 5 % of the channel's median level, squared:
    noise grows with the signal) plus ``BOUNCE_UNCERTAINTY^2`` times that of its predicted
    bounce light.
    """

    def __init__(self, y: NDArray, x_cols: NDArray, unc: NDArray | None, valid: NDArray,
                 design: NDArray | None):
        every = bool(valid.all())
        self.y = y if every else np.where(valid, y, 0.0)
        if not every:
            x_cols = np.where(valid, x_cols, 0.0)
            unc = np.where(valid, unc, 0.0) if unc is not None else None
        self.x_cols, self.valid = x_cols, valid
        self.mask = None if every else valid
        self.k, (c, _) = len(x_cols), self.y.shape
        noise2 = np.abs(self.y)
        level = np.maximum(row_median(noise2, self.mask, finite=True), tol.tiny)[:, None]
        noise2 += 0.05 * level
        np.square(noise2, out=noise2)
        self.noise2 = noise2
        self.vw = None if every else valid.astype(np.float64)
        self.plain = np.divide(1.0 if self.vw is None else self.vw, noise2)
        self.floor = 0.05 * level
        self.nb = self.k if unc is not None else 0
        if design is None:
            design = design_products(self.y, x_cols, unc)
        self.cols, self.prods = design[:, :self.k + self.nb], design[:, self.k + self.nb:]
        self.xm = np.zeros((c, 2 if self.nb else 1, self.k + self.nb))

    def predict(self, x: NDArray | list) -> NDArray:
        """(C, 1 or 2, M): the prediction of ``x`` (C, K; a channel's unknowns per row) and its bounce part."""
        self.xm[:, 0, :self.k] = x
        if self.nb:
            self.xm[:, 1, self.k:] = x
        return np.matmul(self.xm, self.cols)

    def residual(self, pb: NDArray) -> NDArray:
        """Relative to the prediction (floored)."""
        pred = pb[:, 0]
        den = np.abs(pred)
        np.maximum(den, self.floor, out=den)
        r = np.subtract(self.y, pred)
        return np.divide(r, den, out=r)

    def fit(self, pb: NDArray, tukey: NDArray) -> list:
        """The weighted solution; the weights (biweight / variance) are formed in ``tukey``'s array."""
        if not self.nb:
            w = np.multiply(self.plain, tukey, out=tukey)
        else:
            var = pb[:, 1]
            np.square(var, out=var)
            var += self.noise2
            w = np.divide(tukey, var, out=tukey)
            if self.vw is not None:
                w *= self.vw
        return _wls(np.matmul(self.prods, w[:, :, None]).tolist(), self.k)

    def scale_of(self, r: NDArray) -> NDArray:
        """1.4826 MAD per channel (the residuals are finite)."""
        med = row_median(r, self.mask, finite=True)
        return 1.4826 * row_median(np.abs(r - med[:, None]), self.mask, finite=True)

    def start(self, start: NDArray | None, rescale: bool) -> list:
        """The first solution: ``start`` (rescaled by the median ratio of ``y`` to its prediction:
        exposure changes) when it is a finite, non-zero prior, else medians of ratios."""
        s0 = [] if start is None else np.asarray(start, np.float64).ravel().tolist()
        if all(map(math.isfinite, s0)) and any(v > 0 for v in s0):     # plain floats: six of them
            x = np.asarray(start, np.float64).reshape(self.k, -1)
            if rescale:
                ratio = self.y / self.predict(x.T)[:, 0]
                fac = row_median(ratio, self.valid & np.isfinite(ratio) & (ratio > 0))
                x = x * np.where(fac > 0, fac, 1.0)[None, :]
        else:
            x = _median_start(self.y, self.x_cols, self.valid)
        return x.T.tolist()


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
        terms): a shadowed wall lit mostly by the sunny ground in front of it
        weighs less on ``Pa`` than open shadowed ground does (see :class:`_Irls`).
    valid : (C, M) bool
        Samples that carry information in a channel (albedo > 0).
    start : (K, C) float, optional
        A prior solution (the last frame's); it is rescaled by the median
        ratio of ``y`` to its prediction (exposure changes) and used to start
        the iterations. Without it, medians of ratios (:func:`_median_start`).
    rescale : bool
        False: start at ``start`` as it is (a fit of the same frame: no exposure change).
    design : optional
        :func:`design_products` of these inputs, when the caller has it.

    Returns
    -------
    x : (K, C) float64
    scale : (C,) float64
        Robust scale (1.4826 MAD) of the relative residuals.
    outliers : (C,) int

    Channel-major so that each channel's samples are contiguous for the medians
    and the products. The products of the normal equations are formed once, so
    a step's weighted sums are one batched product with its weights, and one
    more gives its prediction and the bounce part of it.
    """
    run = _Irls(y, x_cols, unc, valid, design)
    c, m = run.y.shape
    if not robust:
        x = run.fit(run.predict(np.zeros((c, run.k))), np.ones((c, m)))
        return np.array(x).T, run.scale_of(run.residual(run.predict(x))), np.zeros(c, np.int64)
    x = run.start(start, rescale)
    for it in range(iterations or IRLS_ITERATIONS):
        pb = run.predict(x)
        r = run.residual(pb)
        if it < 2:   # the scale settles with the first fits; later steps keep it (and save two medians)
            scale = np.maximum(run.scale_of(r), MIN_SCALE)
            inv = (1.0 / (TUKEY_C * scale))[:, None]
        w = np.multiply(r, inv, out=r)               # Tukey's biweight, in place
        np.square(w, out=w)
        np.subtract(1.0, w, out=w)
        np.maximum(w, 0.0, out=w)
        np.square(w, out=w)
        x_new = run.fit(pb, w)                       # w: the weights now, 0 where the biweight is
        done = all(abs(a - b) <= IRLS_TOLERANCE * abs(b) + tol.tiny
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
    y, valid = observations(p, rho, A, D)
    coef = np.stack([A.T, D.T])
    bounce_cm = np.stack([np.asarray(bounce[0], np.float64).T, np.asarray(bounce[1], np.float64).T]) \
        if bounce is not None else None
    return solve_channels(y.T, valid.T, coef, bounce_cm, mode=mode, ratio=ratio, robust=robust, start=start,
                           iterations=iterations)


def observations(pixels: NDArray, albedo: NDArray, ambient_coef: NDArray, direct_coef: NDArray
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """``y = pi*P/rho`` (0 where unusable) and where a sample carries information in a channel
    (albedo above ``tol.min_albedo``, everything finite); any layout, element by element."""
    valid = (albedo > tol.min_albedo) & np.isfinite(pixels) & np.isfinite(ambient_coef) & np.isfinite(direct_coef)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(valid, np.pi * pixels / np.where(valid, albedo, 1.0), 0.0), valid


def solve_channels(y: NDArray, valid: NDArray, coef: NDArray, bounce: NDArray | None, *, mode: str,
                    ratio: NDArray | None, robust: bool = True, start: tuple[NDArray, NDArray] | None = None,
                    iterations: int | None = None, rescale: bool = True,
                    design: NDArray | None = None) -> LightEstimate:
    """:func:`solve_light` channel-major: ``y = pi*P/rho`` and ``valid`` (C, M); ``coef`` = the
    ambient and direct coefficients (2, C, M); ``bounce`` their ``b_a``, ``b_d`` parts (2, C, M);
    ``rescale``: see :func:`_irls`; ``design``: :func:`design_products` of mode ``both``, when known."""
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

