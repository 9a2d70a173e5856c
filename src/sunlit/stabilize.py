"""Frame stabilisation (SPEC §12, ``[camera] stabilize``): each frame registered to the reference view.

A camera on a pole moves with the wind by a pixel or two; the prepared maps
(albedo, normals, shadows) are of one view, so a frame is first brought into
that view and the objects are drawn back where the scene moved. The shift
is found by phase correlation (sub-pixel) of the frame's and the reference's
high-passed log luminance over the surface pixels: a gain (exposure, white
balance, a cloud) is a constant in log space and the high pass takes it
out; the sky (clouds move) is left out; a car or a person is a small part of
the correlation surface, whose peak is the static scene's.

References
----------
Kuglin, C. D., Hines, D. C. (1975). The phase correlation image alignment
method. Proc. IEEE Conf. on Cybernetics and Society.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .tolerances import tol

HIGHPASS_SIGMA_PX = 2.0        # the high pass removes light varying slower than this (working pixels) ...
SMOOTH_SIGMA_PX = 0.7          # ... and noise (and JPEG blocks) finer than this
WORKING_WIDTH = 320            # frames wider than this are registered at a power-of-two reduction
MAX_SHIFT_PX = 8               # the largest shake looked for, in working pixels


@dataclass
class Registration:
    """Where a frame's content lies relative to the reference view.

    Attributes
    ----------
    shift : (2,) float64
        ``(dx, dy)`` pixels: the frame's content is the reference's moved by this.
    response : float
        Phase correlation peak (0..1): low when the frame shares little with the reference.
    """

    shift: NDArray[np.float64]
    response: float


def structure(codes: NDArray, factor: int = 1) -> NDArray[np.float32]:
    """High-passed log luminance at the working resolution (1/``factor``), (h, w) float32."""
    import cv2

    luma = cv2.cvtColor(np.ascontiguousarray(codes, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    if factor > 1:
        luma = cv2.resize(luma, (luma.shape[1] // factor, luma.shape[0] // factor), interpolation=cv2.INTER_AREA)
    log = np.log(np.maximum(luma, np.float32(1.0 / 255.0)))
    out = cv2.GaussianBlur(log, (0, 0), SMOOTH_SIGMA_PX) - cv2.GaussianBlur(log, (0, 0), HIGHPASS_SIGMA_PX)
    # shadow edges move with the sun and have ten times the texture's contrast: compressed, so that
    # the static texture, not the moving shadows, sets the correlation peak
    # 3.75 mean absolute values: 3 median absolute values for a normal
    scale = np.float32(3.75 * float(np.mean(np.abs(out))) + tol.min_structure_scale)
    return np.tanh(out / scale)


def spectrum(image: NDArray[np.float32], window: NDArray[np.float32]) -> NDArray[np.float32]:
    """The windowed image's DFT (cv2's two-channel complex layout)."""
    import cv2

    return cv2.dft(image * window, flags=cv2.DFT_COMPLEX_OUTPUT)


def phase_shift(ref_spectrum: NDArray, image: NDArray[np.float32], window: NDArray[np.float32], *,
                max_shift: int = MAX_SHIFT_PX) -> tuple[NDArray[np.float64], float]:
    """Phase correlation of ``image`` against a reference (its :func:`spectrum`), shifts up to ``max_shift``.

    Returns
    -------
    shift : (2,) float64
        ``(dx, dy)``: the image's content is the reference's moved by this (sub-pixel: the centroid
        of the correlation peak's 3x3 neighbourhood).
    response : float
        The correlation peak (1 for an exact copy, ~0 for unrelated images).
    """
    import cv2

    cross = cv2.mulSpectrums(spectrum(image, window), ref_spectrum, 0, conjB=True)
    mag = cv2.magnitude(cross[..., 0], cross[..., 1]) + np.float32(tol.tiny)
    corr = cv2.idft(cross / mag[..., None], flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)
    m = max_shift
    h, w = corr.shape
    near = corr[np.ix_(np.arange(-m, m + 1) % h, np.arange(-m, m + 1) % w)]     # it wraps around
    r, c = np.unravel_index(int(np.argmax(near)), near.shape)
    rr = np.clip(np.arange(r - 1, r + 2), 0, 2 * m)
    cc = np.clip(np.arange(c - 1, c + 2), 0, 2 * m)
    patch = np.maximum(near[np.ix_(rr, cc)], 0.0)                 # its negative lobes clipped
    total = float(patch.sum()) + tol.tiny
    dy = r - m + float(patch.sum(axis=1) @ (rr - r)) / total
    dx = c - m + float(patch.sum(axis=0) @ (cc - c)) / total
    return np.array([dx, dy], dtype=np.float64), float(near[r, c])


class Stabilizer:
    """Registers frames to a reference frame and moves images between the two views.

    Parameters
    ----------
    reference : (H, W, 3) float
        Code values of the reference view (the first frame).
    surface : (H, W) bool, optional
        Pixels that see the static scene (the prepared camera surface); the rest is left out.
    """

    def __init__(self, reference: NDArray, surface: NDArray[np.bool_] | None = None):
        import cv2

        self.shape = reference.shape[:2]
        self.factor = 1
        while self.shape[1] // (2 * self.factor) >= WORKING_WIDTH:
            self.factor *= 2
        self.reference = structure(reference, self.factor)
        h, w = self.reference.shape
        self.window = cv2.createHanningWindow((w, h), cv2.CV_32F)
        if surface is not None:
            # the sky left out, with a soft edge so that the mask's own outline does not correlate
            soft = cv2.resize(surface.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
            self.window = (self.window * cv2.GaussianBlur(soft, (0, 0), 2.0)).astype(np.float32)
        self._ref_spectrum = spectrum(self.reference, self.window)

    def register(self, codes: NDArray) -> Registration:
        """The shift of ``codes``' content against the reference (sub-pixel)."""
        shift, response = phase_shift(self._ref_spectrum, structure(codes, self.factor), self.window)
        return Registration(self.factor * shift, response)

    def box(self, touched: NDArray | None, reg: Registration) -> tuple[slice, slice]:
        """The bounding box of the flat pixel indices ``touched`` (all of the image for None), grown by
        the shift and the bilinear footprint."""
        h, w = self.shape
        if touched is None or len(touched) == 0:
            return slice(0, h), slice(0, w)
        margin = int(np.ceil(np.abs(reg.shift).max())) + 2
        rows, cols = np.divmod(np.asarray(touched), w)
        return (slice(max(0, int(rows.min()) - margin), min(h, int(rows.max()) + 1 + margin)),
                slice(max(0, int(cols.min()) - margin), min(w, int(cols.max()) + 1 + margin)))

    def to_reference(self, codes: NDArray, reg: Registration) -> NDArray:
        """The frame moved into the reference view by whole pixels (the nearest).

        Enough for the estimator, whose samples lie on flat surfaces 3 px or more from any edge, where
        half a pixel changes nothing; :meth:`refine` moves the compositor's pixels by the exact shift.
        """
        h, w = self.shape
        dx, dy = (int(round(v)) for v in reg.shift)
        if not (dx or dy):
            return codes.copy()
        rows = np.clip(np.arange(h) + dy, 0, h - 1)
        cols = np.clip(np.arange(w) + dx, 0, w - 1)
        return codes[rows[:, None], cols[None, :]]

    def refine(self, aligned: NDArray, codes: NDArray, reg: Registration, box: tuple[slice, slice]) -> None:
        """``aligned`` (from :meth:`to_reference`) moved by the exact, sub-pixel shift inside ``box``, in place."""
        aligned[box] = _translate(_source(codes, box, reg.shift), -reg.shift, box)

    def to_frame(self, original: NDArray, composite: NDArray, aligned: NDArray, reg: Registration,
                 box: tuple[slice, slice] | None = None, touched: NDArray | None = None) -> NDArray:
        """The frame's own pixels, with what the compositor changed (in the reference view) moved
        back to where the scene is in this frame.

        Parameters
        ----------
        original : (H, W, 3) float
            The frame as read.
        composite, aligned : (H, W, 3) float
            The composite made in the reference view, and the aligned frame it was made from.
        box : (rows, cols) slices, optional
            Where the compositor may have changed pixels (:meth:`box` of its ``touched``).
        touched : (K,) int, optional
            Flat indices of the pixels the compositor changes (else found by comparing the box).
        """
        import cv2

        if composite is aligned:
            return original
        h, w = self.shape
        box = box or (slice(0, h), slice(0, w))
        rows, cols = box[0].start, box[1].start
        bh, bw = box[0].stop - rows, box[1].stop - cols
        if touched is None:
            changed = np.any(composite[box] != aligned[box], axis=-1).astype(np.float32)
        else:                       # the compositor's pixels are the ones it changes
            changed = np.zeros((bh, bw), np.float32)
            r, c = np.divmod(np.asarray(touched), w)
            changed[r - rows, c - cols] = 1.0
        if not changed.any():
            return original
        weight = _translate(cv2.dilate(changed, np.ones((3, 3), np.uint8)), reg.shift)
        moved = _translate(composite[box], reg.shift)
        out = original.copy()
        sub = original[box]
        out[box] = sub + (moved - sub) * weight[..., None]          # exactly the frame where the weight is 0
        return out


def _translate(image: NDArray, shift: NDArray, box: tuple[slice, slice] | None = None) -> NDArray:
    """``image``'s content moved by ``shift`` (bilinear, edges replicated); with ``box``, ``image`` is
    the :func:`_source` of that box and the result is the box."""
    import cv2

    if box is None:
        size, ox, oy = (image.shape[1], image.shape[0]), 0.0, 0.0
    else:
        size = (box[1].stop - box[1].start, box[0].stop - box[0].start)
        ox, oy = image.origin
        image = image.pixels
    m = np.array([[1.0, 0.0, shift[0] + ox], [0.0, 1.0, shift[1] + oy]], dtype=np.float64)
    out = cv2.warpAffine(np.ascontiguousarray(image), m, size, flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    return out.astype(image.dtype, copy=False)


@dataclass
class _Source:
    """A crop of an image around a box: its pixels, and its corner relative to the box's, (x, y) pixels."""

    pixels: NDArray
    origin: tuple[float, float]


def _source(image: NDArray, box: tuple[slice, slice], shift: NDArray) -> _Source:
    """The part of ``image`` that a box moved by ``-shift`` reads from, with its offset."""
    h, w = image.shape[:2]
    pad = int(np.ceil(np.abs(shift).max())) + 2
    r0, r1 = max(0, box[0].start - pad), min(h, box[0].stop + pad)
    c0, c1 = max(0, box[1].start - pad), min(w, box[1].stop + pad)
    return _Source(image[r0:r1, c0:c1], (float(c0 - box[1].start), float(r0 - box[0].start)))
