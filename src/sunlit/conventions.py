"""The conventions of SPEC §3: ENU world frame, sun vector, equirect panorama,
pinhole camera. Every other module converts through these functions.

World frame: right-handed ENU in metres, +x east, +y true north, +z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .tolerances import tol


def sun_vector(azimuth_deg: ArrayLike, elevation_deg: ArrayLike) -> NDArray[np.float64]:
    """Unit vector towards the sun.

    Parameters
    ----------
    azimuth_deg : (...) float
        Degrees clockwise from true north.
    elevation_deg : (...) float
        Apparent elevation above the horizon, degrees.

    Returns
    -------
    (..., 3) float64
        ``l = (sin A cos h, cos A cos h, sin h)``, world ENU.
    """
    a = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    h = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    return np.stack([np.sin(a) * np.cos(h), np.cos(a) * np.cos(h), np.sin(h)], axis=-1)


def vector_to_azimuth_elevation(direction: ArrayLike) -> tuple[NDArray, NDArray]:
    """Inverse of :func:`sun_vector`: (azimuth_deg, elevation_deg) of unit vectors."""
    d = np.asarray(direction, dtype=np.float64)
    az = np.degrees(np.arctan2(d[..., 0], d[..., 1])) % 360.0
    el = np.degrees(np.arcsin(np.clip(d[..., 2], -1.0, 1.0)))
    return az, el


# ---------------------------------------------------------------- equirect


def equirect_angles(height: int, heading_deg: float = 0.0) -> tuple[NDArray, NDArray]:
    """Polar angle per row and azimuth per column of an H x 2H panorama.

    Returns
    -------
    theta : (H,) float64
        ``pi*(r+0.5)/H`` radians from the zenith.
    phi : (2H,) float64
        ``2*pi*((c+0.5)/W - 0.5) + heading`` radians clockwise from north.
    """
    width = 2 * height
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * ((np.arange(width) + 0.5) / width - 0.5) + np.radians(heading_deg)
    return theta, phi


def equirect_directions(height: int, heading_deg: float = 0.0) -> NDArray[np.float64]:
    """World direction of every pixel centre of an H x 2H panorama.

    Returns
    -------
    (H, 2H, 3) float64
        ``d = (sin theta sin phi, sin theta cos phi, cos theta)``, world ENU.
    """
    theta, phi = equirect_angles(height, heading_deg)
    st = np.sin(theta)[:, None]
    return np.stack([st * np.sin(phi)[None, :], st * np.cos(phi)[None, :],
                     np.broadcast_to(np.cos(theta)[:, None], (height, 2 * height))], axis=-1)


def direction_to_equirect(direction: ArrayLike, height: int,
                          heading_deg: float = 0.0) -> tuple[NDArray, NDArray]:
    """Continuous pixel coordinates of world directions in an H x 2H panorama.

    Parameters
    ----------
    direction : (..., 3) float
        Directions, world ENU (need not be unit).

    Returns
    -------
    row, col : (...) float64
        Continuous coordinates where pixel ``(r, c)`` has its centre at
        ``(r + 0.5, c + 0.5)``; ``col`` is wrapped into ``[0, 2H)``.
    """
    d = np.asarray(direction, dtype=np.float64)
    norm = np.linalg.norm(d, axis=-1)
    theta = np.arccos(np.clip(d[..., 2] / np.maximum(norm, tol.min_norm), -1.0, 1.0))
    phi = np.arctan2(d[..., 0], d[..., 1]) - np.radians(heading_deg)
    width = 2 * height
    col = ((phi / (2.0 * np.pi) + 0.5) % 1.0) * width
    row = theta / np.pi * height
    return row, col


def equirect_solid_angle(height: int) -> NDArray[np.float64]:
    """Solid angle of each pixel row of an H x 2H panorama, (H,) steradians."""
    edges = np.pi * np.arange(height + 1) / height
    return (np.cos(edges[:-1]) - np.cos(edges[1:])) * (2.0 * np.pi / (2 * height))


def dilate_panorama(mask: NDArray[np.bool_], radius: int, *, round_kernel: bool = False) -> NDArray[np.bool_]:
    """Binary dilation of an H x 2H panorama mask by ``radius`` pixels, wrapping around in azimuth
    (columns); a square kernel, or a disc with ``round_kernel``."""
    import cv2

    pad = radius + 1
    padded = np.concatenate([mask[:, -pad:], mask, mask[:, :pad]], axis=1).astype(np.uint8)
    shape = cv2.MORPH_ELLIPSE if round_kernel else cv2.MORPH_RECT
    kernel = cv2.getStructuringElement(shape, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate(padded, kernel)[:, pad:-pad].astype(bool)


# ---------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A pinhole camera (SPEC §3), optional OpenCV lens distortion.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Intrinsics in pixels; pixel ``(u, v)`` has its centre at ``(u+0.5, v+0.5)``.
    position : (3,) float64
        Optical centre, world ENU metres.
    rotation : (3, 3) float64
        Columns are the camera's x (right), y (down) and z (forward) axes in
        world ENU.
    distortion : (4,) float64
        OpenCV ``k1, k2, p1, p2``.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    position: NDArray[np.float64]
    rotation: NDArray[np.float64]
    distortion: NDArray[np.float64]

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The 3x3 intrinsic matrix (pixel-corner origin)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.distortion != 0.0))


def look_at_rotation(position: ArrayLike, look_at: ArrayLike, up: ArrayLike) -> NDArray[np.float64]:
    """Camera-to-world rotation for a camera at ``position`` looking at ``look_at``.

    Returns
    -------
    (3, 3) float64
        Columns: right (image x), down (image y), forward (optical axis).

    Raises
    ------
    ValueError
        When ``look_at`` equals ``position`` or ``up`` is parallel to the view.
    """
    p = np.asarray(position, dtype=np.float64)
    forward = np.asarray(look_at, dtype=np.float64) - p
    n = np.linalg.norm(forward)
    if n == 0.0:
        raise ValueError("look_at equals position")
    forward /= n
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    n = np.linalg.norm(right)
    if n < tol.parallel_sin:
        raise ValueError("up is parallel to the viewing direction")
    right /= n
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1)


def make_camera(width: int, height: int, position: ArrayLike, look_at: ArrayLike,
                up: ArrayLike, *, fov_deg: float | None = None,
                fx: float | None = None, fy: float | None = None,
                cx: float | None = None, cy: float | None = None,
                distortion: ArrayLike = (0.0, 0.0, 0.0, 0.0)) -> Camera:
    """Build a :class:`Camera` from a horizontal field of view or from intrinsics."""
    if fov_deg is not None:
        fx = fy = (width / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
        cx, cy = width / 2.0, height / 2.0
    return Camera(int(width), int(height), float(fx), float(fy), float(cx), float(cy),
                  np.asarray(position, dtype=np.float64),
                  look_at_rotation(position, look_at, up),
                  np.asarray(distortion, dtype=np.float64))


def _undistort(camera: Camera, u: NDArray, v: NDArray) -> tuple[NDArray, NDArray]:
    """Normalised undistorted image coordinates of continuous pixel coordinates."""
    x = (u - camera.cx) / camera.fx
    y = (v - camera.cy) / camera.fy
    if not camera.distorted:
        return x, y
    import cv2  # local: only distorted cameras need it

    pts = np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)[:, None, :]
    # OpenCV's pixel-centre convention puts pixel (u, v) at (u, v); ours at (u+0.5, v+0.5):
    # the intrinsic matrix is the same, the coordinates are passed unchanged.
    und = cv2.undistortPointsIter(pts, camera.matrix, camera.distortion, None, None,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, tol.undistort_convergence))
    return und[:, 0, 0].reshape(u.shape), und[:, 0, 1].reshape(u.shape)


def camera_rays(camera: Camera) -> NDArray[np.float64]:
    """Unit world direction through every pixel centre.

    Returns
    -------
    (H, W, 3) float64
        Direction of the ray through pixel centre ``(u+0.5, v+0.5)``, world ENU.
    """
    u, v = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    return pixel_rays(camera, u, v)


def pixel_rays(camera: Camera, u: ArrayLike, v: ArrayLike) -> NDArray[np.float64]:
    """Unit world directions through continuous pixel coordinates ``(u, v)`` (..., 3)."""
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    x, y = _undistort(camera, u, v)
    local = np.stack([x, y, np.ones_like(x)], axis=-1)
    d = local @ camera.rotation.T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def project(camera: Camera, points: ArrayLike) -> tuple[NDArray, NDArray, NDArray]:
    """Project world points into the image.

    Parameters
    ----------
    points : (..., 3) float
        World ENU metres.

    Returns
    -------
    u, v : (...) float64
        Continuous pixel coordinates (pixel ``(u, v)`` spans ``[u, u+1)``).
    depth : (...) float64
        Distance along the optical axis; <= 0 behind the camera.
    """
    p = (np.asarray(points, dtype=np.float64) - camera.position) @ camera.rotation
    depth = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = p[..., 0] / depth
        y = p[..., 1] / depth
    if camera.distorted:
        k1, k2, p1, p2 = camera.distortion
        r2 = x * x + y * y
        radial = 1.0 + k1 * r2 + k2 * r2 * r2
        x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    return camera.fx * x + camera.cx, camera.fy * y + camera.cy, depth
