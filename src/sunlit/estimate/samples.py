"""The estimator's samples (SPEC §6.3): which camera pixels can be one, how a frame's are read
and accepted (``psi & kappa & delta``, and ``Delta`` against a light), and the per-frame table
the solver passes index.

A sample is a 3x3 patch on one flat, diffuse surface: a ninth of the pixel
noise, and the blur of an albedo resampled from the panorama averages out
with the texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..io.images import ToneCurve
from ..lighting import LightTerms
from ..masks import chromaticity_matches, difference_ok, observed_chromaticity, penumbra_ok, saturation_ok
from ..prepare import ViewMaps
from ..tolerances import tol
from .solver import design_products, observations

PATCH_NORMAL_COS = 0.995  # a sample patch lies on one flat surface: normals within ~6 degrees
CODE_LEVEL_SLACK = 1e-3   # code values within this of a multiple of 1/255 (in levels) are 8-bit codes
RECON_SAMPLES = 4096      # pool samples a frame's reconstruction error is measured over (evenly spread)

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


class SampleMarks:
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
class Accepted:
    """Acceptance at a set of pool samples (SPEC §6.3).

    Attributes
    ----------
    ok : (M,) bool
        ``delta & kappa`` (and ``Delta`` when a reference light was given).
    counts : dict
        ``rejected_saturation``, ``rejected_penumbra`` (and ``rejected_difference``).
    linear : (M, 3) float64
        The patches' mean linear pixels in exposure-normalised units; NaN where
        ``delta`` fails (a saturated code has no known value).
    centre : (M, 3) float
        The code values of the samples' own (centre) pixels.
    """

    ok: NDArray[np.bool_]
    counts: dict
    linear: NDArray[np.float64]
    centre: NDArray

    @staticmethod
    def joined(parts: list["Accepted"]) -> "Accepted":
        if len(parts) == 1:
            return parts[0]
        return Accepted(np.concatenate([p.ok for p in parts]),
                        {k: sum(p.counts[k] for p in parts) for k in parts[0].counts},
                        np.concatenate([p.linear for p in parts]), np.concatenate([p.centre for p in parts]))


def irradiance(coef: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
    """``ambient_coef*Pa + direct_coef*Pd``, (M, 3), from coefficient rows (M, 12)
    (:meth:`SamplePool.coefficients`)."""
    return coef[:, 0:3] * np.asarray(ambient) + coef[:, 3:6] * np.asarray(direct)


def predict(albedo: NDArray, coef: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
    """Predicted linear pixels ``rho/pi * (ambient_coef*Pa + direct_coef*Pd)``, (M, 3), from
    albedo (M, 3) and coefficient rows (M, 12)."""
    return albedo / np.pi * irradiance(coef, ambient, direct)


def patch_albedo(albedo: NDArray, normal: NDArray, diffuse_mask: NDArray | None
                 ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """3x3 mean albedo, and where the whole 3x3 patch lies on one flat, diffuse surface.

    Parameters
    ----------
    albedo : (H, W, 3) float
        NaN where unknown.
    normal : (H, W, 3) float
        Unit normals, world ENU; NaN where the pixel sees sky.
    diffuse_mask : (H, W) bool or None
        ``psi``.
    """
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


class SamplePool:
    """The camera pixels that can be samples, their albedo, and how a frame's are read.

    Built once per estimator; :meth:`update_sun` per sun move (the light terms,
    ``kappa``, which samples are lit); :meth:`accept` per frame.

    Parameters
    ----------
    view : ViewMaps
        The camera's prepared maps (depth, normals).
    albedo : (H, W, 3) float32
        Camera albedo map (NaN where unknown).
    diffuse_mask : (H, W) bool or None
        ``psi``.
    tone_curve : ToneCurve
        Decodes code values.
    saturation : (2,) float
        ``delta``'s code-value range.
    difference_deviation : float
        ``Delta``'s largest relative chromaticity deviation.
    """

    def __init__(self, view: ViewMaps, albedo: NDArray, diffuse_mask: NDArray | None, tone_curve: ToneCurve, *,
                 saturation: tuple[float, float], difference_deviation: float):
        self.shape = view.depth.shape
        self.surface = np.isfinite(view.depth)
        self.tone_curve = tone_curve
        self.saturation = saturation
        self.difference_deviation = difference_deviation
        w = self.shape[1]
        patch, usable = patch_albedo(albedo, view.normal, diffuse_mask)
        surf_albedo = patch[self.surface]
        pool = usable[self.surface] & (np.max(surf_albedo, axis=1) > tol.min_albedo)
        self.pool = np.nonzero(pool)[0]                       # indices into the surface pixels
        self.pixel_index = np.flatnonzero(self.surface)[self.pool]   # flat image indices
        self.albedo = surf_albedo[self.pool].astype(np.float64)
        self._recon_idx = np.unique(np.linspace(0, len(self.pool) - 1, min(len(self.pool), RECON_SAMPLES))
                                    .astype(np.int64)) if len(self.pool) else np.zeros(0, np.int64)
        self.pixel_albedo = albedo[self.surface][self.pool].astype(np.float64)
        # a patch as 27 flat indices (9 pixels x 3 channels) and its channel means as one product
        # (a reduction over the middle axis of (M, 9, 3) costs 15x more)
        offsets = (np.arange(-1, 2)[:, None] * w + np.arange(-1, 2)[None, :]).ravel()
        self._patch_channels = (offsets[:, None] * 3 + np.arange(3)[None, :]).ravel()
        self._patch_mean = np.tile(np.eye(3), (9, 1)) / 9.0
        levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
        in_range = (levels >= saturation[0]) & (levels <= saturation[1])
        self._lut_in_range = np.where(in_range, tone_curve.decode(levels).astype(np.float64), np.nan)
        self._ones3 = np.ones(3)
        self.terms: LightTerms | None = None
        self.kappa: NDArray[np.bool_] | None = None
        self.lit: NDArray[np.bool_] | None = None
        self.candidates = np.zeros(0, np.int64)
        self._classes = (self.candidates, self.candidates)    # the candidates lit, and shadowed
        self.lit_share = 0.0

    def __len__(self) -> int:
        return len(self.pool)

    def update_sun(self, terms: LightTerms, penumbra_px: int) -> None:
        """The camera's light terms of a sun position: ``kappa``, which samples are lit, and the
        candidates worth drawing (off the penumbra)."""
        shadow = np.zeros(self.shape, bool)
        shadow[self.surface] = terms.sun_visibility < tol.sunlit
        kappa = penumbra_ok(shadow, penumbra_px, self.surface)
        self.kappa = kappa.ravel()[self.pixel_index]
        self.lit = terms.sun_visibility[self.pool] > tol.sunlit
        self.candidates = np.flatnonzero(self.kappa)
        self._classes = (self.candidates[self.lit[self.candidates]], self.candidates[~self.lit[self.candidates]])
        self.lit_share = len(self._classes[0]) / max(len(self.candidates), 1)    # of the view, off the penumbra
        self.terms = terms           # its table holds the coefficients

    def coefficients(self, idx: NDArray) -> NDArray[np.float32]:
        """Coefficient rows of pool samples ``idx``, (M, 12): ambient, direct, and their bounce
        parts (:attr:`LightTerms.table`; one gather, nothing copied on a sun move)."""
        return np.take(self.terms.table, self.pool[idx], axis=0)

    def rows(self, idx: NDArray) -> tuple[NDArray, NDArray]:
        """Albedo (M, 3) and coefficient rows (M, 12) of pool samples ``idx``."""
        return np.take(self.albedo, idx, axis=0), self.coefficients(idx)

    def draw(self, rng: np.random.Generator, n: int) -> NDArray[np.int64]:
        """``n`` candidates drawn with replacement (pool indices), in random order.

        Stratified by class: each class (lit, shadow) gets its share of the view, or half of the
        draw where its share is smaller and it has the pixels (as many draws as it has pixels, at
        most). A view that is 2 % shadow would otherwise give Pa ~40 of 2000 samples, and Pa's error
        goes with the smaller class's count; a least-squares fit is not biased by weighting a class."""
        if not n or not len(self.candidates):
            return np.zeros(0, np.int64)
        classes = [c for c in self._classes if len(c)]
        if len(classes) < 2:
            return self.candidates[rng.integers(0, len(self.candidates), size=n)]
        small = min(classes, key=len)
        big = max(classes, key=len)
        n_small = max(int(round(n * len(small) / len(self.candidates))), min(n // 2, len(small)))
        idx = np.concatenate([small[rng.integers(0, len(small), size=n_small)],
                              big[rng.integers(0, len(big), size=n - n_small)]])
        return idx[rng.permutation(n)]

    def difference(self, linear: NDArray, idx: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.bool_]:
        """``Delta`` at pool samples: chromaticity of ``P/rho`` against the prediction of (Pa, Pd)."""
        albedo, coef = self.rows(idx)
        return difference_ok(linear, albedo, irradiance(coef, ambient, direct), self.difference_deviation)

    def accept(self, codes_flat: NDArray, idx: NDArray, exposure_scale: float,
               reference: tuple[NDArray, NDArray] | None = None) -> Accepted:
        """Acceptance at pool samples ``idx``: ``delta & kappa``, and ``Delta`` against
        ``reference = (Pa, Pd)`` when given. ``codes_flat``: code values in [0, 1], or uint8 levels."""
        codes = codes_flat.reshape(-1)[(self.pixel_index[idx] * 3)[:, None] + self._patch_channels]   # (M, 27)
        q = None
        if codes.dtype == np.uint8:            # a decoded video frame's own levels (a live stream)
            q = codes.astype(np.intp)
            codes = codes * np.float32(1.0 / 255.0)
        else:
            probe = codes.reshape(-1)[:256] * 255.0
            if np.all(np.abs(probe - np.rint(probe)) < CODE_LEVEL_SLACK):   # 8-bit codes (checked on a few)
                q = (codes * 255.0 + 0.5).astype(np.intp)
        if q is not None:                      # 8-bit codes: tables
            # a code outside the saturation range decodes to NaN, and NaN stays in its channel's mean
            linear = np.take(self._lut_in_range, q) @ self._patch_mean / exposure_scale
            delta = np.isfinite(linear @ self._ones3)
        else:
            linear = self.tone_curve.decode(codes).astype(np.float64) @ self._patch_mean / exposure_scale
            delta = saturation_ok(codes, self.saturation)
            linear[~delta] = np.nan
        kappa = self.kappa[idx]
        ok = delta & kappa
        counts = {"rejected_saturation": int((~delta).sum()), "rejected_penumbra": int((delta & ~kappa).sum())}
        if reference is not None:
            diff = self.difference(linear, idx, *reference)
            counts["rejected_difference"] = int((ok & ~diff).sum())
            ok &= diff
        return Accepted(ok, counts, linear, codes[:, 12:15])

    def reconstruction_levels(self, codes: NDArray, ambient: NDArray, direct: NDArray,
                              exposure_stops: float | None = None) -> tuple[float, float, int]:
        """Signed mean and std of (reconstruction - frame) in 8-bit levels over the accepted pixels
        of the whole frame (SPEC §9), for an estimate in the frame's units; and their number.

        Over at most :data:`RECON_SAMPLES` pool samples spread evenly over the pool (raster order, so
        over the frame): the standard error of the mean is then a few hundredths of a level, and a
        1080p frame costs milliseconds, not most of a second over its ~1.5 million samples."""
        all_idx = self._recon_idx
        scale = float(2.0 ** exposure_stops) if exposure_stops is not None else 1.0
        ref = (np.asarray(ambient) / scale, np.asarray(direct) / scale)
        ok = self.accept(codes.reshape(-1, 3), all_idx, scale, reference=ref).ok
        if not ok.any():
            return np.nan, np.nan, 0
        sel = all_idx[ok]
        pred = predict(self.pixel_albedo[sel], self.coefficients(sel), ambient, direct)   # each pixel's own albedo
        pred_codes = self.tone_curve.encode(pred) * 255.0
        obs = codes.reshape(-1, 3)[self.pixel_index[all_idx[ok]]] * (1.0 if codes.dtype == np.uint8 else 255.0)
        err = (pred_codes - obs).ravel()
        return float(err.mean()), float(err.std()), int(ok.sum())

    def accept_drawn(self, codes_flat: NDArray, idx: NDArray, exposure_scale: float, want: int) -> Accepted:
        """:meth:`accept` of the drawn candidates ``idx`` in order, as far as it takes to accept
        ``want`` of them (or all): reading the frame's patches is most of the acceptance's time,
        and most frames accept nearly every candidate. Returns the candidates looked at.

        The first batch has a few spare (a batch is ~20 array operations); later ones are sized
        by the acceptance rate so far."""
        n = min(int(want * 1.04) + 16, len(idx))
        parts = [self.accept(codes_flat, idx[:n], exposure_scale)]
        got = int(parts[0].ok.sum())
        while got < want and n < len(idx):
            rate = max(got / n, 0.05)          # the next batch from the acceptance rate so far
            m = min(len(idx), n + int((want - got) / rate * 1.2) + 32)
            parts.append(self.accept(codes_flat, idx[n:m], exposure_scale))
            got += int(parts[-1].ok.sum())
            n = m
        return Accepted.joined(parts)


class SampleTable:
    """The per-sample arrays of a set of pool samples, gathered once per frame.

    The passes of a derivation index these small arrays (cache-friendly)
    instead of the whole pool's.

    Parameters
    ----------
    pool : SamplePool
    idx : (M,) int
        Pool indices of the samples.
    linear : (M, 3) float
        Their linear pixels.
    region : (M,) int
        Their image regions (:class:`~sunlit.estimate.regions.RegionHistory`).
    """

    def __init__(self, pool: SamplePool, idx: NDArray, linear: NDArray, region: NDArray):
        self.max_difference = pool.difference_deviation
        self.coef = pool.coefficients(idx)        # (M, 12): ambient, direct, their bounce parts
        self.albedo = np.take(pool.albedo, idx, axis=0)   # rows by np.take: 3x faster than pool.albedo[idx]
        self.bounce = pool.terms.ambient_bounce is not None
        self.lit = pool.lit[idx]
        self.region = region
        # the solver's inputs channel-major, (C, M) blocks of one array that a fit slices once:
        # ambient and direct coefficients, their bounce parts, y = pi*P/rho, valid
        cm = np.empty((18, len(idx)))
        cm[0:12] = self.coef.T
        cm[12:15], cm[15:18] = observations(np.asarray(linear, np.float64).T, self.albedo.T, cm[0:3], cm[3:6])
        self.channels = cm
        self.chromaticity = observed_chromaticity(linear, self.albedo)   # what each Delta compares
        # the two-unknown solver's products, once for all samples (each fit takes its own)
        valid = cm[15:18] > 0.5                    # the stored booleans
        coef, bounce = cm[0:6].reshape(2, 3, -1), cm[6:12].reshape(2, 3, -1) if self.bounce else None
        if not valid.all():
            coef = np.where(valid, coef, 0.0)
            bounce = np.where(valid, bounce, 0.0) if bounce is not None else None
        self.design = design_products(cm[12:15], coef, bounce)           # y is 0 where not valid already

    def solver_inputs(self, sel: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray | None, NDArray]:
        """``y``, ``valid`` (C, M), the coefficients and their bounce parts (2, C, M) of samples
        ``sel``, and their :func:`design_products` for two unknowns."""
        every = len(sel) == self.channels.shape[1]            # sel is an arange of the table
        b = self.channels if every else self.channels[:, sel]
        bounce = b[6:12].reshape(2, 3, -1) if self.bounce else None
        design = self.design if every else self.design[:, :, sel]
        return b[12:15], b[15:18] > 0.5, b[0:6].reshape(2, 3, -1), bounce, design

    def rows(self, sel: NDArray) -> tuple[NDArray, NDArray]:
        """Albedo (M, 3) and coefficient rows (M, 12) of samples ``sel`` of the table."""
        return np.take(self.albedo, sel, axis=0), np.take(self.coef, sel, axis=0)

    def predict(self, sel: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.float64]:
        return predict(*self.rows(sel), ambient, direct)

    def difference(self, sel: NDArray, ambient: NDArray, direct: NDArray) -> NDArray[np.bool_]:
        """``Delta`` at samples ``sel`` of the table against the prediction of (Pa, Pd)."""
        q, total = self.chromaticity
        return chromaticity_matches(q[sel], total[sel], irradiance(np.take(self.coef, sel, axis=0), ambient, direct),
                                    self.max_difference)

    def delta_by_class(self, sel: NDArray, ambient: NDArray, direct: NDArray) -> tuple[NDArray[np.bool_], list[str]]:
        """``Delta`` against (Pa, Pd) per class, except where it rejects most of a class: the
        samples kept, and the classes (``"lit"``, ``"shadow"``) it was bypassed for.

        Delta is there for people and cars, a minority: when it rejects most
        of a class, the reference no longer fits this frame's light (a cloud,
        a change of colour) and the robust solver decides for that class instead.
        """
        diff = self.difference(sel, ambient, direct)
        lit = self.lit[sel]
        keep = np.ones(len(sel), bool)
        bypassed = []
        for name, cls in (("lit", lit), ("shadow", ~lit)):
            rejected = cls & ~diff
            if rejected.sum() > 0.5 * max(cls.sum(), 1):
                bypassed.append(name)
            else:
                keep &= ~rejected
        return keep, bypassed
