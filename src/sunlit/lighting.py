"""The light model of SPEC §2: per point, the coefficients of ``Pa`` and ``Pd``.

For a scene point ``x`` with albedo ``rho`` the linear pixel is

    P(x) = rho/pi * ( ambient(x) * Pa + direct(x) * Pd )

with, for the GI-aware model (``model="gi"``, sunlit's default),

    ambient = w + b_a,      direct = s * max(0, n.l) + b_d

``w`` the sky weight (the fitted sky distribution seen through the point's
cached hemisphere rays, plus the distant ground below the horizon), ``b_a``
and ``b_d`` the light that reaches ``x`` from other surfaces per unit of sky
and of sun, over ``bounces`` inter-reflections through the surface nodes.
The thesis model (``model="thesis"``) is ``ambient = c`` (uniform sky
visibility), ``direct = s * max(0, n.l)``.

Everything here depends on the sun direction only: it is recomputed on a
sun move and is array indexing per frame.

References
----------
Andersen, M., Jensen, T. (2005), eq. 6.13 / 8.7.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import RayCaster, denoise_operator, sun_visibility
from .linalg import matmul
from .options import MODEL_CHOICES as MODELS
from .prepare import Prepared
from .sky import SkyModel, fit_sky, open_ground_weights, uniform_distribution
from .tolerances import tol
from .transfer import LightTransport, gather_bounce, node_bounce, upper_bins


SKY_BASIS_WINDOW = 32   # consecutive anticipated suns whose sky distributions make one basis
SKY_BASIS_RANK = 48     # most vectors of a basis (memory: P x rank float32 per view)
SKY_BASIS_CUT = 1e-7    # singular values below this fraction of the largest are dropped
SKY_BASIS_NEAR_DEG = 2.0  # a sun farther than this from every anticipated one takes the exact product


CAPTURE_RATIO_NO_SKY = 5.0   # Pd/Pa taken for a capture whose sky irradiance is 0 (prepare rejects those)


@dataclass
class LinearLight:
    """A quantity linear in the light, ``ambient * Pa + direct * Pd``, as its two parts.

    Everything sunlit keeps between frames is of this form (SPEC §2): the
    light terms of pixels, the radiance of surface nodes, the probes' SH
    sets, the re-lit panorama's maps, the compositor's shadow ratios. A
    frame's value is :meth:`at` its ``Pa`` and ``Pd``.

    Attributes
    ----------
    ambient : (..., 3) float
        The part per unit ``Pa``.
    direct : (..., 3) float
        The part per unit ``Pd`` (same shape).
    """

    ambient: NDArray
    direct: NDArray

    def at(self, ambient: NDArray, direct: NDArray) -> NDArray:
        """The value for ``Pa``, ``Pd`` (each (3,), broadcast over the last axis).

        Large contiguous parts are multiplied flat by ``Pa``, ``Pd`` repeated (:func:`repeated`): numpy's
        broadcast over a last axis of 3 runs its inner loop 3 values at a time, ~8x slower (1.25 against
        0.15 ms for 187k x 3 float32). The same products in the same order: the same values."""
        a, d = self.ambient, self.direct
        pa, pd = np.asarray(ambient), np.asarray(direct)
        if (a.size < FLAT_AT_MIN or a.shape != d.shape or a.shape[-1] != 3 or pa.shape != (3,) or pd.shape != (3,)
                or not (a.flags.c_contiguous and d.flags.c_contiguous)):
            return a * pa + d * pd
        dtype = np.result_type(a, d, pa, pd)
        out = a.reshape(-1) * repeated(pa, a.size, dtype)
        out += d.reshape(-1) * repeated(pd, d.size, dtype)
        return out.reshape(a.shape)


FLAT_AT_MIN = 3 * 2048       # below this many values the broadcast is as fast


def repeated(p: NDArray, size: int, dtype) -> NDArray:
    """``p`` (3,) repeated to ``size`` values (a multiple of 3), by doubling copies (one pass)."""
    out = np.empty(size, dtype)
    out[:3] = p
    k = 3
    while k < size:
        m = min(k, size - k)
        out[k:k + m] = out[:m]
        k += m
    return out


@dataclass
class LightTerms(LinearLight):
    """Coefficients of ``Pa`` and ``Pd`` for a set of points at one sun position: the points'
    irradiance as a :class:`LinearLight`, and its parts.

    Attributes
    ----------
    ambient : (P, 3) float32
        ``w + b_a`` (``c`` for the thesis model).
    direct : (P, 3) float32
        ``s * max(0, n.l) + b_d``.
    sun_visibility : (P,) float32
        ``s``: 1 where the sun reaches the point (and it faces the sun).
    sun_dir : (3,) float64
    ambient_bounce, direct_bounce : (P, 3) float32 or None
        The ``b_a``, ``b_d`` parts of ``ambient`` and ``direct`` (light from other
        surfaces): the least certain part of the model.
    table : (P, 12) float32 or None
        When made by :meth:`LightModel.terms`: ``ambient``, ``direct``,
        ``ambient_bounce``, ``direct_bounce`` side by side (zeros for a model
        without bounce), the four arrays being views of it; a set of points'
        coefficients is one gather of its rows.
    """

    sun_visibility: NDArray[np.float32]
    sun_dir: NDArray[np.float64]
    ambient_bounce: NDArray[np.float32] | None = None
    direct_bounce: NDArray[np.float32] | None = None
    table: NDArray[np.float32] | None = None


@dataclass
class SunState:
    """Everything that depends on the sun's direction alone, built once per sun move
    (:meth:`LightModel.sun_state`) and handed to each stage: the estimator's samples, the
    probes, the compositor and the re-lighter each take what they need from it.

    Attributes
    ----------
    sun_dir : (3,) float64
        Unit vector towards the sun, world ENU.
    sky : (upper bins, 3) float64
        Sky radiance per unit ``Pa`` per upper sky bin.
    terms : dict
        View name (``"camera"``, ``"envmap"``) -> :class:`LightTerms` of its surface pixels;
        the panorama's are added on first use (:meth:`LightModel.add_view`).
    nodes : LinearLight or None
        Radiance leaving each surface node, (K, 3) per unit ``Pa`` and ``Pd``
        (None when no stage needs it: an estimate without objects).
    ground : LinearLight or None
        Radiance of the distant open ground below the horizon, (3,) each.
    """

    sun_dir: NDArray[np.float64]
    sky: NDArray[np.float64]
    terms: dict[str, LightTerms]
    nodes: LinearLight | None = None
    ground: LinearLight | None = None

    @property
    def camera(self) -> LightTerms:
        """The camera pixels' terms."""
        return self.terms["camera"]


class LightModel:
    """Builds :class:`LightTerms` for the camera (and panorama) pixels from the prepared cache.

    Parameters
    ----------
    prep : Prepared
    caster : RayCaster
        The static scene, for sun visibility.
    model : "gi" or "thesis"
    bounces : int
        Inter-reflections beyond the first for ``b_a``, ``b_d``.
    pixel_angle : dict, optional
        Angle per pixel (radians) of each view (``"camera"``: 1/fx; ``"envmap"``:
        pi/H): the smooth parts of the coefficients (sky weight, bounce) are
        Monte Carlo estimates from the cached rays, denoised along each surface
        with :func:`~sunlit.geometry.denoise_operator` at this pixel footprint.
    """

    def __init__(self, prep: Prepared, caster: RayCaster, *, model: str = "gi", bounces: int = 3,
                 pixel_angle: dict[str, float] | None = None):
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        self.prep = prep
        self.caster = caster
        self.model = model
        self.bounces = bounces
        self.sky: SkyModel = fit_sky(prep.sky_bins, prep.sky_bins_seen, prep.sun_dir_capture)
        self._up = upper_bins()
        nodes = prep.nodes
        up_normal = nodes.normal[:, 2] > 0.9
        measured = prep.node_measured & up_normal
        pool = prep.node_albedo[measured] if measured.any() else prep.node_albedo
        self.ground_albedo = np.median(pool, axis=0).astype(np.float32) if len(pool) else np.full(3, 0.2, np.float32)
        self._views = {"camera": prep.camera, "envmap": prep.envmap}
        self._surface = {k: np.isfinite(v.depth) for k, v in self._views.items()}
        self._points: dict = {}                    # view -> its surface pixels' (position, normal), float64
        self._pixel_angle = pixel_angle or {}
        self._denoise: dict = {}
        self._sky_below: dict = {}                  # id(transfer) -> its below-horizon row sums
        self._node_light: tuple | None = None      # (sun_dir, node_light(sun_dir)) of the last sun
        self._anticipated: NDArray | None = None   # suns to come, see anticipate()
        self._sky_basis: NDArray | None = None     # (upper bins, r)
        self._sky_basis_products: dict = {}        # id(transfer) -> T_sky @ U, (P, r) float32

    def anticipate(self, sun_dirs: NDArray) -> None:
        """Prepare for the suns of a sequence (in their order): the sky weight from a small basis.

        The sky weight ``w = pi * T_sky @ l`` is the largest sparse product of a
        sun move (every pixel's cached rays). The sky distributions ``l`` of a
        stretch of ``SKY_BASIS_WINDOW`` consecutive suns span a basis ``U``
        (bins, r <= ``SKY_BASIS_RANK``, by SVD); with ``T_sky @ U`` kept, a sun's
        ``w`` is ``(T_sky @ U) @ (U^T l)``, a dense (P, r) @ (r, 3) product. The
        basis moves on to the next stretch when the sequence leaves it. A sun
        whose distribution leaves the basis by more than ``tol.sky_basis`` (of
        its largest value), or that was not anticipated, takes the exact
        product: results never depend on what was anticipated.
        """
        self._anticipated = np.asarray(sun_dirs, dtype=np.float64).reshape(-1, 3)
        self._sky_basis = None
        self._sky_basis_products = {}

    def _basis_coefficients(self, dist: NDArray, sun_dir: NDArray) -> NDArray | None:
        """``U^T l`` when ``l`` (bins, 3) lies in the (possibly moved) basis, else None."""
        coef = self._fit_basis(dist)
        if coef is not None or self._anticipated is None or not len(self._anticipated):
            return coef
        cos = self._anticipated @ np.asarray(sun_dir, dtype=np.float64)
        k = int(np.argmax(cos))
        if cos[k] < np.cos(np.radians(SKY_BASIS_NEAR_DEG)):
            return None
        window = self._anticipated[max(0, k - 2):k + SKY_BASIS_WINDOW]
        stack = np.hstack([self.sky.distribution(s) for s in window])
        u, sing, _ = np.linalg.svd(stack, full_matrices=False)
        rank = int(min(SKY_BASIS_RANK, np.sum(sing > sing[0] * SKY_BASIS_CUT)))
        self._sky_basis = u[:, :rank]
        self._sky_basis_products = {}
        return self._fit_basis(dist)

    def _fit_basis(self, dist: NDArray) -> NDArray | None:
        u = self._sky_basis
        if u is None:
            return None
        coef = u.T @ dist
        if np.max(np.abs(dist - u @ coef)) > tol.sky_basis * np.max(np.abs(dist)):
            return None
        return coef

    def _smooth(self, name: str, values: NDArray) -> NDArray:
        """Denoise per-pixel smooth coefficients of a view's surface pixels, (P, C)."""
        if name not in self._pixel_angle:
            return values
        if name not in self._denoise:
            view = self._views[name]
            footprint = np.where(self._surface[name], view.depth, 0.0) * self._pixel_angle[name]
            self._denoise[name] = denoise_operator(view.position, view.normal, footprint,
                                                   wrap_columns=name == "envmap")
        return np.asarray(matmul(self._denoise[name], values), dtype=np.float32)

    # -------------------------------------------------------------- pieces

    def sky_distribution(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """Sky radiance per unit ``Pa`` per upper bin, (upper bins, 3)."""
        if self.model == "thesis":
            return uniform_distribution()
        return self.sky.distribution(sun_dir)

    def _below(self, t: LightTransport) -> NDArray[np.float32]:
        """The transfer's below-horizon row sums (made once)."""
        key = id(t)
        if key not in self._sky_below:
            self._sky_below[key] = np.asarray(matmul(t.sky, (~self._up).astype(np.float32)[:, None]),
                                              dtype=np.float32)
        return self._sky_below[key]

    def _over_upper(self, values: NDArray) -> NDArray[np.float32]:
        """Per upper bin values (U, C) as per bin (B, C), 0 below the horizon: the whole sky matrix times them
        is its upper columns' product (1 % more non-zeros read than a copy of those columns, 1.2 GB at 1080p)."""
        out = np.zeros((len(self._up), values.shape[1]), np.float32)
        out[self._up] = values
        return out

    def _sky_weight(self, t: LightTransport, dist: NDArray, sun_dir: NDArray) -> tuple[NDArray, NDArray]:
        """(w per unit Pa, distant-ground term per unit Pd) of a point set, each (P, 3)."""
        down = self._below(t)
        coef = self._basis_coefficients(dist, sun_dir) if self.model == "gi" else None
        if coef is not None:
            key = id(t)
            if key not in self._sky_basis_products:
                self._sky_basis_products[key] = np.asarray(matmul(t.sky, self._over_upper(self._sky_basis)))
            w = np.pi * (self._sky_basis_products[key] @ coef.astype(np.float32))
        else:
            w = np.pi * np.asarray(matmul(t.sky, self._over_upper(dist)), dtype=np.float32)
        if self.model == "thesis":
            return w, np.zeros_like(w)
        # rays that escape below the horizon see distant open ground: rho_g/pi * (Pa + Pd * max(0, l_z))
        w = w + down * self.ground_albedo
        ground_direct = down * self.ground_albedo * max(0.0, float(sun_dir[2]))
        return w, ground_direct

    def node_sources(self, sun_dir: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """Nodes' own irradiance per unit Pa and per unit Pd, and their sun visibility."""
        nodes = self.prep.nodes
        s = sun_visibility(self.caster, nodes.position, nodes.normal, sun_dir) if sun_dir[2] > 0 else \
            np.zeros(len(nodes), np.float32)
        w, ground = self._sky_weight(self.prep.transfer["nodes"], self.sky_distribution(sun_dir), sun_dir)
        ndl = np.maximum(nodes.normal @ sun_dir, 0.0).astype(np.float32)
        direct = (s * ndl)[:, None] + ground
        return w, direct, s

    def node_light(self, sun_dir: NDArray) -> tuple[LinearLight, LinearLight]:
        """Nodes' own irradiance and bounce irradiance, each a (K, 3) :class:`LinearLight`; kept for
        the last sun position (the camera's and the panorama's terms and the sun state ask for the
        same one)."""
        sun_dir = np.asarray(sun_dir, dtype=np.float64)
        if self._node_light is not None and np.array_equal(self._node_light[0], sun_dir):
            return self._node_light[1]
        src_a, src_d, _ = self.node_sources(sun_dir)
        if self.model == "gi":
            rho = self.prep.node_albedo
            t_nodes = self.prep.transfer["nodes"]
            both = node_bounce(t_nodes, rho, np.hstack([src_a, src_d]), bounces=self.bounces)
            bounce_a, bounce_d = both[:, :3], both[:, 3:]
        else:
            bounce_a = bounce_d = np.zeros_like(src_a)
        self._node_light = (sun_dir.copy(), (LinearLight(src_a, src_d), LinearLight(bounce_a, bounce_d)))
        return self._node_light[1]

    def node_radiance(self, sun_dir: NDArray) -> LinearLight:
        """Radiance leaving each node, ``rho/pi * (own + bounce)``, (K, 3) per unit Pa and per unit Pd."""
        own, bounce = self.node_light(sun_dir)
        rho = self.prep.node_albedo
        return LinearLight(rho * (own.ambient + bounce.ambient) / np.pi, rho * (own.direct + bounce.direct) / np.pi)

    # -------------------------------------------------------------- terms

    def terms(self, sun_dir: NDArray, views: tuple[str, ...] = ("camera",)) -> dict[str, LightTerms]:
        """:class:`LightTerms` of the surface pixels of each view (``"camera"``, ``"envmap"``).

        The arrays hold the view's surface pixels in row-major order
        (``view.position[np.isfinite(view.depth)]``).
        """
        sun_dir = np.asarray(sun_dir, dtype=np.float64)
        dist = self.sky_distribution(sun_dir)
        out = {}
        if self.model == "gi":
            own, node_bounced = self.node_light(sun_dir)
            rho = self.prep.node_albedo
        for name in views:
            view = self._views[name]
            surf = self._surface[name]
            if name not in self._points:
                self._points[name] = (view.position[surf].astype(np.float64), view.normal[surf].astype(np.float64))
            pos, nrm = self._points[name]
            if sun_dir[2] > 0:
                s = sun_visibility(self.caster, pos, nrm, sun_dir)
            else:
                s = np.zeros(len(pos), np.float32)
            sun_term = s * np.maximum(nrm @ sun_dir, 0.0).astype(np.float32)
            t = self.prep.transfer[name]
            table = np.zeros((len(pos), 12), np.float32)
            ambient, direct, b_a, b_d = table[:, 0:3], table[:, 3:6], table[:, 6:9], table[:, 9:12]
            if self.model == "thesis":
                ambient[:] = np.nan_to_num(view.sky_visibility[surf], nan=0.0)[:, None]
                direct[:] = sun_term[:, None]
                out[name] = LightTerms(ambient, direct, s, sun_dir, None, None, table)
                continue
            w, ground = self._sky_weight(t, dist, sun_dir)
            bounce = gather_bounce(t, rho, np.hstack([own.ambient, own.direct]),
                                  np.hstack([node_bounced.ambient, node_bounced.direct]))
            smooth = self._smooth(name, np.hstack([w, bounce[:, :3], ground + bounce[:, 3:]]))
            b_a[:], b_d[:] = smooth[:, 3:6], smooth[:, 6:]
            np.add(smooth[:, :3], b_a, out=ambient)
            np.add(sun_term[:, None], b_d, out=direct)
            out[name] = LightTerms(ambient, direct, s, sun_dir, b_a, b_d, table)
        return out

    def sun_state(self, sun_dir: NDArray, *, views: tuple[str, ...] = ("camera",), nodes: bool = True) -> SunState:
        """The :class:`SunState` of a sun direction: the terms of ``views`` and, with ``nodes``,
        the surface nodes' and the distant ground's radiance (what the probes and the compositor need)."""
        sun_dir = np.asarray(sun_dir, dtype=np.float64)
        state = SunState(sun_dir, self.sky_distribution(sun_dir), self.terms(sun_dir, views=views))
        if nodes:
            state.nodes = self.node_radiance(sun_dir)
            ground = self.ground_albedo.astype(np.float64) / np.pi
            state.ground = LinearLight(ground, ground * max(0.0, float(sun_dir[2])))
        return state

    def add_view(self, state: SunState, name: str) -> LightTerms:
        """The terms of view ``name`` in ``state``, computed and kept there on first use."""
        if name not in state.terms:
            state.terms.update(self.terms(state.sun_dir, views=(name,)))
        return state.terms[name]

    def capture_ratio(self) -> NDArray[np.float64]:
        """The capture's ``Pd/Pa``, (3,): its sun irradiance over its sky irradiance on open ground."""
        sky = self.capture_sky_irradiance()
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(sky > 0, self.prep.sun_irradiance / sky, CAPTURE_RATIO_NO_SKY)

    def capture_sky_irradiance(self) -> NDArray[np.float64]:
        """The capture's sky irradiance on open horizontal ground, panorama units (3,)."""
        return open_ground_weights() @ self.prep.sky_bins[self._up].astype(np.float64)
