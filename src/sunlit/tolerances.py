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
    """

    ray_offset_m: float = 2e-3
    ray_offset_rel: float = 1e-5
    visible_rel: float = 2e-3
    visible_abs_m: float = 0.02
    min_irradiance: float = 1e-9
    min_albedo: float = 1e-4
    unit_norm: float = 1e-3
    sky_basis: float = 1e-4


tol = Tolerances()
