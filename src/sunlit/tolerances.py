"""Named numerical tolerances (one place, in the manner of trimesh's ``tol``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    """Constants that guard geometry and division throughout sunlit.

    Attributes
    ----------
    ray_offset_m
        Distance a secondary ray's origin is pushed along the surface normal so
        that a surface does not shadow or occlude itself (metres).
    ray_offset_rel
        Extra offset per metre of distance from the world origin, for float32
        ray casting far from the origin.
    visible_rel
        A point counts as visible from a viewpoint when the first hit along the
        ray towards it lies within this fraction of its distance ...
    visible_abs_m
        ... plus this absolute slack (metres).
    min_irradiance
        Irradiance below which a point is treated as unlit (division guard).
    min_albedo
        Albedo below which a channel carries no information.
    unit_norm
        Maximum deviation of a direction's length from 1 accepted as unit.
    sky_basis
        A sun's sky distribution is taken through the anticipated suns' basis
        (:meth:`sunlit.lighting.LightModel.anticipate`) only when the part of it
        outside the basis is below this fraction of its largest value.
    tiny
        Floor of a non-negative quantity that is divided by or compared with a
        relative slack where it can be exactly 0 (any unit: far below every
        value sunlit computes).
    singular_rel
        A 2x2 normal-equation system whose determinant is below this fraction
        of the product of its diagonal is singular.
    sunlit
        Sun visibility above which a point counts as sunlit (and below which
        as shadowed): visibilities are 0 or 1 except on footprints that a
        shadow edge crosses.
    log_floor
        Floor of a radiance before its logarithm is taken (the radiance's unit:
        the panorama's, or the fitted sky's relative radiance).
    min_scale
        Floor of a scale that values are divided by to normalise them where it
        can be 0: a report image's range or 99th percentile, a pixel offset's
        length (pixels), the fitted sky's relative radiance (the scale's unit).
    min_angle_rad
        Floor of the angle (radians) between a replaced sun pixel and a rim
        pixel in the inverse-square weights that fill the sun's disc.
    lookup_weight
        Weight added to each valid pixel of a bilinear panorama lookup, so that
        a valid pixel counts even where its bilinear weight is 0 (unitless).
    pure_fraction
        A panorama pixel's footprint counts as wholly lit when its lit fraction
        is within this of 1, and as wholly shadowed within this of 0.
    min_footprint_m
        Floor of a pixel's footprint on its surface (metres) in the width of
        the denoising kernel, which divides by it.
    min_weight_sum
        Floor of a denoising row's sum of weights before it is inverted
        (unitless; a row without weight stays 0).
    min_norm
        Floor of a direction's length before it is divided by it (the
        direction's unit; any length above 0 is kept).
    parallel_sin
        Two unit vectors whose cross product is shorter than this (the sine of
        their angle) are parallel: a camera's up may not be its view direction.
    undistort_convergence
        A distorted camera's pixels are undistorted iteratively (OpenCV's
        ``undistortPointsIter``, at most 50 steps) until the residual, as
        OpenCV measures it, is below this (pixels).
    min_structure_scale
        Added to the scale of a frame's high-passed log luminance before it is
        divided by it, so that a featureless frame gives zeros (natural-log
        units).
    grid_slack
        A point within this of a probe grid's faces counts as inside it, and
        a grid's cell count is rounded with this slack (metres, or cells).
    """

    ray_offset_m: float = 2e-3
    ray_offset_rel: float = 1e-5
    visible_rel: float = 2e-3
    visible_abs_m: float = 0.02
    min_irradiance: float = 1e-9
    min_albedo: float = 1e-4
    unit_norm: float = 1e-3
    sky_basis: float = 1e-4
    tiny: float = 1e-12
    singular_rel: float = 1e-12
    sunlit: float = 0.5
    log_floor: float = 1e-12
    min_scale: float = 1e-9
    min_angle_rad: float = 1e-6
    lookup_weight: float = 1e-6
    pure_fraction: float = 1e-6
    min_footprint_m: float = 1e-6
    min_weight_sum: float = 1e-30
    min_norm: float = 1e-300
    parallel_sin: float = 1e-9
    undistort_convergence: float = 1e-12
    min_structure_scale: float = 1e-6
    grid_slack: float = 1e-9


tol = Tolerances()
