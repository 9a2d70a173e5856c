"""Camera pose refinement (SPEC §12, ``[camera] refine_pose``): the model's edges registered to the frames.

A surveyed or calibrated camera pose is off by a fraction of a degree and a
few centimetres, which on a 60 deg lens is a pixel or more: shadows and
objects land beside where the frames have them. The model says where the
frames must show a step of brightness whatever the light and the texture:

- its **static edges**: silhouettes against the sky, depth steps where one
  surface stands in front of another, and creases between faces;
- the **shadow edges** of each frame's sun, which move over the ground and
  walls through the sequence and so constrain the pose where nothing else
  does (the open ground in front of the camera).

Each edge is found to 1/32 px in the model (the ray casts bisected between
the two pixels it separates) and kept as a 3D point with the edge's normal
in the image. The pose is then refined the way model-based trackers do
("moving edges", Harris 1992; Drummond & Cipolla 2002): every edge point
searches along its normal for the strongest step of the frames' smoothed log
luminance (summed over several frames spread through the sequence, each
registered to the first, so that noise, JPEG blocks and passing cars average
out while the static edges add up), and a robust Gauss-Newton step moves the
six pose parameters to put the points on their steps, coarse to fine. The
camera's position moves where the edges constrain it, held to the survey by a
prior of :data:`POSITION_PRIOR_M` elsewhere.

The result carries its residual in pixels and its uncertainty (the
Gauss-Newton covariance, propagated to the image); a refinement is refused
only when too few edges find a step, or they do not agree on one pose, and it
says so with those numbers.

References
----------
Harris, C. (1992). Tracking with rigid models. In *Active Vision*, MIT Press.
Drummond, T., Cipolla, R. (2002). Real-time visual tracking of complex structures. IEEE TPAMI 24(7).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .conventions import Camera, camera_rays, pixel_rays, project, vector_to_azimuth_elevation
from .geometry import RayCaster, cast_view, sun_visibility
from .tolerances import tol

DEPTH_STEP = 0.05               # neighbours whose depths differ by this share stand on two surfaces
CREASE_COS = np.cos(np.radians(25.0))   # neighbours whose normals turn by more lie on two faces
BISECTIONS = 5                  # an edge found to 1/32 px between its two pixels
MAX_EDGE_POINTS = 4000          # static edge points kept (evenly drawn), and per frame for the shadows
MAX_SHADOW_POINTS = 1500
LEVELS = ((2.0, 6.0), (1.2, 3.0), (1.0, 1.5))   # (smoothing sigma, search range) px, coarse to fine
ITERATIONS = 4                  # Gauss-Newton steps per level
SEARCH_STEP_PX = 0.25
CONTEXT_PX = 3.0                # the profile beyond the search on each side, for its median
MIN_PEAK_CONTRAST = 1.5         # a profile whose peak is under this times its median found no step
MIN_EDGE_LIFT = 1.2             # steps at the edges this much stronger than beside them: the frames show the model
OFF_EDGE_PX = 6.0               # ... beside them: this far along the edge's normal
MIN_EDGE_POINTS = 40            # fewer inliers than this cannot fix six parameters
MAX_RESIDUAL_PX = 1.0           # inliers further than this (RMS) from their steps: the edges disagree
POSITION_PRIOR_M = 0.25         # the survey's position uncertainty the frames refine within
POSITION_GAIN = 0.15            # the position moves when that lowers the edges' residual by this share
ROTATION_ONLY = 1e12            # the position prior's information that holds it (1/m^2)
TUKEY_C = 4.685
MIN_SCALE_PX = 0.25


@dataclass
class PoseCorrection:
    """The pose that aligns the model's edges with the frames.

    Attributes
    ----------
    camera : Camera
        The corrected camera (rotation and position).
    angle_deg : float
        Size of the rotation's correction.
    rotation_camera_deg : (3,) float64
        The rotation's correction as a rotation vector in the surveyed camera's axes (x right, y down,
        z forward), degrees.
    shift_m : (3,) float64
        The position's correction, world ENU metres.
    shift_px : (2,) float64
        How far the correction moves the image centre's content, pixels.
    roll_deg : float
        The rotation's correction about the optical axis.
    residual_px : float
        RMS distance of the inlier edge points from the frames' steps, pixels.
    edge_points : int
        Inlier edge points (static and shadow).
    uncertainty_deg : float
        One standard deviation of the rotation (largest axis), degrees.
    uncertainty_m : (3,) float64
        One standard deviation of the position per axis, metres.
    uncertainty_px : float
        One standard deviation of where the model lands in the image, the worst of the image's corners
        and centre at 20 m, pixels. Like ``uncertainty_deg`` and ``uncertainty_m`` it counts every edge
        point as an independent measurement: neighbouring points of one edge share their errors, so
        it is a lower bound (on the fixtures the pose lands 3-10 times further from the truth).
    frames : int
        Frames the edges were found in.
    edge_lift : float
        The frames' steps at the model's edges over those beside them (:func:`edge_lift`).
    """

    camera: Camera
    angle_deg: float
    rotation_camera_deg: NDArray[np.float64]
    shift_m: NDArray[np.float64]
    shift_px: NDArray[np.float64]
    roll_deg: float
    residual_px: float
    edge_points: int
    uncertainty_deg: float
    uncertainty_m: NDArray[np.float64]
    uncertainty_px: float
    frames: int
    edge_lift: float

    def record(self, distance_m: float) -> dict[str, Any]:
        """``prepare.json``'s ``pose_correction``; ``look_at`` at ``distance_m`` along the new axis."""
        cam = self.camera
        forward, down = cam.rotation[:, 2], cam.rotation[:, 1]
        az, el = vector_to_azimuth_elevation(forward)
        return {"angle_deg": self.angle_deg, "rotation_camera_deg": self.rotation_camera_deg.tolist(),
                "shift_m": self.shift_m.tolist(), "shift_px": self.shift_px.tolist(), "roll_deg": self.roll_deg,
                "residual_px": self.residual_px, "edge_points": self.edge_points,
                "uncertainty_deg": self.uncertainty_deg, "uncertainty_m": self.uncertainty_m.tolist(),
                "uncertainty_px": self.uncertainty_px, "frames": self.frames, "edge_lift": self.edge_lift,
                "position": cam.position.tolist(),
                "look_at": (cam.position + distance_m * forward).tolist(), "up": (-down).tolist(),
                "view_azimuth_deg": float(az), "view_elevation_deg": float(el)}


class PoseNotFound(ValueError):
    """The frames do not constrain the pose (the message says why, with numbers)."""


# ---------------------------------------------------------------- the model's edges


@dataclass
class Edges:
    """Edge points of the model: where the frames must show a step.

    Attributes
    ----------
    points : (N, 3) float64
        On the edge (the nearer surface's side), world ENU metres.
    normals : (N, 2) float64
        Unit normal of the edge in the image at the surveyed pose, pixels.
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.points)


def _pairs(mask_h: NDArray[np.bool_], mask_v: NDArray[np.bool_]) -> tuple[NDArray, NDArray, NDArray]:
    """The pixel pairs flagged in the horizontal (H, W-1) and vertical (H-1, W) neighbour masks:
    their first pixels' rows and columns, and each pair's step (0, 1) or (1, 0)."""
    rh, ch = np.nonzero(mask_h)
    rv, cv = np.nonzero(mask_v)
    rows, cols = np.r_[rh, rv], np.r_[ch, cv]
    step = np.r_[np.zeros(len(rh), np.int64), np.ones(len(rv), np.int64)]
    return rows, cols, step


def _structure_normals(feature: NDArray, rows: NDArray, cols: NDArray, step: NDArray) -> NDArray[np.float64]:
    """The edge normal at each pair's midpoint: the principal direction of the feature image's
    structure tensor (H, W, C features), smoothed over 1.5 px."""
    import cv2

    f = np.ascontiguousarray(feature, dtype=np.float32)
    if f.ndim == 2:
        f = f[..., None]
    jxx = jxy = jyy = 0.0
    for k in range(f.shape[-1]):
        gx = cv2.Sobel(f[..., k], cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(f[..., k], cv2.CV_32F, 0, 1, ksize=3)
        jxx, jxy, jyy = jxx + gx * gx, jxy + gx * gy, jyy + gy * gy
    jxx, jxy, jyy = (cv2.GaussianBlur(np.asarray(j, np.float32), (0, 0), 1.5) for j in (jxx, jxy, jyy))
    r2, c2 = rows + step, cols + (1 - step)
    a = 0.5 * (jxx[rows, cols] + jxx[r2, c2])
    b = 0.5 * (jxy[rows, cols] + jxy[r2, c2])
    d = 0.5 * (jyy[rows, cols] + jyy[r2, c2])
    angle = 0.5 * np.arctan2(2.0 * b, a - d)
    normal = np.stack([np.cos(angle), np.sin(angle)], axis=-1).astype(np.float64)
    flat = (a + d) <= tol.tiny                  # no structure: the pair's own direction
    normal[flat] = np.stack([1.0 - step[flat], step[flat]], axis=-1)
    return normal


def _bisect(caster: RayCaster, camera: Camera, a: tuple[NDArray, NDArray], b: tuple[NDArray, NDArray],
            side) -> NDArray[np.float64]:
    """The 3D point on pixel ``a``'s side of the edge between each pair of neighbours ``a`` and ``b``
    ((rows, cols) each), found by bisecting the segment between their centres :data:`BISECTIONS` times.
    ``side(points, normals, depth)`` -> (N,) bool: True where a ray's hit is on ``a``'s side."""
    lo, hi = np.zeros(len(a[0])), np.ones(len(a[0]))
    u0, v0 = a[1] + 0.5, a[0] + 0.5
    du, dv = (b[1] - a[1]).astype(np.float64), (b[0] - a[0]).astype(np.float64)

    def cast(t: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        return cast_view(caster, camera.position, pixel_rays(camera, u0 + t * du, v0 + t * dv))

    for _ in range(BISECTIONS):
        mid = 0.5 * (lo + hi)
        first = side(*cast(mid))
        lo, hi = np.where(first, mid, lo), np.where(first, hi, mid)
    return cast(lo)[0].astype(np.float64)


@dataclass
class ModelView:
    """The model seen by the camera, what every edge set is found in.

    Attributes
    ----------
    position : (H, W, 3) float32
        Hit position, world ENU metres; NaN on sky.
    normal : (H, W, 3) float64
        Unit normal facing the camera; 0 on sky.
    depth : (H, W) float32
        Metres; inf on sky.
    surface : (H, W) bool
    """

    position: NDArray[np.float32]
    normal: NDArray[np.float64]
    depth: NDArray[np.float32]
    surface: NDArray[np.bool_]


def model_view(caster: RayCaster, camera: Camera) -> ModelView:
    """The camera's pixel rays cast into the model."""
    pos, nrm, depth = cast_view(caster, camera.position, camera_rays(camera))
    surface = np.isfinite(depth)
    return ModelView(pos, np.nan_to_num(nrm.astype(np.float64)), np.where(surface, depth, np.inf), surface)


def _draw(count: int, most: int, rng: np.random.Generator) -> NDArray[np.int64]:
    return np.arange(count) if count <= most else np.sort(rng.choice(count, most, replace=False))


def static_edges(caster: RayCaster, camera: Camera, view: ModelView, rng: np.random.Generator) -> Edges:
    """The model's silhouettes, depth steps and creases seen by ``camera`` (its :func:`model_view`)."""
    n, d, surface = view.normal, view.depth, view.surface

    def edge(a: tuple, b: tuple) -> NDArray[np.bool_]:
        both = surface[a] & surface[b]
        with np.errstate(invalid="ignore"):
            jump = np.abs(d[a] - d[b]) > DEPTH_STEP * np.minimum(d[a], d[b])
        crease = np.einsum("...k,...k->...", n[a], n[b]) < CREASE_COS
        return (surface[a] != surface[b]) | (both & (jump | crease))

    rows, cols, step = _pairs(edge((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                              edge((slice(0, -1), slice(None)), (slice(1, None), slice(None))))
    keep = _draw(len(rows), MAX_EDGE_POINTS, rng)
    rows, cols, step = rows[keep], cols[keep], step[keep]
    r2, c2 = rows + step, cols + (1 - step)
    swap = d[r2, c2] < d[rows, cols]          # pixel a: the nearer surface (the edge's 3D point is on it)
    a = (np.where(swap, r2, rows), np.where(swap, c2, cols))
    b = (np.where(swap, rows, r2), np.where(swap, cols, c2))
    da, db, na, nb = d[a], d[b], n[a], n[b]
    same_depth = np.isfinite(db) & (np.abs(da - db) <= DEPTH_STEP * da)     # a crease

    def side(_pos, nrm, depth):
        q = np.nan_to_num(nrm.astype(np.float64))
        facing = np.einsum("nk,nk->n", q, na) >= np.einsum("nk,nk->n", q, nb)
        with np.errstate(invalid="ignore"):
            near = np.abs(depth - da) <= np.abs(depth - db)
        return np.isfinite(depth) & np.where(same_depth, facing, near)

    points = _bisect(caster, camera, a, b, side)
    far = d[surface].max() if surface.any() else 1.0
    feature = np.concatenate([surface[..., None] * 2.0, np.log(np.where(surface, d, far))[..., None], n * 1.5],
                             axis=-1)
    normals = _structure_normals(feature, rows, cols, step)
    ok = np.all(np.isfinite(points), axis=1)
    return Edges(points[ok], normals[ok])


def shadow_edges(caster: RayCaster, camera: Camera, view: ModelView, sun_dir: NDArray,
                 rng: np.random.Generator) -> Edges:
    """The edges of the sun's shadows on the model seen by ``camera`` (its :func:`model_view`; ``sun_dir``:
    unit, towards the sun), where they cross one surface (a shadow along a crease or silhouette is a
    static edge already)."""
    pos, n, d, surface = view.position, view.normal, view.depth, view.surface
    lit = np.zeros(surface.shape, bool)
    lit[surface] = sun_visibility(caster, pos[surface].astype(np.float64), n[surface], sun_dir) > tol.sunlit

    def edge(a: tuple, b: tuple) -> NDArray[np.bool_]:
        with np.errstate(invalid="ignore"):
            one = np.abs(d[a] - d[b]) <= DEPTH_STEP * np.minimum(d[a], d[b])
        flat = np.einsum("...k,...k->...", n[a], n[b]) >= CREASE_COS
        return surface[a] & surface[b] & one & flat & (lit[a] != lit[b])

    rows, cols, step = _pairs(edge((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                              edge((slice(0, -1), slice(None)), (slice(1, None), slice(None))))
    keep = _draw(len(rows), MAX_SHADOW_POINTS, rng)
    rows, cols, step = rows[keep], cols[keep], step[keep]
    a, b = (rows, cols), (rows + step, cols + (1 - step))
    a_lit = lit[a]

    def side(p, nrm, depth):
        hit = np.isfinite(depth)
        out = np.zeros(len(depth), bool)
        s = sun_visibility(caster, np.nan_to_num(p[hit].astype(np.float64)),
                           np.nan_to_num(nrm[hit].astype(np.float64)), sun_dir) > tol.sunlit
        out[hit] = s == a_lit[hit]
        return out

    points = _bisect(caster, camera, a, b, side)
    normals = _structure_normals(lit.astype(np.float32) * 2.0, rows, cols, step)
    ok = np.all(np.isfinite(points), axis=1)
    return Edges(points[ok], normals[ok])


# ---------------------------------------------------------------- the frames' steps


@dataclass
class FrameSteps:
    """One frame's step image at one smoothing: the gradient of its smoothed log luminance, (H, W) each,
    scaled so that frames weigh alike, and where the frame's content lies against the first frame's
    (:meth:`sunlit.stabilize.Registration.affine`: the first frame's pixel ``p`` is at ``motion @ (p, 1)``)."""

    gx: NDArray[np.float32]
    gy: NDArray[np.float32]
    motion: NDArray[np.float64]


def frame_steps(codes: NDArray, sigma_px: float, motion: NDArray) -> FrameSteps:
    """The :class:`FrameSteps` of a frame's code values (H, W, 3)."""
    import cv2

    luma = cv2.cvtColor(np.ascontiguousarray(codes, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    log = cv2.GaussianBlur(np.log(np.maximum(luma, np.float32(1.0 / 255.0))), (0, 0), sigma_px)
    gx = cv2.Sobel(log, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(log, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    scale = np.float32(np.percentile(np.hypot(gx, gy), 90) + tol.min_structure_scale)
    return FrameSteps(gx / scale, gy / scale, np.asarray(motion, np.float64))


def edge_offsets(steps: list[FrameSteps], uv: NDArray, normals: NDArray, reach_px: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Where each edge point's step is along its normal, summed over ``steps``' frames.

    Parameters
    ----------
    uv : (N, 2) float
        The points' projections in the first frame's view (continuous pixels).
    normals : (N, 2) float
        Unit edge normals.

    Returns
    -------
    offset : (N,) float64
        Pixels along the normal to the strongest step within ``reach_px`` (sub-pixel: a parabola through
        the peak); NaN where none stands out (:data:`MIN_PEAK_CONTRAST`).
    strength : (N,) float64
        The peak's height over the profile's median.
    """
    import cv2

    s = np.arange(-reach_px - CONTEXT_PX, reach_px + CONTEXT_PX + 1e-9, SEARCH_STEP_PX)
    profile = np.zeros((len(uv), len(s)), np.float32)
    px = uv[:, 0, None] + s[None] * normals[:, 0, None] - 0.5        # pixel centres at integers
    py = uv[:, 1, None] + s[None] * normals[:, 1, None] - 0.5
    for f in steps:
        (a, b, tx), (c, d, ty) = f.motion
        x = (a * px + b * py + tx).astype(np.float32)
        y = (c * px + d * py + ty).astype(np.float32)
        gx = cv2.remap(f.gx, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        gy = cv2.remap(f.gy, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        profile += np.abs(gx * normals[:, 0, None].astype(np.float32) + gy * normals[:, 1, None].astype(np.float32))
    median = np.median(profile, axis=1).astype(np.float64) + tol.tiny    # the profile's context included
    search = np.abs(s) <= reach_px + 1e-9
    k = np.argmax(np.where(search[None], profile, -np.inf), axis=1)
    rows = np.arange(len(uv))
    peak = profile[rows, k].astype(np.float64)
    inner = np.abs(s[k]) < reach_px - 1e-9
    kc = np.clip(k, 1, len(s) - 2)
    left, mid, right = (profile[rows, kc + j].astype(np.float64) for j in (-1, 0, 1))
    curve = left - 2.0 * mid + right
    frac = np.where(curve < -tol.tiny, 0.5 * (left - right) / np.where(curve < -tol.tiny, curve, -1.0), 0.0)
    offset = s[k] + np.clip(frac, -0.5, 0.5) * SEARCH_STEP_PX
    strength = peak / median
    offset[~inner | (strength < MIN_PEAK_CONTRAST)] = np.nan
    return offset, strength


# ---------------------------------------------------------------- the pose


def _moved(camera: Camera, params: NDArray) -> Camera:
    """``camera`` turned by the rotation vector ``params[:3]`` (its own axes, radians) and moved by
    ``params[3:]`` (world metres)."""
    turn = Rotation.from_rotvec(params[:3]).as_matrix()
    return replace(camera, rotation=camera.rotation @ turn, position=camera.position + params[3:])


def _jacobian(camera: Camera, params: NDArray, points: NDArray) -> NDArray[np.float64]:
    """d(u, v)/d(params) of ``points`` (N, 3): (N, 2, 6), by central differences."""
    out = np.empty((len(points), 2, 6))
    for j, h in enumerate((1e-5,) * 3 + (1e-4,) * 3):
        e = np.zeros(6)
        e[j] = h
        up, vp, _ = project(_moved(camera, params + e), points)
        um, vm, _ = project(_moved(camera, params - e), points)
        out[:, 0, j], out[:, 1, j] = (up - um) / (2 * h), (vp - vm) / (2 * h)
    return out


@dataclass
class _Fit:
    params: NDArray[np.float64]
    covariance: NDArray[np.float64]
    residual_px: float
    inliers: int


def _solve(camera: Camera, params: NDArray, edges: list[tuple[Edges, list[FrameSteps]]], reach_px: float,
           prior: NDArray) -> _Fit:
    """One robust Gauss-Newton step: every edge point's offset to its step, then the pose update that
    best explains them (Tukey's biweight on the offsets, the position held to the survey by ``prior``,
    the (6, 6) information of the position's prior)."""
    rows_j, rows_r = [], []
    moved = _moved(camera, params)
    for e, steps in edges:
        if not len(e) or not steps:
            continue
        u, v, depth = project(moved, e.points)
        ok = (depth > 0) & (u > 1) & (v > 1) & (u < camera.width - 1) & (v < camera.height - 1)
        offset, _ = edge_offsets(steps, np.stack([u[ok], v[ok]], axis=1), e.normals[ok], reach_px)
        found = np.isfinite(offset)
        jac = _jacobian(camera, params, e.points[ok][found])
        rows_j.append(np.einsum("nk,nkj->nj", e.normals[ok][found], jac))
        rows_r.append(offset[found])
    jac = np.concatenate(rows_j) if rows_j else np.zeros((0, 6))
    res = np.concatenate(rows_r) if rows_r else np.zeros(0)
    if len(res) < MIN_EDGE_POINTS:
        return _Fit(params, np.full((6, 6), np.inf), np.inf, len(res))
    scale = max(MIN_SCALE_PX, 1.4826 * float(np.median(np.abs(res - np.median(res)))))
    w = np.clip(1.0 - (res / (TUKEY_C * scale)) ** 2, 0.0, None) ** 2
    info = jac.T @ (w[:, None] * jac) + prior * scale ** 2
    grad = jac.T @ (w * res) - prior @ params * scale ** 2
    delta = np.linalg.solve(info, grad)
    inlier = w > 0
    rms = float(np.sqrt(np.sum(w * res ** 2) / max(np.sum(w), tol.tiny)))
    cov = np.linalg.inv(info) * rms ** 2
    return _Fit(params + delta, cov, rms, int(inlier.sum()))


def refine_pose(frames: list[tuple[NDArray, NDArray]], caster: RayCaster, camera: Camera, *,
                seed: int = 0, position_prior_m: float = POSITION_PRIOR_M) -> PoseCorrection:
    """The pose that puts the model's edges on the frames' steps (see the module's text).

    Parameters
    ----------
    frames : list of ((H, W, 3) float, (3,) float)
        Frames' code values and the sun at each frame's time (unit, towards the sun, ENU); the first is
        the reference view (the others are registered to it by their shift and roll).
    camera : Camera
        The surveyed (or calibrated) camera.
    position_prior_m : float
        One standard deviation of the survey's position; 0 keeps the position.

    Raises
    ------
    PoseNotFound
        Too few edge points find a step in the frames, or they do not agree on a pose.
    """
    from .stabilize import Stabilizer

    rng = np.random.default_rng(seed)
    reference = Stabilizer(frames[0][0])
    motions = [np.eye(2, 3)] + [reference.register(codes).affine() for codes, _ in frames[1:]]
    view = model_view(caster, camera)
    static = static_edges(caster, camera, view, rng)
    shadows = [shadow_edges(caster, camera, view, sun, rng) for _, sun in frames]
    steps = {sigma: [frame_steps(codes, sigma, motion) for (codes, _), motion in zip(frames, motions)]
             for sigma, _ in LEVELS}
    sets = {sigma: [(static, s)] + [(e, [f]) for e, f in zip(shadows, s)] for sigma, s in steps.items()}
    turned = _register(camera, sets, np.eye(3) * ROTATION_ONLY, len(static), shadows)
    position_refined = False
    if position_prior_m > 0:
        moved = _register(camera, sets, np.eye(3) / position_prior_m ** 2, len(static), shadows)
        # the position moves only where the frames need it: a rotation explains a survey's error at a
        # distance, and edge offsets that share a bias (texture beside an edge, JPEG) pull a free position
        if moved[1].residual_px < (1.0 - POSITION_GAIN) * turned[1].residual_px:
            turned, position_refined = moved, True
    params, fit = turned
    if not position_refined:
        params[3:] = 0.0
        fit.covariance[3:, :] = fit.covariance[:, 3:] = 0.0
    lift = edge_lift(_moved(camera, params), static, steps[LEVELS[-1][0]], LEVELS[-1][1])
    if lift < MIN_EDGE_LIFT:
        raise PoseNotFound(f"the frames show no more of a step at the model's edges than beside them (the "
                           f"steps' height at the {len(static)} static edge points is {lift:.2f} times that "
                           f"{OFF_EDGE_PX:g} px away, at least {MIN_EDGE_LIFT} is needed): is this the site's "
                           "model, seen from about this pose?")
    if fit.residual_px > MAX_RESIDUAL_PX or fit.inliers < MIN_EDGE_POINTS:
        raise PoseNotFound(f"the model's edges do not agree on one pose: {fit.inliers} edge points find a step, "
                           f"{fit.residual_px:.2f} px RMS from it (at most {MAX_RESIDUAL_PX} px)")
    return _correction(camera, params, fit, len(frames), lift)


def edge_lift(camera: Camera, edges: Edges, steps: list[FrameSteps], reach_px: float) -> float:
    """How much stronger the frames' steps are at the model's edges than :data:`OFF_EDGE_PX` beside them:
    the median peak strength (:func:`edge_offsets`) on the edges over that off them (about 1 for frames
    that have nothing to do with the model)."""
    u, v, depth = project(camera, edges.points)
    ok = (depth > 0) & (u > 0) & (v > 0) & (u < camera.width) & (v < camera.height)
    uv, normals = np.stack([u[ok], v[ok]], axis=1), edges.normals[ok]
    if not len(uv):
        return 0.0
    _, on = edge_offsets(steps, uv, normals, reach_px)
    _, left = edge_offsets(steps, uv - OFF_EDGE_PX * normals, normals, reach_px)
    _, right = edge_offsets(steps, uv + OFF_EDGE_PX * normals, normals, reach_px)
    return float(np.median(on) / max(float(np.median(np.r_[left, right])), tol.tiny))


def _register(camera: Camera, sets: dict, position_information: NDArray, n_static: int,
              shadows: list[Edges]) -> tuple[NDArray[np.float64], _Fit]:
    """Coarse to fine Gauss-Newton (:data:`LEVELS`) from the surveyed pose: the pose parameters and the
    fit at the finest level. ``position_information``: (3, 3) the position prior's, 1/m^2."""
    prior = np.zeros((6, 6))
    prior[3:, 3:] = position_information
    params = np.zeros(6)
    for sigma, reach in LEVELS:
        for _ in range(ITERATIONS):
            fit = _solve(camera, params, sets[sigma], reach, prior)
            if not np.isfinite(fit.residual_px):
                raise PoseNotFound(f"only {fit.inliers} of the model's {n_static} static and "
                                   f"{sum(len(e) for e in shadows)} shadow edge points find a step in the "
                                   f"frames within {reach:g} px (at least {MIN_EDGE_POINTS} are needed)")
            converged = np.abs(fit.params - params).max() < 1e-6
            params = fit.params
            if converged:
                break
    sigma, reach = LEVELS[-1]
    return params, _solve(camera, params, sets[sigma], reach, prior)


def _correction(camera: Camera, params: NDArray, fit: _Fit, n_frames: int, lift: float) -> PoseCorrection:
    """The :class:`PoseCorrection` of the converged ``params`` and its covariance."""
    moved = _moved(camera, params)
    rotvec = np.degrees(params[:3])
    centre_ray = pixel_rays(camera, camera.cx, camera.cy)
    far = camera.position + 1000.0 * centre_ray
    u, v, _ = project(moved, far[None])
    corners = np.array([[0.0, 0.0], [camera.width, 0.0], [0.0, camera.height], [camera.width, camera.height],
                        [camera.cx, camera.cy]])
    # where the image's corners and centre land, at 20 m (a typical object's distance), and their spread
    points = camera.position + 20.0 * pixel_rays(camera, corners[:, 0], corners[:, 1])
    jac = _jacobian(camera, params, points)
    spread = np.einsum("nij,jk,nik->ni", jac, fit.covariance, jac)
    return PoseCorrection(
        camera=moved, angle_deg=float(np.linalg.norm(rotvec)), rotation_camera_deg=rotvec, shift_m=params[3:].copy(),
        shift_px=np.array([camera.cx - float(u[0]), camera.cy - float(v[0])]),
        roll_deg=float(rotvec[2]), residual_px=fit.residual_px, edge_points=fit.inliers,
        uncertainty_deg=float(np.degrees(np.sqrt(np.max(np.diag(fit.covariance)[:3])))),
        uncertainty_m=np.sqrt(np.diag(fit.covariance)[3:]),
        uncertainty_px=float(np.sqrt(np.max(spread.sum(axis=1)))), frames=n_frames, edge_lift=lift)
