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

from .conventions import Camera, make_camera, project
from .scene import camera_intrinsics, read_scene_file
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
        The pairs' 0-based data rows in the CSV (what ``inliers`` and ``outliers`` name).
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
        table = list(csv.DictReader(f))
    names = set(table[0]) if table else set()
    missing = [c for c in ("u", "v", "x", "y", "z") if c not in names]
    if missing:
        raise InputError(path, "points", f"missing column(s) {', '.join(missing)}: expected u,v,x,y,z")
    values = np.empty((len(table), 5))
    for i, row in enumerate(table):
        for j, c in enumerate("uvxyz"):
            try:
                values[i, j] = float(row[c])
            except (TypeError, ValueError):
                raise InputError(path, "points", f"row {i}: {c} = {row[c]!r} is not a number") from None
    if not np.all(np.isfinite(values)):
        raise InputError(path, "points", f"row {int(np.argmax(~np.isfinite(values).all(axis=1)))}: not finite")
    pairs = Pairs(values[:, :2], values[:, 2:], np.arange(len(values)))
    check_pairs(pairs, camera, path)
    return pairs


def check_pairs(pairs: Pairs, camera: Camera, path: Path) -> None:
    n = len(pairs.uv)
    if n < MIN_PAIRS:
        raise InputError(path, "points", f"{n} pair(s): at least {MIN_PAIRS} are needed to fix a camera")
    outside = np.flatnonzero((pairs.uv[:, 0] < 0) | (pairs.uv[:, 0] > camera.width) |
                             (pairs.uv[:, 1] < 0) | (pairs.uv[:, 1] > camera.height))
    if len(outside):
        k = int(outside[0])
        raise InputError(path, "points", f"row {k}: pixel ({pairs.uv[k, 0]:g}, {pairs.uv[k, 1]:g}) is outside the "
                         f"{camera.width}x{camera.height} image (is the CSV for another camera size?)")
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


def _uncertainty(camera: Camera, pairs: Pairs, params: NDArray, fitted: tuple[str, ...], inliers: NDArray,
                 rms: float) -> tuple[float, float]:
    """One standard deviation of the position (metres, the largest axis) and of the horizontal field of
    view (degrees) from the refinement's Jacobian at the solution (Gauss-Newton covariance, the inliers'
    RMS as the pixel noise)."""
    sub = Pairs(pairs.uv[inliers], pairs.xyz[inliers], pairs.rows[inliers])
    steps = np.maximum(np.abs(params), 1.0) * 1e-6
    base = _residuals(camera, sub, params, fitted)
    jac = np.stack([(_residuals(camera, sub, params + np.eye(len(params))[k] * steps[k], fitted) - base) / steps[k]
                    for k in range(len(params))], axis=1)
    cov = max(rms, 0.1) ** 2 * np.linalg.pinv(jac.T @ jac)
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
    position_sd, fov_sd = _uncertainty(camera, pairs, params, fitted, inliers, rms)
    return Calibration(cam, look_at, -cam.rotation[:, 1], rms, pairs.rows[inliers].tolist(),
                       pairs.rows[~inliers].tolist(), fitted, position_sd, fov_sd)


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
