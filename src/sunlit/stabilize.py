"""Frame stabilisation (SPEC §12, ``[camera] stabilize``): each frame registered to the reference view.

A camera on a pole moves with the wind by a pixel or two; the prepared maps
(albedo, normals, shadows) are of one view, so a frame is first brought into
that view and the objects are drawn back where the scene moved. The motion
is a rigid one of the image (a shift and a roll about its centre: a small pan
or tilt of the camera is a shift, a turn about its axis a roll), found from
the shifts of five tiles (the quarters and the centre), each by phase
correlation (sub-pixel) of the frame's and the first frame's high-passed log
luminance over the surface pixels, fitted robustly (a tile that disagrees,
where a car passes, is left out). A gain (exposure, white balance, a cloud)
is a constant in log space and the high pass takes it out; the sky (clouds
move) is left out.

Frames are registered to the first frame, and the first frame to the model
(:meth:`Stabilizer.anchor_to_model`): a mount that settles over days or a
preset a little off is followed, frame by frame, as far as
:data:`MAX_SHIFT_PX`.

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
TILE_CORNERS = ((0, 0), (0, 1), (1, 0), (1, 1), (0.5, 0.5))   # tiles half the image a side: its quarters, its centre
MIN_TILE_RESPONSE = 0.05       # a tile whose correlation peak is under this shares nothing with the reference
TILE_OUTLIER_PX = 0.5          # a tile further than this (or 3 median residuals) from the fit is left out
MIN_ROLL_TILES = 4             # fewer agreeing tiles than this fix a shift only


@dataclass
class Registration:
    """Where a frame's content lies relative to the reference view.

    Attributes
    ----------
    shift : (2,) float64
        ``(dx, dy)`` pixels: the frame's content at the image's centre is the reference's moved by this.
    response : float
        Phase correlation peak (0..1, the tiles' median): low when the frame shares little with the
        reference.
    roll_deg : float
        The frame's content turned by this about the image's centre (positive: clockwise on screen,
        image y pointing down).
    matrix : (2, 3) float64
        The reference pixel ``(x, y)`` is at ``matrix @ (x, y, 1)`` in the frame (pixel centres at
        integers); the shift alone when None.
    """

    shift: NDArray[np.float64]
    response: float
    roll_deg: float = 0.0
    matrix: NDArray[np.float64] | None = None

    def affine(self) -> NDArray[np.float64]:
        """:attr:`matrix`, or the shift as one."""
        if self.matrix is not None:
            return self.matrix
        return np.array([[1.0, 0.0, self.shift[0]], [0.0, 1.0, self.shift[1]]])

    def reach(self, shape: tuple[int, int]) -> float:
        """The largest distance a pixel of an image of ``shape`` moves, pixels."""
        h, w = shape
        corners = np.array([[0.0, 0.0, 1.0], [w - 1.0, 0.0, 1.0], [0.0, h - 1.0, 1.0], [w - 1.0, h - 1.0, 1.0]])
        return float(np.max(np.linalg.norm(corners @ self.affine().T - corners[:, :2], axis=1)))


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
    mag = cv2.magnitude(*cv2.split(cross))
    mag += np.float32(tol.tiny)
    # OpenCV's own division of both channels: numpy's broadcast over the last axis takes 5x longer
    corr = cv2.idft(cv2.divide(cross, cv2.merge([mag, mag])), flags=cv2.DFT_REAL_OUTPUT | cv2.DFT_SCALE)
    m = max_shift
    near = corr.ravel()[_near_index(corr.shape, m)]              # it wraps around
    k = int(np.argmax(near))
    r, c = divmod(k, 2 * m + 1)
    if 0 < r < 2 * m and 0 < c < 2 * m:                         # the 3x3 neighbourhood inside: slices
        patch = np.maximum(near[r - 1:r + 2, c - 1:c + 2], 0.0)  # its negative lobes clipped
        total = float(patch.sum()) + tol.tiny
        dy = r - m + float(patch[2].sum() - patch[0].sum()) / total
        dx = c - m + float(patch[:, 2].sum() - patch[:, 0].sum()) / total
    else:
        rr = np.clip(np.arange(r - 1, r + 2), 0, 2 * m)
        cc = np.clip(np.arange(c - 1, c + 2), 0, 2 * m)
        patch = np.maximum(near[np.ix_(rr, cc)], 0.0)
        total = float(patch.sum()) + tol.tiny
        dy = r - m + float(patch.sum(axis=1) @ (rr - r)) / total
        dx = c - m + float(patch.sum(axis=0) @ (cc - c)) / total
    return np.array([dx, dy], dtype=np.float64), float(near[r, c])


_NEAR: dict[tuple[int, int, int], NDArray[np.int64]] = {}


def _near_index(shape: tuple[int, int], m: int) -> NDArray[np.int64]:
    """Flat indices of the correlation's shifts -m..m in both axes, (2m+1, 2m+1), wrapping round (kept
    per shape)."""
    key = (shape[0], shape[1], m)
    if key not in _NEAR:
        rows = np.arange(-m, m + 1) % shape[0]
        cols = np.arange(-m, m + 1) % shape[1]
        _NEAR[key] = rows[:, None] * shape[1] + cols[None, :]
    return _NEAR[key]


class Stabilizer:
    """Registers frames to a reference view and moves images between the two views.

    Parameters
    ----------
    reference : (H, W, 3) float
        Code values of the first frame, which the frames are registered to.
    surface : (H, W) bool, optional
        Pixels that see the static scene (the prepared camera surface); the rest is left out.

    The reference view is the first frame's until :meth:`anchor_to_model` makes it the model's:
    the first frame is as shaken as any other.
    """

    def __init__(self, reference: NDArray, surface: NDArray[np.bool_] | None = None):
        import cv2

        self.shape = reference.shape[:2]
        self.surface = surface
        self.anchor = np.eye(3)            # the first frame's motion against the reference view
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
        th, tw = h // 2, w // 2
        tile_window = cv2.createHanningWindow((tw, th), cv2.CV_32F)
        self.tiles = []
        for fr, fc in TILE_CORNERS:
            r, c = int(round(fr * (h - th))), int(round(fc * (w - tw)))
            part = (slice(r, r + th), slice(c, c + tw))
            weight = self.window[part] if surface is not None else np.ones((th, tw), np.float32)
            window = (tile_window * weight / max(float(weight.max()), tol.tiny)).astype(np.float32)
            centre = (c + (tw - 1) / 2.0, r + (th - 1) / 2.0)
            self.tiles.append((part, window, spectrum(self.reference[part], window), centre))

    def register(self, codes: NDArray) -> Registration:
        """The rigid motion of ``codes``' content against the reference (sub-pixel).

        Two passes: the tiles' motion, then the tiles again on the frame moved back by it (bicubic: a
        bilinear move shifts the phase of fine texture by up to a tenth of a pixel), for what is left
        (a correlation peak's centroid is biased towards its whole pixel; near zero it is not). On
        the shaken plaza the corners' error falls from 0.43 px to 0.15 px at most."""
        import cv2

        image = structure(codes, self.factor)
        h, w = self.reference.shape
        first, _ = self._tile_motion(image)
        back = cv2.warpAffine(image, first[:2], (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
        rest, response = self._tile_motion(back)
        shift, roll = _shift_roll(first @ rest, np.array([(w - 1) / 2.0, (h - 1) / 2.0]))
        return self._full(shift, roll, response)

    def _tile_motion(self, image: NDArray[np.float32]) -> tuple[NDArray[np.float64], float]:
        """The rigid motion (3x3, working pixels) of a structure image against the reference, by its
        tiles (:func:`_rigid_fit`), and the tiles' median response."""
        found = [(phase_shift(spec, image[part], window), centre) for part, window, spec, centre in self.tiles]
        shifts = np.array([f[0][0] for f in found])
        responses = np.array([f[0][1] for f in found])
        h, w = self.reference.shape
        centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        shift, roll = _rigid_fit(shifts, responses, np.array([f[1] for f in found]) - centre)
        return _rigid(shift, roll, centre), float(np.median(responses))

    def _full(self, shift: NDArray, roll: float, response: float) -> Registration:
        """A working-size motion against the first frame (shift at the centre, roll in radians) at the
        frame's size, against the reference view."""
        h, w = self.shape
        centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        return self._registration(_rigid(self.factor * np.asarray(shift, np.float64), roll, centre) @ self.anchor,
                                  response)

    def _registration(self, matrix: NDArray, response: float) -> Registration:
        """The :class:`Registration` of a 3x3 rigid motion at the frame's size."""
        h, w = self.shape
        shift, roll = _shift_roll(matrix, np.array([(w - 1) / 2.0, (h - 1) / 2.0]))
        return Registration(shift, response, float(np.degrees(roll)), matrix[:2].copy())

    def anchor_to_model(self, frames: list[tuple[NDArray, NDArray]]) -> Registration:
        """Make the reference view the model's: ``frames`` are (code values, the model's picture of them)
        pairs spread over the sequence, the picture in the model's view (the prepared albedo lit by the
        frame's sun). Each frame registered to its picture and to the first frame gives the first
        frame's motion against the model; their median is the anchor. Returns the first frame's
        registration against the model.

        The pictures' light is rough (the capture's Pd/Pa), their texture is the panorama's: a gain
        and a blur, which the registration does not see. One pair leaves 0.06-0.37 px at the corners
        on the shaken fixtures; eight, 0.09-0.17 px."""
        self.anchor = np.eye(3)
        h, w = self.shape
        centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        found, responses = [], []
        for codes, picture in frames:
            against_model = Stabilizer(picture, surface=self.surface).register(codes)
            to_first = np.vstack([self.register(codes).affine(), [0.0, 0.0, 1.0]])
            shift, roll = _shift_roll(np.linalg.inv(to_first) @ np.vstack([against_model.affine(), [0.0, 0.0, 1.0]]),
                                      centre)
            found.append([*shift, roll])
            responses.append(against_model.response)
        shift_x, shift_y, roll = np.median(np.asarray(found), axis=0)
        self.anchor = _rigid(np.array([shift_x, shift_y]), float(roll), centre)
        return self._registration(self.anchor, float(np.median(responses)))

    def box(self, touched: NDArray | None, reg: Registration) -> tuple[slice, slice]:
        """The bounding box of the flat pixel indices ``touched`` (all of the image for None), grown by
        the shift and the bilinear footprint."""
        h, w = self.shape
        if touched is None or len(touched) == 0:
            return slice(0, h), slice(0, w)
        margin = int(np.ceil(reg.reach(self.shape))) + 2
        rows, cols = np.divmod(np.asarray(touched), w)
        return (slice(max(0, int(rows.min()) - margin), min(h, int(rows.max()) + 1 + margin)),
                slice(max(0, int(cols.min()) - margin), min(w, int(cols.max()) + 1 + margin)))

    def to_reference(self, codes: NDArray, reg: Registration) -> NDArray:
        """The frame moved into the reference view, each pixel from the nearest one.

        Enough for the estimator, whose samples lie on flat surfaces 3 px or more from any edge, where
        half a pixel changes nothing; the compositor's layers move by the exact motion
        (:meth:`from_reference`). A roll that moves no pixel by a quarter pixel more than the shift does is a shift (whole pixels).
        """
        import cv2

        h, w = self.shape
        if abs(np.radians(reg.roll_deg)) * 0.5 * np.hypot(h, w) > 0.25:
            return cv2.warpAffine(np.ascontiguousarray(codes), reg.affine(), (w, h),
                                  flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        dx, dy = (int(round(v)) for v in reg.shift)
        if not (dx or dy):
            return codes.copy()
        rows = np.clip(np.arange(h) + dy, 0, h - 1)
        cols = np.clip(np.arange(w) + dx, 0, w - 1)
        return codes[rows[:, None], cols[None, :]]

    def from_reference(self, image: NDArray, reg: Registration, box: tuple[slice, slice]) -> NDArray:
        """``image``, the reference view's ``box`` (bh, bw, C), moved to where the scene is in the frame
        (bilinear, edges replicated): the compositor's layers, blended under the frame's own pixels."""
        return _warp(image, _inverse(reg.affine()), box)


def _rigid_fit(shifts: NDArray, responses: NDArray, centres: NDArray) -> tuple[NDArray[np.float64], float]:
    """The shift at the centre and the roll (radians) of tile shifts ``(dx, dy)`` found at tile
    ``centres`` (relative to the image's centre): ``d = t + roll * (-y, x)``.

    Least median of squares over the motions that pairs of tiles give (a car can make a third of
    the tiles agree on its own motion: a least-squares start would follow it), then least squares,
    weighted by the tiles' responses, over the tiles within :data:`TILE_OUTLIER_PX` of it (or 3
    median residuals). Fewer than :data:`MIN_ROLL_TILES` such tiles: their weighted mean shift,
    no roll."""
    usable = responses > MIN_TILE_RESPONSE
    if not usable.any():
        usable = responses >= responses.max()
    a = np.zeros((len(shifts), 2, 3))
    a[:, 0, 0] = a[:, 1, 1] = 1.0
    a[:, 0, 2] = -centres[:, 1]
    a[:, 1, 2] = centres[:, 0]

    idx = np.flatnonzero(usable)
    if len(idx) < 2:
        return shifts[idx[0]].astype(np.float64), 0.0
    i, j = np.triu_indices(len(idx), 1)
    i, j = idx[i], idx[j]
    perp = np.column_stack([-centres[:, 1], centres[:, 0]])          # d = t + roll * perp
    dp = perp[j] - perp[i]
    roll = np.einsum("ij,ij->i", shifts[j] - shifts[i], dp) / np.maximum(np.einsum("ij,ij->i", dp, dp), tol.tiny)
    t = 0.5 * (shifts[i] + shifts[j] - roll[:, None] * (perp[i] + perp[j]))
    off = np.linalg.norm(t[:, None, :] + roll[:, None, None] * perp[None] - shifts[None], axis=-1)   # (P, T)
    medians = np.median(off[:, usable], axis=1)
    k = int(np.argmin(medians))
    best, best_median = np.array([t[k, 0], t[k, 1], roll[k]]), float(medians[k])
    keep = usable & (np.linalg.norm(a @ best - shifts, axis=1) < max(TILE_OUTLIER_PX, 3.0 * best_median))
    if keep.sum() < MIN_ROLL_TILES:
        wgt = responses * keep
        return (wgt @ shifts) / max(float(wgt.sum()), tol.tiny), 0.0
    wgt = np.sqrt(responses[keep])[:, None, None]
    x = np.linalg.lstsq((a[keep] * wgt).reshape(-1, 3), (shifts[keep, :, None] * wgt).ravel(), rcond=None)[0]
    return x[:2], float(x[2])


def _rigid(shift: NDArray, roll: float, centre: NDArray) -> NDArray[np.float64]:
    """The 3x3 matrix of a motion by ``shift`` at ``centre`` and a turn by ``roll`` (radians) about it."""
    c, s = np.cos(roll), np.sin(roll)
    rot = np.array([[c, -s], [s, c]])
    out = np.eye(3)
    out[:2, :2], out[:2, 2] = rot, centre + np.asarray(shift, np.float64) - rot @ centre
    return out


def _shift_roll(matrix: NDArray, centre: NDArray) -> tuple[NDArray[np.float64], float]:
    """A rigid motion's (2x3 or 3x3) shift at ``centre`` and roll (radians) about it: :func:`_rigid`'s inverse."""
    return matrix[:2, :2] @ centre + matrix[:2, 2] - centre, float(np.arctan2(matrix[1, 0], matrix[0, 0]))


def _inverse(matrix: NDArray) -> NDArray[np.float64]:
    """The inverse of a 2x3 affine map."""
    lin = np.linalg.inv(matrix[:, :2])
    return np.column_stack([lin, -lin @ matrix[:, 2]])


def _warp(image: NDArray, matrix: NDArray, box: tuple[slice, slice]) -> NDArray:
    """``box`` of the image whose pixel ``p`` is at ``matrix @ (p, 1)`` of the image that ``image`` is the
    ``box`` part of (bilinear, edges replicated)."""
    import cv2

    size = (box[1].stop - box[1].start, box[0].stop - box[0].start)
    corner = np.array([box[1].start, box[0].start], np.float64)
    lin, t = matrix[:, :2], matrix[:, 2]
    local = np.column_stack([lin, lin @ corner + t - corner])       # dst(i) = image(matrix (i + corner) - corner)
    out = cv2.warpAffine(np.ascontiguousarray(image), local, size,
                         flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return out.astype(image.dtype, copy=False)
