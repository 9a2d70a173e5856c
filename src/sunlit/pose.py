"""Camera pose refinement (SPEC §12, ``[camera] refine_pose``): the model aligned to the first frame.

A surveyed camera pose is off by a fraction of a degree, which on a 60 deg
lens is a pixel or more: shadows and objects land beside where the frame has
them. The model is rendered from the surveyed pose as the frame would see its
structure (silhouettes against the sky, creases between faces, the shadows at
the frame's time: a shading image without texture), and the frame's
high-passed log luminance is aligned to the model's by an image rotation and
translation. The image mapping
then gives the camera rotation that carries the surveyed rays onto the
frame's (an orthogonal Procrustes fit over a grid of pixels); the position is
kept (a rotation error dominates at these distances).

References
----------
Evangelidis, G. D., Psarakis, E. Z. (2008). Parametric image alignment using
enhanced correlation coefficient maximization. IEEE TPAMI 30(10).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .conventions import Camera, camera_rays, pixel_rays, vector_to_azimuth_elevation
from .geometry import RayCaster, cast_view, sun_visibility
from .stabilize import structure
from .tolerances import tol

SKY_SHADE = 3.0                 # the model image's sky, against surfaces shaded 0.2 .. 1.2
ECC_ITERATIONS = 100
MIN_CORRELATION = 0.3           # an alignment whose correlation coefficient is below this is none


@dataclass
class PoseCorrection:
    """The rotation that aligns the surveyed camera with the frame.

    Attributes
    ----------
    camera : Camera
        The corrected camera (surveyed position, corrected rotation).
    angle_deg : float
        Size of the correction.
    rotation_camera_deg : (3,) float64
        The correction as a rotation vector in the surveyed camera's axes (x right, y down, z forward), degrees.
    shift_px : (2,) float64
        The frame's content against the model at the image centre.
    roll_deg : float
        Image rotation about the principal point.
    correlation : float
        The aligned structure images' correlation coefficient.
    """

    camera: Camera
    angle_deg: float
    rotation_camera_deg: NDArray[np.float64]
    shift_px: NDArray[np.float64]
    roll_deg: float
    correlation: float

    def record(self, distance_m: float) -> dict[str, Any]:
        """``prepare.json``'s ``pose_correction``; ``look_at`` at ``distance_m`` along the new axis."""
        cam = self.camera
        forward, down = cam.rotation[:, 2], cam.rotation[:, 1]
        az, el = vector_to_azimuth_elevation(forward)
        return {"angle_deg": self.angle_deg, "rotation_camera_deg": self.rotation_camera_deg.tolist(),
                "shift_px": self.shift_px.tolist(), "roll_deg": self.roll_deg, "correlation": self.correlation,
                "look_at": (cam.position + distance_m * forward).tolist(), "up": (-down).tolist(),
                "view_azimuth_deg": float(az), "view_elevation_deg": float(el)}


def model_image(caster: RayCaster, camera: Camera, sun_dir: NDArray) -> NDArray[np.float32]:
    """What the model shows the camera: sky bright, faces shaded by their normal and the sun, (H, W, 3)
    codes-like values in [0, 1] (no texture, no albedo)."""
    pos, nrm, depth = cast_view(caster, camera.position, camera_rays(camera))
    surface = np.isfinite(depth)
    shade = np.full(surface.shape, SKY_SHADE, np.float32)
    n = nrm[surface].astype(np.float64)
    s = sun_visibility(caster, pos[surface], n, sun_dir)
    shade[surface] = 0.2 + 0.25 * np.clip(n[:, 2], 0.0, 1.0) + s * np.clip(n @ sun_dir, 0.0, 1.0)
    return np.repeat((shade / SKY_SHADE)[..., None], 3, axis=-1).astype(np.float32)


def _kabsch(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """The rotation R minimising sum |R a_i - b_i|^2 over unit vectors (N, 3)."""
    u, _, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def refine_pose(frame_codes: NDArray, caster: RayCaster, camera: Camera, sun_dir: NDArray) -> PoseCorrection | None:
    """The camera rotation that best aligns the model with ``frame_codes`` (None: no alignment found).

    The frame's structure image is aligned to the model's by an image
    rotation and translation (OpenCV's ECC, ``MOTION_EUCLIDEAN``: the
    correlation coefficient of the two maximised; Evangelidis & Psarakis 2008),
    which a camera rotation of a fraction of a degree is to within a hundredth
    of a pixel on a 60 deg lens.

    Parameters
    ----------
    frame_codes : (H, W, 3) float
        The first frame's code values.
    camera : Camera
        The surveyed camera.
    sun_dir : (3,) float
        The sun at the frame's time (its shadows are part of the structure).
    """
    import cv2   # heavy: imported where used (ARCHITECTURE.md)

    model = structure(model_image(caster, camera, sun_dir))
    frame = structure(frame_codes)
    warp = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_ITERATIONS, tol.ecc_convergence)
    try:
        score, warp = cv2.findTransformECC(model, frame, warp, cv2.MOTION_EUCLIDEAN, criteria, None, 5)
    except cv2.error:                       # the iteration diverged: nothing in common
        return None
    if score < MIN_CORRELATION:
        return None
    # model pixel -> frame pixel over a grid (ECC's coordinates put pixel centres at integers), then the
    # rotation carrying the model's rays (the surveyed camera's) onto the frame's
    u, v = np.meshgrid(np.linspace(0.1, 0.9, 9) * camera.width, np.linspace(0.1, 0.9, 9) * camera.height)
    mapped = warp.astype(np.float64) @ np.stack([u.ravel() - 0.5, v.ravel() - 0.5, np.ones(u.size)])
    world = pixel_rays(camera, u.ravel(), v.ravel())
    local = pixel_rays(replace(camera, rotation=np.eye(3)), mapped[0] + 0.5, mapped[1] + 0.5)
    rotation = _kabsch(local, world)                                  # camera -> world of the true camera
    rotvec = np.degrees(Rotation.from_matrix(camera.rotation.T @ rotation).as_rotvec())
    centre = warp.astype(np.float64) @ np.array([camera.cx - 0.5, camera.cy - 0.5, 1.0])
    return PoseCorrection(replace(camera, rotation=rotation), float(np.linalg.norm(rotvec)), rotvec,
                          centre - [camera.cx - 0.5, camera.cy - 0.5],
                          float(np.degrees(np.arctan2(-warp[0, 1], warp[0, 0]))), float(score))
