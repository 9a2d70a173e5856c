"""Acceptance maps of SPEC §6.3, each 1 = usable.

- ``kappa``: not within ``penumbra_px`` of a shadow edge (between the dilated
  and the eroded shadow map);
- ``delta``: every channel's code value inside the ``saturation`` range;
- ``Delta``: the chromaticity of ``P/rho`` matches the last estimate's
  prediction (rejects people and cars; skipped on the first frame);
- ``psi``: the diffuse mask: a hand-made PNG, and the model's non-diffuse
  parts (``[geometry] non_diffuse``, ``non_diffuse_boxes``) rendered into
  the view by ``prepare`` (:func:`on_non_diffuse`).

The per-frame ones (``delta``, ``Delta``) are evaluated at the samples only;
``kappa`` is a full-resolution map made once per sun move.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def penumbra_ok(shadow: NDArray[np.bool_], penumbra_px: int, surface: NDArray[np.bool_] | None = None) -> NDArray[np.bool_]:
    """``kappa``: False within ``penumbra_px`` of a shadow edge, (H, W) bool.

    Parameters
    ----------
    shadow : (H, W) bool
        True where the sun does not reach the surface (cast shadow or facing away).
    surface : (H, W) bool, optional
        Where there is a surface; sky never counts as an edge.
    """
    import cv2

    if penumbra_px <= 0:
        return np.ones(shadow.shape, bool)
    s = shadow.astype(np.uint8)
    if surface is not None:
        # sky takes the value of its neighbours' class so that a silhouette is no shadow edge
        s = np.where(surface, s, cv2.dilate(s, np.ones((3, 3), np.uint8))).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * penumbra_px + 1, 2 * penumbra_px + 1))
    dilated = cv2.dilate(s, k).astype(bool)
    eroded = cv2.erode(s, k).astype(bool)
    return ~(dilated & ~eroded)


def saturation_ok(codes: NDArray, saturation: tuple[float, float]) -> NDArray[np.bool_]:
    """``delta``: every channel's code value (in [0, 1]) inside ``[low, high]``, (M,) bool."""
    lo, hi = saturation
    c = np.asarray(codes)
    return np.all((c >= lo) & (c <= hi), axis=-1)


def chromaticity(values: NDArray) -> NDArray[np.float64]:
    """``q_k = v_k / sum(v)``, (M, 3); NaN where the sum is not positive."""
    v = np.asarray(values, dtype=np.float64)
    total = v.sum(axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, v / total, np.nan)


def difference_ok(pixels: NDArray, albedo: NDArray, predicted_irradiance: NDArray,
                  max_deviation: float) -> NDArray[np.bool_]:
    """``Delta``: ``max_k |q_k - q^_k| / q^_k <= max_deviation``, (M,) bool.

    Parameters
    ----------
    pixels, albedo : (M, 3) float
        Linear pixels and their albedo; ``q`` is the chromaticity of ``P/rho``.
    predicted_irradiance : (M, 3) float
        ``ambient*Pa + direct*Pd`` of the last estimate; ``q^`` its chromaticity.
    """
    return chromaticity_matches(*observed_chromaticity(pixels, albedo), predicted_irradiance, max_deviation)


def observed_chromaticity(pixels: NDArray, albedo: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The ``q`` of :func:`difference_ok`, (M, 3), and the sum of ``P/rho`` it was divided by, (M,):
    what a set of samples compares against each prediction."""
    v = np.asarray(pixels, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = v / np.asarray(albedo)
        # chromaticity() inline, the sums as products (with chromaticity_matches: 3x faster per frame)
        total = v @ np.ones(3)
        return v / total[..., None], total


def chromaticity_matches(q: NDArray, total: NDArray, predicted_irradiance: NDArray,
                         max_deviation: float) -> NDArray[np.bool_]:
    """:func:`difference_ok` from :func:`observed_chromaticity`."""
    p = np.asarray(predicted_irradiance, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        total_hat = p @ np.ones(3)
        q_hat = p / total_hat[..., None]
        dev = np.abs(q - q_hat) / q_hat
        dev = np.maximum(np.maximum(dev[..., 0], dev[..., 1]), dev[..., 2])
    return (dev <= max_deviation) & (total > 0) & (total_hat > 0)      # NaN and inf fail the comparison


def on_non_diffuse(points: NDArray, faces: NDArray | None, named_faces: NDArray[np.bool_] | None,
                   boxes: NDArray) -> NDArray[np.bool_]:
    """Ray hits on the model's non-diffuse parts (outside ``psi``): on a named face or inside a box, (N,) bool.

    Parameters
    ----------
    points : (N, 3) float
        Hit positions, world ENU metres; NaN for a miss.
    faces : (N,) int or None
        The hit triangles, -1 for a miss; needed with ``named_faces`` only.
    named_faces : (F,) bool or None
        The mesh's non-diffuse faces (``[geometry] non_diffuse``); None: none named.
    boxes : (B, 2, 3) float
        ``[min, max]`` corners, world ENU metres (``[geometry] non_diffuse_boxes``).
    """
    p = np.asarray(points)
    out = np.zeros(len(p), bool)
    if named_faces is not None:
        f = np.asarray(faces)
        out |= (f >= 0) & named_faces[np.maximum(f, 0)]
    for lo, hi in np.asarray(boxes):
        out |= np.all((p >= lo) & (p <= hi), axis=-1)      # NaN (a miss) is in no box
    return out
