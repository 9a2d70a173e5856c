"""``sunlit hdr``: a linear HDR panorama from bracketed 8-bit shots (SPEC §13).

A phone or a camera on a hand takes the panorama several times at different
exposures; each shot is 8-bit, through a response that is not sRGB and not
known. This module:

1. reads the shots and their exposure times (EXIF ``ExposureTime``, or
   given), and checks they can be merged (8-bit, one size, two exposures);
2. **recovers the response** ``g(z) = ln f^-1(z)``, one curve for the
   three channels (a camera's tone curve comes after its white balance),
   from brightness transfer functions: histogram matching says which code
   of a brighter shot a code of a darker one becomes, with no pixel needing
   to line up (Grossberg and Nayar), and ``g`` is the least-squares curve
   that turns every such transfer into the known exposure ratio, smoothed
   over ``ln z`` (:func:`fit_response` says why there);
3. **aligns** hand-held shots, each to its neighbour toward the middle
   shot: phase correlation, then ECC for the sub-pixel part, of their log
   radiance clamped to the range both see (the brighter shot's clipping is
   then no edge); a panorama wraps across its seam;
4. **merges** in log radiance, each shot weighted by ``1 / g'(z)^2`` (the
   inverse variance of ``ln E`` for a fixed code-value noise), tapered to 0
   at the ends of the code range, in the frame of the middle shot;
5. **flags** the pixels clipped in every shot (the sun): they get one value,
   the largest in the image, so ``prepare`` (which takes ``>= 0.99`` of the
   peak as clipped) treats them as clipped, and they are written as a mask.

References
----------
Debevec, P., Malik, J. (1997). Recovering high dynamic range radiance maps
from photographs. SIGGRAPH (the hat weight, the log-domain least squares).
Grossberg, M., Nayar, S. (2003). Determining the camera response from
images: what is knowable? PAMI 25(11) (transfers by histogram matching; the
ambiguity of equal exposure steps).
Evangelidis, G., Psarakis, E. (2008). Parametric image alignment using
enhanced correlation coefficient maximization. PAMI 30(10).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageOps

from .io.exif import exif_exposure
from .io.images import LDR_SUFFIXES, write_exr, write_png
from .validate import InputError

LEVELS = 256
Z_LO, Z_HI = 2, 253          # codes at or beyond these are taken as black or clipped in that shot
TAPER = 10                   # the merge weight ramps from 0 to 1 over this many codes inside Z_LO..Z_HI
MIN_RATIO = 1.05             # two exposures closer than this ratio are the same exposure
GROW_PX = 1                  # a clipped area takes in its near-white rim this far (JPEG ringing; 1 px: 99.6 %
                             # of a clipped sun disc flagged, 0 px: 79 %, measured with tools/render_brackets.py)
MIN_LEVEL_COUNT = 20         # a code level held by fewer pixels gives no response equation
MIN_SHARED = 256             # two shots are registered only when this many pixels of each are in their
MIN_SHARED_FRACTION = 0.002  # common range, and this share of the image ...
MIN_PEAK = 0.05              # ... and their phase correlation has a peak at least this strong
MAX_SHIFT = 0.05             # ... at most this fraction of the width away (a hand's shake, not a new view)
SMOOTHNESS = 2.0             # weight of d2g/d(ln z)2 against the data, per sqrt(equation per code value)
                             # (measured on brackets of three responses and a noisier set: 1 and 3 give errors
                             # within 0.1 point of each other, 0.1 doubles them)


@dataclass
class Brackets:
    """The shots of one bracket sequence, darkest first.

    Attributes
    ----------
    codes : (K, H, W, 3) uint8
        RGB code values.
    exposures : (K,) float64
        Exposure times, seconds (only their ratios matter).
    files : list of Path
    """

    codes: NDArray[np.uint8]
    exposures: NDArray[np.float64]
    files: list[Path]

    @property
    def panorama(self) -> bool:
        """A 2:1 equirectangular image wraps across its seam."""
        return self.codes.shape[2] == 2 * self.codes.shape[1]


@dataclass
class Merged:
    """The merged HDR image and what the merge learnt.

    Attributes
    ----------
    radiance : (H, W, 3) float32
        Linear, up to one scale (``g(128) = 0`` at an exposure of 1 s).
    clipped : (H, W) bool
        Clipped in every shot in some channel (set to the image's peak).
    dark : (H, W) bool
        Black in every shot in some channel (taken from the longest shot).
    response : (256,) float64
        ``g(z) = ln f^-1(z)``, the log inverse response.
    shifts : (K, 2) float64
        Each shot's shift (dx, dy) onto the reference, pixels.
    """

    radiance: NDArray[np.float32]
    clipped: NDArray[np.bool_]
    dark: NDArray[np.bool_]
    response: NDArray[np.float64]
    shifts: NDArray[np.float64]
    stats: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------- reading


def _read_codes(path: Path) -> NDArray[np.uint8]:
    """An 8-bit shot as RGB codes, turned upright by its EXIF orientation (as every viewer shows it)."""
    if not path.is_file():
        raise InputError(path, None, "no such image")
    if path.suffix.lower() not in LDR_SUFFIXES:
        raise InputError(path, None, f"expected an 8-bit image ({', '.join(LDR_SUFFIXES)}), got {path.suffix!r}")
    with open(path, "rb") as f:
        head = f.read(25)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) == 25 and head[24] == 16:   # IHDR bit depth
        raise InputError(path, None, "is a 16-bit PNG: brackets are the camera's 8-bit shots (a 16-bit "
                         "linear image is HDR already: merge those with another tool)")
    try:
        with Image.open(path) as im:
            im.load()                            # a truncated file raises here, not later
            mode = im.mode
            if mode not in ("RGB", "RGBA", "L", "LA", "P"):
                raise InputError(path, None, f"expected 8-bit codes, got Pillow mode {mode!r} "
                                 "(brackets are the camera's 8-bit shots)")
            img = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    except InputError:
        raise
    except Exception as exc:                     # Pillow: OSError, SyntaxError, DecompressionBombError, ...
        raise InputError(path, None, f"cannot decode the image (truncated or not an image? {exc})") from None
    return np.ascontiguousarray(img, dtype=np.uint8)


def read_brackets(paths: list[Path], exposures: list[float] | None = None) -> Brackets:
    """Read bracketed shots and their exposure times.

    Raises
    ------
    InputError
        Fewer than two shots, a shot of another size, an exposure missing
        (no EXIF ``ExposureTime`` and none given) or not positive, or all
        shots at one exposure.
    """
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise InputError(paths[0] if paths else None, None, "hdr needs two or more bracketed shots")
    if exposures is not None and len(exposures) != len(paths):
        raise InputError(None, "--exposures", f"{len(exposures)} exposure times for {len(paths)} images")
    codes = []
    for p in paths:
        img = _read_codes(p)
        if codes and img.shape != codes[0].shape:
            raise InputError(p, None, f"is {img.shape[1]}x{img.shape[0]}, {paths[0].name} is "
                             f"{codes[0].shape[1]}x{codes[0].shape[0]}: brackets must be the same size")
        codes.append(img)
    times = []
    for i, p in enumerate(paths):
        t = exposures[i] if exposures is not None else exif_exposure(p)
        if t is None:
            raise InputError(p, "ExposureTime", "no EXIF exposure time: give them with --exposures T1,T2,...")
        if not t > 0:
            raise InputError(None if exposures is not None else p, "--exposures" if exposures is not None
                             else "ExposureTime", f"exposure time {t} of {p.name} is not positive")
        times.append(float(t))
    t = np.array(times)
    if t.max() / t.min() < MIN_RATIO:
        raise InputError(paths[0], "ExposureTime" if exposures is None else "--exposures",
                         f"every shot has the same exposure ({t[0]:g} s): brackets need two exposures or more")
    order = np.argsort(t, kind="stable")
    return Brackets(np.stack([codes[i] for i in order]), t[order], [paths[i] for i in order])


# ---------------------------------------------------------------- alignment


def shift_image(img: NDArray, dx: float, dy: float, panorama: bool,
                interpolation: int = cv2.INTER_LINEAR) -> tuple[NDArray, NDArray[np.bool_]]:
    """``img`` moved by (dx, dy), and where it is defined (rows moved in from outside are not)."""
    h, w = img.shape[:2]
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    border = cv2.BORDER_WRAP if panorama else cv2.BORDER_REPLICATE
    moved = cv2.warpAffine(img, m, (w, h), flags=interpolation, borderMode=border)
    valid = cv2.warpAffine(np.ones((h, w), np.uint8), m, (w, h), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0) > 0
    if panorama:                                   # across the seam is defined; above the top row is not
        rows = np.arange(h)[:, None] - dy
        valid = np.broadcast_to((rows >= 0) & (rows <= h - 1), (h, w)).copy()
    else:
        valid &= cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return moved, valid


# ---------------------------------------------------------------- response


def hat(z: NDArray | float) -> NDArray[np.float64]:
    """Debevec's hat weight over (continuous) codes, 0 outside ``Z_LO..Z_HI``."""
    z = np.asarray(z, np.float64)
    w = np.minimum(z - Z_LO, Z_HI - z) + 1.0
    return np.clip(w, 0.0, None) * ((z > Z_LO) & (z < Z_HI))


def transfer_pairs(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> tuple[NDArray, NDArray, NDArray]:
    """The brightness transfer function from shot ``a`` to shot ``b`` of one channel, by histogram matching.

    Level ``z`` of ``a`` holds the pixels between two ranks; the same ranks in ``b`` (the scene is the same,
    only brighter) fall at a continuous code ``tau(z)``, each level taken as spread evenly over its width.
    No pixel needs to line up with its partner, so the shots need not be aligned.

    Returns the levels ``z`` (with at least ``MIN_LEVEL_COUNT`` pixels, both ends inside the usable codes),
    ``tau(z)`` and the pixel counts.
    """
    ha = np.bincount(a.ravel(), minlength=LEVELS).astype(np.float64)
    hb = np.bincount(b.ravel(), minlength=LEVELS).astype(np.float64)
    n = ha.sum()
    rank = (np.cumsum(ha) - ha / 2.0) / n                       # the middle rank of each level of a
    cb = np.cumsum(hb) / n
    j = np.minimum(np.searchsorted(cb, rank), LEVELS - 1)
    below = np.where(j > 0, cb[j - 1], 0.0)
    tau = j - 0.5 + (rank - below) / np.maximum(cb[j] - below, 1e-12)
    z = np.arange(LEVELS)
    keep = (ha >= MIN_LEVEL_COUNT) & (z > Z_LO) & (z < Z_HI) & (tau > Z_LO + 1) & (tau < Z_HI - 1)
    return z[keep], tau[keep], ha[keep]


def fit_response(codes: NDArray[np.uint8], log_t: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
    """``g(z) = ln f^-1(z)`` (256,) from shots ``codes`` (K, H, W, 3) at exposures ``exp(log_t)``.

    Each pair of shots one and two steps apart gives, per channel, ``g(tau(z)) - g(z) = ln(t_b / t_a)``
    (:func:`transfer_pairs`; ``g`` between levels linear), weighted by the square root of the level's
    pixel count and the hat of both ends. With brackets at equal steps these equations leave ``g`` free
    up to any function periodic in ``ln E`` with the step's period; the smoothness term resolves it,
    and is taken over ``u = ln z``, not ``z``: camera responses are close to straight lines in
    ``(ln z, ln E)`` (gamma, sRGB, film-like curves), so a strong term there bends none of them, while
    over ``z`` it flattens the toe. ``g(128) = 0``. Returns the curve (made monotonic) and the number of
    equations.
    """
    rows: list[NDArray] = []
    rhs: list[NDArray] = []
    k = len(codes)
    for i in range(k - 1):
        for j in range(i + 1, min(k, i + 3)):
            for c in range(3):
                z, tau, count = transfer_pairs(codes[i][..., c], codes[j][..., c])
                w = np.sqrt(count) * np.minimum(hat(z), hat(tau)) / (LEVELS / 2)
                t0 = np.floor(tau).astype(int)
                f = tau - t0
                row = np.zeros((len(z), LEVELS))
                np.add.at(row, (np.arange(len(z)), t0), w * (1 - f))
                np.add.at(row, (np.arange(len(z)), t0 + 1), w * f)
                np.add.at(row, (np.arange(len(z)), z), -w)
                rows.append(row)
                rhs.append(w * (log_t[j] - log_t[i]))
    data = np.concatenate(rows) if rows else np.zeros((0, LEVELS))
    if len(data) < 10:
        return np.zeros(LEVELS), len(data)
    a = np.concatenate([data, _smoothness(SMOOTHNESS * np.sqrt(len(data) / LEVELS)), np.eye(1, LEVELS, LEVELS // 2)])
    b = np.concatenate(rhs + [np.zeros(LEVELS - 2), [0.0]])
    g = np.linalg.lstsq(a, b, rcond=None)[0]
    return _monotonic(g), len(data)


def _smoothness(lam: float) -> NDArray[np.float64]:
    """Rows of ``lam * d2g/du2`` at the inner levels, ``u = ln((z + 0.5) / 256)``, each weighted by the
    square root of its share of ``u`` (so the rows sum to the integral of ``g''(u)^2``)."""
    u = np.log((np.arange(LEVELS) + 0.5) / LEVELS)
    z = np.arange(1, LEVELS - 1)
    h1, h2 = u[z] - u[z - 1], u[z + 1] - u[z]
    scale = lam * np.sqrt((h1 + h2) / 2.0) * 2.0 / (h1 + h2)
    rows = np.zeros((len(z), LEVELS))
    rows[np.arange(len(z)), z - 1] = scale / h1
    rows[np.arange(len(z)), z] = -scale * (1.0 / h1 + 1.0 / h2)
    rows[np.arange(len(z)), z + 1] = scale / h2
    return rows


def _monotonic(g: NDArray[np.float64]) -> NDArray[np.float64]:
    """``g`` strictly increasing: the ends (where the codes are black or clipped) extended at the slope
    next to them, any dip inside lifted to the running maximum."""
    g = g.copy()
    inner = slice(Z_LO + 1, Z_HI)
    gi = np.maximum.accumulate(g[inner])
    g[inner] = gi + np.arange(len(gi)) * 1e-9
    lo_slope = max(g[Z_LO + 2] - g[Z_LO + 1], 1e-6)
    hi_slope = max(g[Z_HI - 1] - g[Z_HI - 2], 1e-6)
    g[: Z_LO + 1] = g[Z_LO + 1] - lo_slope * np.arange(Z_LO + 1, 0, -1)
    g[Z_HI:] = g[Z_HI - 1] + hi_slope * np.arange(1, LEVELS - Z_HI + 1)
    return g - g[LEVELS // 2]


def merge_weight(z: NDArray, g: NDArray[np.float64]) -> NDArray[np.float64]:
    """A shot's weight in the log-radiance merge: ``1 / g'(z)^2``, tapered to 0 at ``Z_LO`` and ``Z_HI``."""
    slope = np.gradient(g)
    inv_var = 1.0 / np.maximum(slope, 1e-6) ** 2
    z = np.asarray(z)
    zf = z.astype(np.float32)                # not uint8: Z_HI - z would wrap around
    taper = np.clip((zf - Z_LO) / TAPER, 0.0, 1.0) * np.clip((Z_HI - zf) / TAPER, 0.0, 1.0)
    return inv_var[z] * taper


# ---------------------------------------------------------------- sub-pixel alignment and merge


def _log_radiance(codes: NDArray[np.uint8], g: NDArray[np.float64], log_t: float) -> NDArray[np.float32]:
    return (g[codes] - log_t).astype(np.float32)


def _common_log(codes: NDArray[np.uint8], g: NDArray[np.float64], log_t: float, lo: float,
                hi: float) -> tuple[NDArray[np.float32], int]:
    """A shot's grey log radiance clamped to ``[lo, hi]``, and how many pixels are strictly inside: two shots
    clamped to the log radiance range both see unclipped and unblackened are the same function of the
    scene, so they can be registered."""
    e = _log_radiance(codes, g, log_t).mean(axis=-1)
    return np.clip(e, lo, hi).astype(np.float32), int(((e > lo) & (e < hi)).sum())


def pair_shift(a: NDArray[np.uint8], b: NDArray[np.uint8], g: NDArray[np.float64], log_ta: float, log_tb: float,
               panorama: bool) -> NDArray[np.float64] | None:
    """The shift (dx, dy) that moves shot ``b`` onto shot ``a``: phase correlation of their log radiance in
    the range both see, then ECC (translation) from there for the sub-pixel part. None when the two share
    too little (one of them nearly all clipped or black) or the correlation finds no clear peak."""
    lo = max(g[Z_LO + TAPER] - log_ta, g[Z_LO + TAPER] - log_tb)
    hi = min(g[Z_HI - TAPER] - log_ta, g[Z_HI - TAPER] - log_tb)
    if not hi > lo:
        return None
    (ia, na), (ib, nb) = _common_log(a, g, log_ta, lo, hi), _common_log(b, g, log_tb, lo, hi)
    if min(na, nb) < max(MIN_SHARED, MIN_SHARED_FRACTION * ia.size):
        return None
    window = None if panorama else cv2.createHanningWindow(ia.shape[::-1], cv2.CV_32F)
    (dx, dy), peak = cv2.phaseCorrelate(ia, ib, window)
    if peak < MIN_PEAK or np.hypot(dx, dy) > MAX_SHIFT * a.shape[1]:
        return None
    warp = np.float32([[1, 0, dx], [0, 1, dy]])
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-5)
    try:
        _, warp = cv2.findTransformECC(ia, ib, warp, cv2.MOTION_TRANSLATION, criteria, None, 5)
    except cv2.error:                            # ECC did not converge: the phase correlation stands
        pass
    if np.hypot(warp[0, 2] - dx, warp[1, 2] - dy) > 1.5:   # ECC refines the phase correlation, never replaces it
        warp[:, 2] = (dx, dy)
    return -warp[:, 2].astype(np.float64)


def align_shots(brackets: Brackets, g: NDArray[np.float64], reference: int) -> tuple[NDArray[np.float64], list[int]]:
    """Each shot's shift onto the reference: each registered to its neighbour toward the reference and the
    shifts chained (shots four stops apart share too few pixels to be registered directly). A shot that
    cannot be registered keeps its neighbour's shift; their indices are returned too."""
    log_t = np.log(brackets.exposures)
    shifts = np.zeros((len(brackets.codes), 2))
    unregistered = []
    for k in list(range(reference - 1, -1, -1)) + list(range(reference + 1, len(shifts))):
        toward = k + 1 if k < reference else k - 1
        step = pair_shift(brackets.codes[toward], brackets.codes[k], g, log_t[toward], log_t[k], brackets.panorama)
        if step is None:
            unregistered.append(k)
        shifts[k] = shifts[toward] + (0.0 if step is None else step)
    return shifts, sorted(unregistered)


def _merge(brackets: Brackets, g: NDArray[np.float64], shifts: NDArray[np.float64]
           ) -> tuple[NDArray[np.float32], NDArray[np.bool_], NDArray[np.bool_], list[float | None]]:
    """The log-radiance merge of the shifted shots; where every shot clipped, or was black, in some channel;
    and each shot's median absolute deviation from the merge (log units, on a sample of pixels; None for
    a shot with no usable pixel there).

    Shots are moved by bilinear interpolation, and a pixel next to a clipped or black code takes no weight
    from that shot. Where that leaves no shot (at the edge of a clipped area), the shots moved by whole
    pixels decide; where none of those is usable either, the pixel is clipped when the shortest shot is
    near white there, black when the longest is near black (taken from the longest shot).
    """
    log_t = np.log(brackets.exposures)
    shape = brackets.codes.shape[1:]
    num, den = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    num_nn, den_nn = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    probe = np.random.default_rng(0).integers(0, num.size, min(num.size, 30000))
    probes, nearest = [], []
    for k, img in enumerate(brackets.codes):
        dx, dy = shifts[k]
        w = merge_weight(img, g).astype(np.float32)
        e, valid = shift_image(_log_radiance(img, g, log_t[k]), dx, dy, brackets.panorama)
        bad, _ = shift_image((w <= 0).astype(np.float32), dx, dy, brackets.panorama)
        w, _ = shift_image(w, dx, dy, brackets.panorama)
        w = np.where((bad > 1e-3) | ~valid[..., None], 0.0, w).astype(np.float32)
        num += w * e
        den += w
        nn, valid = shift_image(img, round(dx), round(dy), brackets.panorama, cv2.INTER_NEAREST)
        w_nn = np.where(valid[..., None], merge_weight(nn, g), 0.0).astype(np.float32)
        num_nn += w_nn * _log_radiance(nn, g, log_t[k])
        den_nn += w_nn
        nearest.append(nn)
        probes.append((e.reshape(-1)[probe], w.reshape(-1)[probe]))
    log_e = np.where(den > 0, num / np.maximum(den, 1e-30), num_nn / np.maximum(den_nn, 1e-30))
    none = (den <= 0) & (den_nn <= 0)
    clipped_c = none & (nearest[0] >= Z_HI - TAPER)
    dark_c = none & ~clipped_c & (nearest[-1] <= Z_LO + TAPER)
    log_e = np.where(dark_c, g[nearest[-1]] - log_t[-1], log_e)
    rest = none & ~clipped_c & ~dark_c                  # a row no shot covers: the reference's value
    ref = len(nearest) // 2
    log_e = np.where(rest, g[nearest[ref]] - log_t[ref], log_e)
    radiance = np.exp(log_e).astype(np.float32)
    clipped = _grow(clipped_c.any(axis=-1), (nearest[0] >= Z_HI - TAPER).any(axis=-1))
    if clipped.any():
        floor = float(np.exp(g[LEVELS - 1] - log_t[0]))      # at least what the shortest shot clips at
        peak = max(floor, float(radiance[~clipped].max()) if (~clipped).any() else floor)
        radiance[clipped] = peak
    merged = log_e.reshape(-1)[probe]
    spread = [float(np.median(np.abs(e - merged)[w > 0])) if (w > 0).any() else None for e, w in probes]
    return radiance, clipped, dark_c.any(axis=-1) & ~clipped, spread


def _grow(seed: NDArray[np.bool_], near_white: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``seed`` grown by up to ``GROW_PX`` pixels into ``near_white``: around a clipped area a JPEG's ringing
    leaves codes just under white that are as clipped as the area (so their radiance is only a floor)."""
    grown = seed.copy()
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(GROW_PX):
        grown = (cv2.dilate(grown.astype(np.uint8), kernel) > 0) & (near_white | grown)
    return grown


def merge_brackets(brackets: Brackets, *, align: bool = True) -> Merged:
    """Recover the response, align the shots by their radiance, merge, flag (the module's steps 2-5)."""
    k = len(brackets.codes)
    reference = k // 2
    log_t = np.log(brackets.exposures)
    g, equations = fit_response(brackets.codes, log_t)
    if equations < 10:
        raise InputError(brackets.files[0], None, "the shots share too few unclipped, unblackened levels to learn "
                         "the camera's response from: are they brackets of one view, a stop or two apart?")
    shifts, unregistered = align_shots(brackets, g, reference) if align else (np.zeros((k, 2)), [])
    radiance, clipped, dark, spread = _merge(brackets, g, shifts)
    stats = {"response_equations": equations, "unregistered": [brackets.files[i].name for i in unregistered],
             "shot_median_log_deviation": [None if s is None else round(s, 5) for s in spread]}
    return Merged(radiance, clipped, dark, g, shifts, stats)


# ---------------------------------------------------------------- the command


def parse_exposures(text: str) -> list[float]:
    """``--exposures``: times in seconds, comma-separated, each a number or a fraction (``1/250``)."""
    from fractions import Fraction

    out = []
    for part in text.split(","):
        try:
            out.append(float(Fraction(part.strip())))
        except (ValueError, ZeroDivisionError):
            raise InputError(None, "--exposures", f"expected seconds like 0.004 or 1/250, got {part.strip()!r}") from None
    return out


def mask_path(out: Path) -> Path:
    """Where the mask of the pixels clipped in every shot is written: ``OUT_clipped.png`` beside ``OUT.exr``."""
    return out.with_name(out.stem + "_clipped.png")


def make_hdr(out: Path, images: list[Path], exposures: list[float] | None = None, *, align: bool = True
             ) -> dict[str, Any]:
    """Merge the bracketed ``images`` into the linear EXR ``out`` (and its clipped mask); the report.

    The panorama is in the frame of the middle shot (by exposure). A mask left by an earlier run over the
    same ``out`` is removed when nothing is clipped now.
    """
    out = Path(out)
    if out.suffix.lower() != ".exr":
        raise InputError(out, None, "the output must be an OpenEXR file (OUT.exr)")
    if out.is_dir():
        raise InputError(out, None, "is a folder: give the EXR file to write")
    brackets = read_brackets(images, exposures)
    merged = merge_brackets(brackets, align=align)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_exr(out, merged.radiance)
    mask = mask_path(out)
    if merged.clipped.any():
        write_png(mask, merged.clipped.astype(np.uint8) * 255)
    elif mask.exists():
        mask.unlink()
    h, w = merged.radiance.shape[:2]
    deviation = merged.stats["shot_median_log_deviation"]
    return {
        "out": str(out), "width": w, "height": h, "reference": brackets.files[len(brackets.files) // 2].name,
        "shots": [{"file": str(f), "exposure_s": float(t), "shift_px": [round(float(d), 3) for d in sh],
                   "median_log_deviation": dev, "registered": f.name not in merged.stats["unregistered"]}
                  for f, t, sh, dev in zip(brackets.files, brackets.exposures, merged.shifts, deviation)],
        "response": {"log_inverse": [round(float(x), 6) for x in merged.response],
                     "equations": merged.stats["response_equations"]},
        "clipped_pixels": int(merged.clipped.sum()), "dark_pixels": int(merged.dark.sum()),
        "clipped_mask": str(mask) if merged.clipped.any() else None,
        "clipped_value": float(merged.radiance[merged.clipped].max()) if merged.clipped.any() else None,
    }


__all__ = ["Brackets", "Merged", "read_brackets", "merge_brackets", "fit_response", "align_shots", "make_hdr",
           "parse_exposures", "mask_path"]
