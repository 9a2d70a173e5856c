"""The camera's pose (and field of view, and radial distortion) from 2D-3D point pairs (SPEC §13).

A user clicks points in a frame and finds the same points on the site's
model: a corner of a building, the foot of a lamp post. From six or more such
pairs this module finds where the camera stands and where it looks:

1. a global pose that needs no starting guess, by RANSAC over minimal sets
   (OpenCV's SQPnP, which handles planar and non-planar points alike), the
   field of view scanned over a range when it is fitted;
2. one joint least-squares refinement (pose, focal length, ``k1, k2``) of
   the inliers, with a robust loss, then the pairs re-classified by their
   residual and the refinement repeated once.

Around the fit, what a user needs to make and trust one: the points to click
(:func:`suggest_corners`, drawn by :func:`suggestion_image`), the clicks moved
onto the frame's corners (:func:`snap_pixels`), and what the calibration does
not know: its uncertainty carried to the objects' footprints and the image's
corners (:func:`reprojection_sd`) and the pairs' coverage (:func:`coverage_warnings`).

Pixels follow SPEC §3: pixel ``(u, v)`` has its centre at ``(u+0.5, v+0.5)``
(OpenCV puts it at ``(u, v)``: coordinates are shifted by half a pixel on the
way in and out).

References
----------
Fischler, M., Bolles, R. (1981). Random sample consensus. CACM 24(6).
Terzakis, G., Lourakis, M. (2020). A consistently fast and globally optimal
solution to the perspective-n-point problem. ECCV.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .conventions import Camera, make_camera, pixel_rays, project
from .geometry import RayCaster, visible_from
from .io.meshes import Mesh
from .scene import SceneObject, camera_intrinsics, read_scene_file
from .validate import InputError

MIN_PAIRS = 6
OUTLIER_PX = 4.0           # a pair further than this from its reprojection (pixels) is an outlier ...
OUTLIER_RMS = 3.0          # ... or further than this many times the inliers' RMS, whichever is larger
RANSAC_ITERATIONS = 2000
FOV_SCAN_DEG = np.arange(20.0, 121.0, 4.0)   # horizontal fields of view tried when fitting the fov
DISTORTION_MIN_PAIRS = 20  # radial distortion k1, k2 is fitted only from at least this many inliers
MIN_SPREAD_PX = 0.05       # the pairs must spread over more than this fraction of the image's diagonal
DEGENERATE_COND = 1000.0   # a refinement whose unit-column Jacobian is this ill-conditioned is under-determined
                           # (measured: 3-14 on sound pairs, 4600 for coplanar points face-on with the fov free)
ADVICE_SD_PX = 0.5         # an object known to worse than this (1 sd, pixels) is told what would pin it down
MIN_COVERAGE = 0.25        # the inliers' convex hull covering less of the image than this: a warning
DEPTH_MARGIN = 0.2         # an object nearer or farther than the pairs by more than this fraction of theirs: a warning
SNAP_RADIUS_PX = 3.0       # a picked pixel moves onto a corner of the first frame only when it is nearer than this
SNAP_SEARCH_PX = 2         # that corner: the strongest corner response this close to the pick, then refined ...
SNAP_WINDOW_PX = 3         # ... by cornerSubPix in a (2*this+1)^2 window. Starting from the response's peak makes the
                           # snap the image's, not the pick's: picks 1 px off the fixtures' clean corners come back to
                           # within 0.3 px; passed straight to cornerSubPix, half of them did not
SNAP_MIN_CONTRAST = 0.1    # a clear corner: as strong as a sharp right-angled one between code values this far apart
SNAP_MIN_RESPONSE = SNAP_MIN_CONTRAST ** 2 / 4.0   # its Shi-Tomasi response (OpenCV's minimum eigenvalue over a 3x3
                           # block of 3x3 Sobel gradients is c^2/4 at a sharp corner of contrast c)
CORNER_MERGE_M = 1e-5      # mesh vertices this close are one point (meshes split their vertices at sharp edges)
CORNER_EIGEN_RATIO = 0.1   # faces at a point differ clearly where their normals' tensor has a second eigenvalue over
                           # this fraction of its first (two equal faces 35 degrees apart)
SUGGEST_CORNERS = 40       # model corners --suggest offers at most
SUGGEST_MARGIN_PX = 4      # none nearer the image's edge than this (pixels) ...
SUGGEST_GAP_PX = 8         # ... nor this near one already taken (their numbers would overlap)
SUGGEST_DEPTH_WEIGHT = 0.5  # spreading them: a doubling of the distance counts as this fraction of the image diagonal
SUGGEST_GRID_PX = 20       # the drawing's pixel grid (image pixels)
SUGGEST_MIN_WIDTH = 1280   # the drawing enlarges the frame by a whole factor to at least this width
SUGGEST_LABEL_GAP = 40     # grid labels at least this far apart in the drawing (its pixels)
SUGGEST_BORDER = 40        # the drawing's white border holding the grid labels (its pixels)
IMAGE_POINTS = ("top-left", "top-right", "bottom-left", "bottom-right", "centre")


@dataclass
class Pairs:
    """2D-3D point pairs of a calibration.

    Attributes
    ----------
    uv : (N, 2) float64
        Pixel coordinates, SPEC §3 (pixel centres at +0.5).
    xyz : (N, 3) float64
        World points, ENU metres.
    rows : (N,) int
        The pairs' 0-based data rows in the CSV (what ``inliers`` and ``outliers`` name; rows left
        without a pixel are skipped, not renumbered).
    """

    uv: NDArray[np.float64]
    xyz: NDArray[np.float64]
    rows: NDArray[np.int64]


@dataclass
class Calibration:
    """A calibrated camera and how well the pairs support it.

    Attributes
    ----------
    camera : Camera
        The refined camera (the scene's intrinsics unless fitted).
    look_at, up : (3,) float64
        A ``look_at`` point on the optical axis (at the inliers' mean distance) and the
        ``up`` that gives the camera's roll, for ``scene.toml``.
    rms_px : float
        Root-mean-square reprojection error of the inliers, pixels.
    inliers, outliers : list of int
        CSV data rows.
    params : (P,) float64
        The refinement's unknowns at the solution: OpenCV's world-to-camera ``rvec, tvec``, then the
        focal length ``fx`` (``"fov"`` fitted) and ``k1, k2`` (``"k1k2"``).
    covariance : (P, P) float64
        Their Gauss-Newton covariance (the inliers' RMS as the pixel noise): what
        :func:`reprojection_sd` carries to points of the scene.
    fitted : tuple of str
        What was fitted besides the pose (``"fov"``, ``"k1k2"``).
    position_sd_m, fov_sd_deg : float
        One standard deviation of the position (its least certain axis) and of the field of view
        (0 when not fitted), from the refinement's Jacobian and the inliers' RMS.
    """

    camera: Camera
    look_at: NDArray[np.float64]
    up: NDArray[np.float64]
    rms_px: float
    inliers: list[int]
    outliers: list[int]
    params: NDArray[np.float64]
    covariance: NDArray[np.float64]
    fitted: tuple[str, ...] = ()
    position_sd_m: float = float("nan")
    fov_sd_deg: float = 0.0

    @property
    def fov_deg(self) -> float:
        """The horizontal field of view, ``2 atan((W/2) / fx)``, degrees."""
        return float(np.degrees(2.0 * np.arctan(self.camera.width / 2.0 / self.camera.fx)))

    def record(self) -> dict[str, Any]:
        """The object ``sunlit calibrate --json`` prints (SPEC §13)."""
        out = {"position": self.camera.position.tolist(), "look_at": self.look_at.tolist(), "up": self.up.tolist(),
               "fov_deg": self.fov_deg, "rms_px": self.rms_px, "inliers": self.inliers, "outliers": self.outliers,
               "position_sd_m": self.position_sd_m, "fov_sd_deg": self.fov_sd_deg}
        if "k1k2" in self.fitted:
            out["k1"], out["k2"] = float(self.camera.distortion[0]), float(self.camera.distortion[1])
        return out


def read_pairs(path: Path, camera: Camera) -> Pairs:
    """The pairs of a CSV with columns ``u,v,x,y,z`` (a header row, any column order), checked.

    Other columns are ignored, and so are rows whose ``u`` or ``v`` is empty: the file
    ``sunlit calibrate --suggest`` writes (``id,x,y,z,u_guess,v_guess,u,v``) is read as the
    pixels are filled in.

    Raises
    ------
    InputError
        (file, ``points``) on a missing column, a value that is not a finite number, a pixel
        outside the image, fewer than 6 pairs, or pairs that cannot fix a pose (collinear in
        the world, or bunched in one spot of the image).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "points", "file not found")
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.DictReader(f)
        names, table = set(reader.fieldnames or ()), list(reader)
    missing = [c for c in ("u", "v", "x", "y", "z") if c not in names]
    if missing:
        raise InputError(path, "points", f"missing column(s) {', '.join(missing)}: expected u,v,x,y,z")
    picked = [i for i, row in enumerate(table) if (row["u"] or "").strip() and (row["v"] or "").strip()]
    values = np.empty((len(picked), 5))
    for k, i in enumerate(picked):
        for j, c in enumerate("uvxyz"):
            try:
                values[k, j] = float(table[i][c])
            except (TypeError, ValueError):
                raise InputError(path, "points", f"row {i}: {c} = {table[i][c]!r} is not a number") from None
    if not np.all(np.isfinite(values)):
        raise InputError(path, "points", f"row {picked[int(np.argmax(~np.isfinite(values).all(axis=1)))]}: "
                         "not finite")
    pairs = Pairs(values[:, :2], values[:, 2:], np.array(picked, dtype=np.int64))
    unpicked = len(table) - len(picked)
    check_pairs(pairs, camera, path, note=f" ({unpicked} row(s) with u or v empty skipped)" if unpicked else "")
    return pairs


def check_pairs(pairs: Pairs, camera: Camera, path: Path, *, note: str = "") -> None:
    """The checks of :func:`read_pairs` (``note``: what its count message adds)."""
    n = len(pairs.uv)
    if n < MIN_PAIRS:
        raise InputError(path, "points", f"{n} pair(s){note}: at least {MIN_PAIRS} are needed to fix a camera")
    outside = np.flatnonzero((pairs.uv[:, 0] < 0) | (pairs.uv[:, 0] > camera.width) |
                             (pairs.uv[:, 1] < 0) | (pairs.uv[:, 1] > camera.height))
    if len(outside):
        k = int(outside[0])
        raise InputError(path, "points", f"row {pairs.rows[k]}: pixel ({pairs.uv[k, 0]:g}, {pairs.uv[k, 1]:g}) is "
                         f"outside the {camera.width}x{camera.height} image (is the CSV for another camera size?)")
    world = np.linalg.svd(pairs.xyz - pairs.xyz.mean(axis=0), compute_uv=False)
    if world[1] <= 1e-6 * max(world[0], 1e-12):
        raise InputError(path, "points", "the world points lie on one line: a camera cannot be fixed from them")
    image = np.linalg.svd(pairs.uv - pairs.uv.mean(axis=0), compute_uv=False)
    diagonal = float(np.hypot(camera.width, camera.height))
    if image[1] / np.sqrt(n) <= MIN_SPREAD_PX * diagonal:
        raise InputError(path, "points", "the pixels lie on (or near) one line or in one spot of the image: "
                         "click points spread over the frame")


# ---------------------------------------------------------------- the fit


def _intrinsics(camera: Camera, fx: float) -> NDArray[np.float64]:
    """OpenCV's camera matrix for focal length ``fx`` (the scene's aspect ``fy/fx``), its principal
    point moved to OpenCV's pixel-centre convention."""
    return np.array([[fx, 0.0, camera.cx - 0.5], [0.0, fx * camera.fy / camera.fx, camera.cy - 0.5], [0.0, 0.0, 1.0]])


def _ransac(camera: Camera, pairs: Pairs, fx: float, threshold: float) -> tuple[NDArray, NDArray, NDArray] | None:
    """(rvec, tvec, inlier mask) of OpenCV's world-to-camera pose by RANSAC with SQPnP, or None."""
    import cv2   # heavy: only calibration needs it here

    ok, rvec, tvec, inl = cv2.solvePnPRansac(pairs.xyz, pairs.uv - 0.5, _intrinsics(camera, fx),
                                             camera.distortion, iterationsCount=RANSAC_ITERATIONS,
                                             reprojectionError=threshold, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < MIN_PAIRS:
        return None
    mask = np.zeros(len(pairs.uv), bool)
    mask[inl.ravel()] = True
    return rvec.ravel(), tvec.ravel(), mask


def _camera_of(camera: Camera, params: NDArray, fitted: tuple[str, ...]) -> Camera:
    """The sunlit camera of refinement parameters: rvec, tvec (OpenCV world-to-camera), then the
    focal length (``"fov"``) and ``k1, k2`` (``"k1k2"``)."""
    r = Rotation.from_rotvec(params[:3]).as_matrix()
    position = -r.T @ params[3:6]
    k = 6
    fx, fy = camera.fx, camera.fy
    if "fov" in fitted:
        fx, fy = params[k], params[k] * camera.fy / camera.fx
        k += 1
    distortion = camera.distortion.copy()
    if "k1k2" in fitted:
        distortion[:2] = params[k:k + 2]
    return replace(camera, fx=float(fx), fy=float(fy), position=position, rotation=r.T, distortion=distortion)


def _residuals(camera: Camera, pairs: Pairs, params: NDArray, fitted: tuple[str, ...]) -> NDArray:
    u, v, depth = project(_camera_of(camera, params, fitted), pairs.xyz)
    res = np.stack([u - pairs.uv[:, 0], v - pairs.uv[:, 1]], axis=1)
    return np.where(depth[:, None] > 0, res, 1e3).ravel()          # a point behind the camera is far off


def _refine(camera: Camera, pairs: Pairs, params: NDArray, fitted: tuple[str, ...], inliers: NDArray,
            path: Path) -> NDArray:
    """The joint least-squares refinement over the inliers (robust: a soft L1 loss at 1 px)."""
    sub = Pairs(pairs.uv[inliers], pairs.xyz[inliers], pairs.rows[inliers])
    fit = least_squares(lambda p: _residuals(camera, sub, p, fitted), params, loss="soft_l1", f_scale=1.0,
                        x_scale="jac", max_nfev=200)
    jac = fit.jac / np.maximum(np.linalg.norm(fit.jac, axis=0), 1e-300)     # scale-free: unit columns
    sv = np.linalg.svd(jac, compute_uv=False)
    if sv[-1] <= sv[0] / DEGENERATE_COND:
        raise InputError(path, "points", "the pairs do not fix every unknown (degenerate: e.g. coplanar points "
                         "seen face-on while fitting the field of view); add pairs off that plane or drop --fit-fov")
    return fit.x


def _steps(params: NDArray) -> NDArray:
    """Finite-difference steps of the refinement's unknowns."""
    return np.maximum(np.abs(params), 1.0) * 1e-6


def _covariance(camera: Camera, pairs: Pairs, params: NDArray, fitted: tuple[str, ...], inliers: NDArray,
                rms: float) -> NDArray:
    """The Gauss-Newton covariance of the unknowns at the solution, from the inliers' Jacobian (finite
    differences) and their RMS as the pixel noise."""
    sub = Pairs(pairs.uv[inliers], pairs.xyz[inliers], pairs.rows[inliers])
    steps = _steps(params)
    base = _residuals(camera, sub, params, fitted)
    jac = np.stack([(_residuals(camera, sub, params + np.eye(len(params))[k] * steps[k], fitted) - base) / steps[k]
                    for k in range(len(params))], axis=1)
    return max(rms, 0.1) ** 2 * np.linalg.pinv(jac.T @ jac)


def _uncertainty(camera: Camera, params: NDArray, fitted: tuple[str, ...], cov: NDArray) -> tuple[float, float]:
    """One standard deviation of the position (metres, the largest axis) and of the horizontal field of
    view (degrees) under the covariance ``cov`` of the unknowns."""
    steps = _steps(params)
    here = _camera_of(camera, params, fitted).position
    pos = np.stack([(_camera_of(camera, params + np.eye(len(params))[k] * steps[k], fitted).position - here)
                    / steps[k] for k in range(len(params))], axis=1)
    position_sd = float(np.sqrt(np.max(np.diag(pos @ cov @ pos.T))))
    fov_sd = 0.0
    if "fov" in fitted:
        half = camera.width / 2.0
        f = params[6]
        fov_sd = float(np.degrees(2.0 * half / (f * f + half * half) * np.sqrt(cov[6, 6])))
    return position_sd, fov_sd


def _classify(camera: Camera, pairs: Pairs, params: NDArray, fitted: tuple[str, ...]) -> tuple[NDArray, float]:
    """Inliers by reprojection error, and their RMS."""
    err = np.hypot(*_residuals(camera, pairs, params, fitted).reshape(-1, 2).T)
    inl = err <= OUTLIER_PX
    rms = float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else float("inf")
    inl = err <= max(OUTLIER_PX, OUTLIER_RMS * rms)
    return inl, float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else float("inf")


def _start(camera: Camera, pairs: Pairs, fit_fov: bool) -> tuple[NDArray, NDArray, NDArray, float] | None:
    """The RANSAC pose at the scene's focal length, or (fitting it) at the best of a scan of fields of view:
    (rvec, tvec, inlier mask, fx)."""
    candidates = [camera.fx]
    if fit_fov:
        candidates += [camera.width / 2.0 / np.tan(np.radians(f) / 2.0) for f in FOV_SCAN_DEG]
    best = None
    for fx in candidates:
        got = _ransac(camera, pairs, fx, OUTLIER_PX)
        if got is None:
            continue
        rvec, tvec, mask = got
        params = np.concatenate([rvec, tvec, [fx]])
        err = np.hypot(*_residuals(camera, pairs, params, ("fov",)).reshape(-1, 2).T)[mask]
        score = (int(mask.sum()), -float(np.sqrt(np.mean(err ** 2))))
        if best is None or score > best[0]:
            best = (score, rvec, tvec, mask, fx)
    if best is None:
        return None
    return best[1], best[2], best[3], best[4]


def calibrate(camera: Camera, pairs: Pairs, *, fit_fov: bool = False, fit_distortion: bool = False,
              path: Path | None = None) -> Calibration:
    """The camera from 2D-3D pairs (SPEC §13): RANSAC, then a joint refinement of the inliers.

    Parameters
    ----------
    camera : Camera
        The scene's camera: its size and intrinsics (the focal length is the start when
        ``fit_fov``); its pose is not used.
    pairs : Pairs
    fit_fov : bool
        Fit the focal length too (``fx`` and ``fy`` at the scene's aspect, principal point kept).
    fit_distortion : bool
        Fit the radial distortion ``k1, k2`` too (needs at least 20 inlier pairs).
    path : Path, optional
        The pairs' file, for the errors.

    Raises
    ------
    InputError
        When no pose explains six or more pairs, or the pairs leave an unknown undetermined.
    """
    path = path or Path("points.csv")
    start = _start(camera, pairs, fit_fov)
    if start is None:
        raise InputError(path, "points", f"no camera pose explains {MIN_PAIRS} or more of the pairs within "
                         f"{OUTLIER_PX:g} px (check that u, v are pixels of this camera's frames and x, y, z the "
                         "model's ENU metres)")
    rvec, tvec, inliers, fx = start
    fitted = ("fov",) if fit_fov else ()
    params = np.concatenate([rvec, tvec, [fx] if fit_fov else []])
    for _ in range(2):
        params = _refine(camera, pairs, params, fitted, inliers, path)
        inliers, rms = _classify(camera, pairs, params, fitted)
    if fit_distortion:
        if inliers.sum() < DISTORTION_MIN_PAIRS:
            raise InputError(path, "points", f"{int(inliers.sum())} inlier pairs: fitting k1, k2 needs at least "
                             f"{DISTORTION_MIN_PAIRS}, spread to the image's corners")
        fitted += ("k1k2",)
        params = _refine(camera, pairs, np.concatenate([params, camera.distortion[:2]]), fitted, inliers, path)
        inliers, rms = _classify(camera, pairs, params, fitted)
    if inliers.sum() < MIN_PAIRS:
        raise InputError(path, "points", f"only {int(inliers.sum())} pairs agree with the refined camera within "
                         f"{OUTLIER_PX:g} px: at least {MIN_PAIRS} are needed (check the pairs)")
    cam = _camera_of(camera, params, fitted)
    distance = float(np.mean(np.linalg.norm(pairs.xyz[inliers] - cam.position, axis=1)))
    look_at = cam.position + cam.rotation[:, 2] * distance
    cov = _covariance(camera, pairs, params, fitted, inliers, rms)
    position_sd, fov_sd = _uncertainty(camera, params, fitted, cov)
    return Calibration(cam, look_at, -cam.rotation[:, 1], rms, pairs.rows[inliers].tolist(),
                       pairs.rows[~inliers].tolist(), params, cov, fitted, position_sd, fov_sd)


def scene_camera(scene: Path, *, fit_fov: bool = False) -> tuple[Camera, Path]:
    """The camera a calibration starts from, read from ``scene``'s ``[camera]`` alone: its size, its
    intrinsics and distortion; the pose may be missing (what ``sunlit init`` leaves for calibration).

    Returns the camera (its pose a placeholder) and the scene file.

    Raises
    ------
    InputError
        On a missing file, size, or field of view (``fov_deg`` or ``fx, fy, cx, cy``) when it is not
        fitted.
    """
    f, raw = read_scene_file(scene)
    cam = raw.get("camera")
    if not isinstance(cam, dict):
        raise InputError(f, "camera", "missing [camera] table")
    w, h, intrinsics, dist = camera_intrinsics(cam, f, default_fov_deg=60.0 if fit_fov else None,
                                               missing_hint=", or calibrate with --fit-fov")
    return make_camera(w, h, [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], distortion=dist, **intrinsics), f


def write_pose(scene_file: Path, calib: Calibration) -> None:
    """Put the calibrated pose (and the fitted intrinsics) into ``scene_file``'s ``[camera]``,
    keeping every comment and the rest of the file as it is (tomlkit), atomically."""
    import tomlkit

    from .io.atomic import write_text

    doc = tomlkit.parse(Path(scene_file).read_text(encoding="utf-8"))
    cam = doc["camera"]
    for key, value in (("position", calib.camera.position), ("look_at", calib.look_at), ("up", calib.up)):
        cam[key] = [round(float(x), 6) for x in value]
    if "fov" in calib.fitted:
        if "fx" in cam:                     # intrinsics given: the principal point stays, the focal length moves
            cam["fx"], cam["fy"] = round(calib.camera.fx, 4), round(calib.camera.fy, 4)
        else:
            cam["fov_deg"] = round(calib.fov_deg, 6)
    if "k1k2" in calib.fitted:
        cam["k1"], cam["k2"] = round(float(calib.camera.distortion[0]), 8), round(float(calib.camera.distortion[1]), 8)
    written = {"position", "look_at", "up", "fov_deg", "fx", "fy", "k1", "k2"} & set(cam)
    # sunlit init's commented-out placeholders of the keys now written go
    text = "\n".join(line for line in tomlkit.dumps(doc).split("\n")
                     if not (line.startswith("# ") and "TODO" in line and line[2:].split(" =")[0] in written))
    write_text(Path(scene_file), text)


# ---------------------------------------------------------------- what the pairs leave open


def pair_records(calib: Calibration, pairs: Pairs, snapped_px: NDArray | None = None) -> list[dict[str, Any]]:
    """One record per pair, in the CSV's order: its data ``row``, the pixel fitted (``u``, ``v``: the
    snapped one where it snapped), ``snapped_px`` (how far it moved; None where it did not),
    ``residual_px`` (its reprojection residual under ``calib``; None behind the camera) and ``inlier``."""
    u, v, depth = project(calib.camera, pairs.xyz)
    residual = np.where(depth > 0, np.hypot(u - pairs.uv[:, 0], v - pairs.uv[:, 1]), np.nan)
    moved = np.full(len(pairs.uv), np.nan) if snapped_px is None else snapped_px
    inliers = set(calib.inliers)
    return [{"row": int(row), "u": float(p[0]), "v": float(p[1]),
             "snapped_px": None if np.isnan(m) else float(m),
             "residual_px": None if np.isnan(r) else float(r), "inlier": int(row) in inliers}
            for row, p, m, r in zip(pairs.rows, pairs.uv, moved, residual)]


def reprojection_sd(calib: Calibration, points: NDArray) -> NDArray[np.float64]:
    """One standard deviation (pixels) of where world points project, from the calibration's covariance.

    The projection's Jacobian ``J`` (2 x P) over the refinement's unknowns (the pose, and the focal
    length and ``k1, k2`` where fitted) is taken by finite differences, as :func:`_uncertainty` takes
    the position's; ``J C J^T`` is the 2x2 covariance of the projected point and the value returned
    is the square root of its **largest eigenvalue**: the 1-sigma ellipse's semi-major axis, the
    uncertainty along the worst direction (not the trace's root, which adds both axes).

    Parameters
    ----------
    calib : Calibration
    points : (N, 3) float
        World ENU metres.

    Returns
    -------
    (N,) float64
        Pixels; NaN for a point behind the camera.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    steps = _steps(calib.params)

    def projected(params: NDArray) -> NDArray:
        u, v, _ = project(_camera_of(calib.camera, params, calib.fitted), points)
        return np.stack([u, v], axis=1)

    base = projected(calib.params)
    jac = np.stack([(projected(calib.params + np.eye(len(steps))[k] * steps[k]) - base) / steps[k]
                    for k in range(len(steps))], axis=2)                       # (N, 2, P)
    sd = np.sqrt(np.maximum(np.linalg.eigvalsh(jac @ calib.covariance @ jac.transpose(0, 2, 1))[:, -1], 0.0))
    return np.where(project(calib.camera, points)[2] > 0, sd, np.nan)


def object_footprint(obj: SceneObject) -> NDArray[np.float64]:
    """(5, 3) float64: an object's ``position`` and the four bottom corners of its placed mesh's bounding
    box (scaled, turned ``R = Rz Ry Rx`` and moved as :func:`sunlit.shade.place_objects` places it),
    world ENU metres."""
    from .shade import rotation_matrix        # shade's imports (probes, transfer) only where objects are

    placed = (obj.scale * obj.mesh.vertices) @ rotation_matrix(obj.rotation_deg).T + obj.position
    lo, hi = placed.min(axis=0), placed.max(axis=0)
    return np.array([obj.position, *([x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]))])


def image_points(camera: Camera, caster: RayCaster | None, depth_m: float) -> tuple[NDArray, NDArray]:
    """The model points the image's corners and centre see, in :data:`IMAGE_POINTS`' order.

    Parameters
    ----------
    camera : Camera
    caster : RayCaster or None
        The site's model; None: no model (every point at ``depth_m``).
    depth_m : float
        Where a ray that meets no model ends: this far along the optical axis (the pairs' mean depth).

    Returns
    -------
    points : (5, 3) float64
        World ENU metres: where the ray through the corner pixels' centres (and the image's centre)
        first meets the model, else at ``depth_m``.
    on_model : (5,) bool
    """
    w, h = camera.width, camera.height
    rays = pixel_rays(camera, [0.5, w - 0.5, 0.5, w - 0.5, w / 2.0], [0.5, 0.5, h - 0.5, h - 0.5, h / 2.0])
    distance = depth_m / (rays @ camera.rotation[:, 2])
    on_model = np.zeros(len(rays), bool)
    if caster is not None:
        hits = caster.cast(np.repeat(camera.position[None], len(rays), axis=0), rays)
        on_model = hits.hit
        distance = np.where(on_model, hits.distance, distance)
    return camera.position + rays * distance[:, None], on_model


@dataclass
class Assessment:
    """What a calibration does not know, where it matters.

    Attributes
    ----------
    objects : list of str
        Each ``[[objects]]`` entry's name in the lines (``"the statue's base (objects[0], statue.ply)"``).
    objects_sd_px : (M,) float64
        Each one's reprojection uncertainty (1 sd, pixels, :func:`reprojection_sd`): the largest over
        its footprint (:func:`object_footprint`); NaN where that is behind the camera.
    corners_sd_px : (5,) float64
        That of the model points the image's corners and centre see (:func:`image_points`).
    corners_depth_m : (5,) float64
        Those points' depths along the optical axis, metres.
    corners_on_model : (5,) bool
        Whether each is on the model (else at the pairs' mean depth).
    warnings : list of str
        The pairs' coverage: too little of the image, objects outside their depths
        (:func:`coverage_warnings`).
    """

    objects: list[str]
    objects_sd_px: NDArray[np.float64]
    corners_sd_px: NDArray[np.float64]
    corners_depth_m: NDArray[np.float64]
    corners_on_model: NDArray[np.bool_]
    warnings: list[str]

    def lines(self) -> list[str]:
        """The uncertainty in words: a line per object (what to do where it is over
        :data:`ADVICE_SD_PX`), a line per image point."""
        out = []
        for name, sd in zip(self.objects, self.objects_sd_px):
            if np.isnan(sd):
                out.append(f"{name} is behind the camera")
            elif sd > ADVICE_SD_PX:
                out.append(f"{name} is known to +- {sd:.1f} px: add pairs near it, or set [camera] refine_pose = true")
            else:
                out.append(f"{name} is known to +- {sd:.2f} px")
        for name, sd, depth, on in zip(IMAGE_POINTS, self.corners_sd_px, self.corners_depth_m, self.corners_on_model):
            seen = f"the model at {depth:.1f} m" if on else f"no model: at the pairs' mean depth, {depth:.1f} m"
            out.append(f"image {name:<12} +- {sd:.2f} px  ({seen})")
        return out

    def record(self) -> dict[str, Any]:
        """``objects_sd_px`` (a list, in ``[[objects]]``' order; None behind the camera) and
        ``corners_sd_px`` (by image point) for ``sunlit calibrate --json``."""
        def number(x: float) -> float | None:
            return None if np.isnan(x) else float(x)

        return {"objects_sd_px": [number(x) for x in self.objects_sd_px],
                "corners_sd_px": {name: number(x) for name, x in zip(IMAGE_POINTS, self.corners_sd_px)}}


def coverage_warnings(camera: Camera, uv: NDArray, depth: NDArray, objects: list[str],
                      objects_depth: NDArray) -> list[str]:
    """What the inlier pairs leave uncovered: under :data:`MIN_COVERAGE` of the image inside their convex
    hull, or an object nearer or farther than their depths by more than :data:`DEPTH_MARGIN`.

    Parameters
    ----------
    camera : Camera
    uv : (N, 2) float
        The inliers' pixels.
    depth : (N,) float
        Their depths along the optical axis, metres.
    objects : list of str
        The objects' names (:class:`Assessment`).
    objects_depth : (M,) float
        Their positions' depths, metres.
    """
    from scipy.spatial import ConvexHull, QhullError

    try:
        area = ConvexHull(uv).volume              # a 2-D hull's volume is its area
    except QhullError:                            # collinear pixels: no area
        area = 0.0
    cover = area / (camera.width * camera.height)
    out = []
    if cover < MIN_COVERAGE:
        out.append(f"the inlier pairs' convex hull covers {cover:.0%} of the image (under {MIN_COVERAGE:.0%}): "
                   "the pose is extrapolated over the rest; add pairs over the frame, toward its corners")
    near, far = float(np.min(depth)), float(np.max(depth))
    for name, d in zip(objects, objects_depth):
        if d < near * (1.0 - DEPTH_MARGIN) or d > far * (1.0 + DEPTH_MARGIN):
            out.append(f"{name} is {d:.1f} m deep from the camera, the pairs {near:.1f}..{far:.1f} m: "
                       "add pairs near it (at its depth)")
    return out


def assess(calib: Calibration, pairs: Pairs, objects: list[SceneObject], caster: RayCaster | None) -> Assessment:
    """The calibration's uncertainty carried to the objects' footprints and the image's corners, and the
    inlier pairs' coverage (:class:`Assessment`).

    Parameters
    ----------
    calib : Calibration
    pairs : Pairs
        The pairs it was fitted to.
    objects : list of SceneObject
        The scene's ``[[objects]]`` (none where the scene does not load).
    caster : RayCaster or None
        The site's model, for the points the image's corners see (None: at the pairs' mean depth).
    """
    inl = np.isin(pairs.rows, calib.inliers)
    depth = project(calib.camera, pairs.xyz[inl])[2]
    names = [f"the {o.mesh_path.stem}'s base (objects[{i}], {o.mesh_path.name})" for i, o in enumerate(objects)]
    objects_sd = np.array([float(np.max(reprojection_sd(calib, object_footprint(o)))) for o in objects])
    objects_depth = np.array([float(project(calib.camera, o.position)[2]) for o in objects])
    points, on_model = image_points(calib.camera, caster, float(np.mean(depth)))
    return Assessment(names, objects_sd, reprojection_sd(calib, points), project(calib.camera, points)[2], on_model,
                      coverage_warnings(calib.camera, pairs.uv[inl], depth, names, objects_depth))


# ---------------------------------------------------------------- pixels snapped onto the frame's corners


def snap_pixels(codes: NDArray, uv: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Picked pixels moved onto the frame's corners, where it has a clear one near them.

    Around each pick, the pixel of the strongest Shi-Tomasi response within :data:`SNAP_SEARCH_PX`;
    where that is a clear corner (:data:`SNAP_MIN_RESPONSE`), OpenCV's ``cornerSubPix`` refines it
    from there, and the snap is kept where it lands under :data:`SNAP_RADIUS_PX` from the pick.

    Parameters
    ----------
    codes : (H, W, 3) float32
        The frame's code values in [0, 1].
    uv : (N, 2) float64
        The picks, SPEC §3 pixels (centres at +0.5).

    Returns
    -------
    uv : (N, 2) float64
        Snapped where kept, as picked elsewhere.
    moved_px : (N,) float64
        How far each moved; NaN where it was not snapped.
    """
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(codes, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    response = cv2.cornerMinEigenVal(gray, 3, ksize=3)
    r, reach = SNAP_SEARCH_PX, SNAP_SEARCH_PX + SNAP_WINDOW_PX + 1
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = dx * dx + dy * dy <= r * r
    stop = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)        # 40 steps or a thousandth of a pixel
    out, moved = np.array(uv, dtype=np.float64), np.full(len(uv), np.nan)
    for k, (u, v) in enumerate(out.copy()):
        col, row = int(np.floor(u)), int(np.floor(v))                         # the pixel the pick is in
        if not (reach <= col < gray.shape[1] - reach and reach <= row < gray.shape[0] - reach):
            continue
        patch = np.where(disc, response[row - r:row + r + 1, col - r:col + r + 1], -np.inf)
        i, j = np.unravel_index(int(np.argmax(patch)), patch.shape)
        if patch[i, j] < SNAP_MIN_RESPONSE:
            continue
        start = np.array([[[col + j - r, row + i - r]]], dtype=np.float32)    # OpenCV's pixel centres are integers
        got = cv2.cornerSubPix(gray, start.copy(), (SNAP_WINDOW_PX, SNAP_WINDOW_PX), (-1, -1), stop)[0, 0]
        if np.array_equal(got, start[0, 0]):       # what cornerSubPix gives back when it left its window: no corner
            continue
        distance = float(np.hypot(got[0] + 0.5 - u, got[1] + 0.5 - v))
        if distance < SNAP_RADIUS_PX:
            out[k], moved[k] = got + 0.5, distance
    return out, moved


# ---------------------------------------------------------------- points to click: sunlit calibrate --suggest


def model_corners(mesh: Mesh) -> NDArray[np.float64]:
    """The mesh's corners: points where faces of clearly different orientations meet and end.

    Vertices closer than :data:`CORNER_MERGE_M` are one point. A point is a corner where the normals
    of the faces around it span three directions (the tensor ``sum n n^T`` has a third eigenvalue over
    :data:`CORNER_EIGEN_RATIO` of its first: a box's corner), or two where the faces all lie on one
    side of it along the crease they make (the foot of a wall's edge on open ground). A point inside
    a flat wall or partway along an edge is none.

    Returns
    -------
    (M, 3) float64
        World ENU metres.
    """
    key = np.round(mesh.vertices / CORNER_MERGE_M).astype(np.int64)
    _, first, point_of = np.unique(key, axis=0, return_index=True, return_inverse=True)
    points = mesh.vertices[first]
    at = point_of.ravel()[mesh.faces].ravel()                 # the point at each face's corners, face by face
    normal = np.repeat(mesh.face_normals(), 3, axis=0)
    tensor = np.stack([np.bincount(at, normal[:, i] * normal[:, j], len(points))
                       for i in range(3) for j in range(3)], axis=1).reshape(-1, 3, 3)
    eig, vec = np.linalg.eigh(tensor)                          # ascending
    ratio = eig / np.maximum(eig[:, 2:], 1e-300)
    crease = vec[:, :, 0]                                      # the direction no face's normal has
    along = np.einsum("ij,ij->i", np.repeat(mesh.triangles.mean(axis=1), 3, axis=0) - points[at], crease[at])
    lo, hi = np.full(len(points), np.inf), np.full(len(points), -np.inf)
    np.minimum.at(lo, at, along)
    np.maximum.at(hi, at, along)
    ends = (lo > -CORNER_MERGE_M) | (hi < CORNER_MERGE_M)
    return points[(ratio[:, 0] > CORNER_EIGEN_RATIO) | ((ratio[:, 1] > CORNER_EIGEN_RATIO) & ends)]


def _spread(uv: NDArray, depth: NDArray, diagonal: float) -> list[int]:
    """Up to :data:`SUGGEST_CORNERS` of the points, each the farthest from those taken (in the image and in
    log-distance), none within :data:`SUGGEST_GAP_PX` of one taken in the image; the most spread first."""
    feature = np.column_stack([uv, SUGGEST_DEPTH_WEIGHT * diagonal * np.log2(depth)])
    nearest = np.full(len(uv), np.inf)                         # to the nearest one taken
    free = np.ones(len(uv), bool)
    taken = [int(np.argmax(np.linalg.norm(feature - feature.mean(axis=0), axis=1)))]
    while True:
        k = taken[-1]
        nearest = np.minimum(nearest, np.linalg.norm(feature - feature[k], axis=1))
        free &= np.linalg.norm(uv - uv[k], axis=1) >= SUGGEST_GAP_PX
        if len(taken) == SUGGEST_CORNERS or not free.any():
            return taken
        taken.append(int(np.argmax(np.where(free, nearest, -1.0))))


def suggest_corners(camera: Camera, mesh: Mesh, caster: RayCaster) -> tuple[NDArray, NDArray]:
    """Model corners worth clicking under the camera's (maybe rough) pose: :func:`model_corners` the camera
    sees (nothing in the way), inside the image by :data:`SUGGEST_MARGIN_PX`, spread over it and over
    depth (:func:`_spread`).

    Returns
    -------
    xyz : (K, 3) float64
        World ENU metres, the most spread first.
    uv : (K, 2) float64
        Where the pose projects them, SPEC §3 pixels.
    """
    points = model_corners(mesh)
    u, v, depth = project(camera, points)
    m = SUGGEST_MARGIN_PX
    keep = (depth > 0) & (u >= m) & (u <= camera.width - m) & (v >= m) & (v <= camera.height - m)
    keep[keep] = visible_from(caster, camera.position, points[keep])
    if not keep.any():
        return np.empty((0, 3)), np.empty((0, 2))
    uv = np.stack([u, v], axis=1)[keep]
    order = _spread(uv, depth[keep], float(np.hypot(camera.width, camera.height)))
    return points[keep][order], uv[order]


def suggestion_csv(xyz: NDArray, uv: NDArray) -> str:
    """``id,x,y,z,u_guess,v_guess,u,v``: each corner, where the pose puts it, and ``u, v`` left empty for
    the user (the file is then a ``--points`` CSV; ``id`` is its data row)."""
    rows = ["id,x,y,z,u_guess,v_guess,u,v"]
    rows += [f"{k},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f},{q[0]:.2f},{q[1]:.2f},," for k, (p, q) in enumerate(zip(xyz, uv))]
    return "\n".join(rows) + "\n"


def suggestion_image(codes: NDArray, uv: NDArray) -> NDArray[np.uint8]:
    """The frame enlarged (by a whole factor, to :data:`SUGGEST_MIN_WIDTH`; pixels stay square blocks) in a
    white border, a pixel grid every :data:`SUGGEST_GRID_PX` labelled along the edges (a line labelled
    ``u`` is the left edge of pixel column ``u``: SPEC §3 coordinates), and each corner a cross with its
    ``id``.

    Parameters
    ----------
    codes : (H, W, 3) float32
        The frame's code values in [0, 1].
    uv : (K, 2) float
        The corners, SPEC §3 pixels.

    Returns
    -------
    (H', W', 3) uint8
        RGB.
    """
    import cv2

    from .io.images import to_levels

    h, w = codes.shape[:2]
    s, b = max(1, -(-SUGGEST_MIN_WIDTH // w)), SUGGEST_BORDER
    picture = cv2.resize(to_levels(codes), (w * s, h * s), interpolation=cv2.INTER_NEAREST)
    canvas = cv2.copyMakeBorder(picture, b, b, b, b, cv2.BORDER_CONSTANT, value=(255, 255, 255))
    grid = canvas.copy()
    label_every = SUGGEST_GRID_PX * -(-SUGGEST_LABEL_GAP // (SUGGEST_GRID_PX * s))
    font, small = cv2.FONT_HERSHEY_SIMPLEX, 0.4
    labels = []
    for u in range(0, w + 1, SUGGEST_GRID_PX):
        x = b + min(u * s, w * s - 1)
        cv2.line(grid, (x, b), (x, b + h * s - 1), (255, 255, 255), 1)
        if u % label_every == 0:
            labels += [(str(u), x, b - 8, "centre"), (str(u), x, b + h * s + 16, "centre")]
    for v in range(0, h + 1, SUGGEST_GRID_PX):
        y = b + min(v * s, h * s - 1)
        cv2.line(grid, (b, y), (b + w * s - 1, y), (255, 255, 255), 1)
        if v % label_every == 0:
            labels += [(str(v), b - 4, y + 4, "right"), (str(v), b + w * s + 4, y + 4, "left")]
    canvas = cv2.addWeighted(grid, 0.35, canvas, 0.65, 0.0)
    for text, x, y, align in labels:
        width = cv2.getTextSize(text, font, small, 1)[0][0]
        x -= {"centre": width // 2, "right": width, "left": 0}[align]
        cv2.putText(canvas, text, (x, y), font, small, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(canvas, f"grid every {SUGGEST_GRID_PX} px; write each numbered corner's pixel u, v into suggest.csv",
                (b, b + h * s + 34), font, small, (60, 60, 60), 1, cv2.LINE_AA)
    arm = 2 * s + 3
    for k, (u, v) in enumerate(uv):
        x, y = b + u * s - 0.5, b + v * s - 0.5                        # the drawing's pixel centres are integers
        for colour, width in (((0, 0, 0), 3), ((255, 230, 0), 1)):
            for dx, dy in ((arm, 0), (0, arm)):
                cv2.line(canvas, (round((x - dx) * 4), round((y - dy) * 4)), (round((x + dx) * 4), round((y + dy) * 4)),
                         colour, width, cv2.LINE_AA, shift=2)
            cv2.putText(canvas, str(k), (round(x) + arm, round(y) - arm), font, 0.5, colour, width + 1, cv2.LINE_AA)
    return canvas
