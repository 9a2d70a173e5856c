"""The viewer's Calibrate panel (issue #12): 2D-3D point pairs clicked in the frame and on the site's
model, the camera solved from them (:func:`sunlit.calibrate.calibrate`), the residuals drawn.

Picking. viser reports no clicks on a GUI image, so the frame is picked where the 3D scene shows
it: on the image plane of the camera's frustum. While "pick pairs" is on, a scene-level click
(``viser.SceneApi.on_click``) hands over the click's ray, world ENU; :func:`ray_to_pixel` meets it
with the frustum's image plane (its geometry as viser's client draws it, :func:`frustum_plane`),
:func:`model_point` with the site mesh (through the runner's :class:`~sunlit.geometry.RayCaster`),
and :func:`pick` keeps whichever is nearer. A pixel and a model point, in either order, make a
pair (:class:`PairBook`).

Pixels follow SPEC §3: ``(u, v)`` continuous, origin at the frame's top-left corner, ``u``
rightwards, ``v`` downwards, pixel ``(i, j)`` has its centre at ``(i + 0.5, j + 0.5)``.

The pure parts (ray to pixel or point, the pairs' bookkeeping and CSV, the solve, the drawing, the
texts) are functions of arrays; :class:`CalibratePanel` only lays out the widgets and calls them.
"""

from __future__ import annotations

import sys
import threading
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import cv2
import numpy as np
import viser
from numpy.typing import ArrayLike, NDArray
from viser import transforms as tf

from ..conventions import Camera, project
from ..geometry import RayCaster
from ..io.atomic import write_text
from ..tolerances import tol
from ..validate import InputError
from .panels import FRAME_WIDTH, to_uint8

if TYPE_CHECKING:                 # sunlit.calibrate imports scipy.optimize: loaded when a solve needs it
    from ..calibrate import Calibration, Pairs

CALIBRATE_FOLDER = "Calibrate"
PAIRS_SOURCE = "viewer pairs"     # the "file" InputErrors about the clicked pairs name
PAIRS_FILE = "points.csv"         # the CSV's default name, in the scene's folder

PAIR_COLOUR = (255, 200, 0)       # a pair before a solve
INLIER_COLOUR = (40, 210, 70)
OUTLIER_COLOUR = (235, 40, 40)
PENDING_COLOUR = (0, 220, 255)    # the half of a pair still waiting for its other half
SOLVED_FRUSTUM_COLOUR = (40, 170, 60)
MARKER_RADIUS_PX = 4              # the clicked pixel's ring, in picture pixels
DOT_RADIUS_PX = 2                 # the reprojected model point's dot
SHIFT = 2                         # OpenCV drawing's fractional bits (quarter pixels)

HELP = ("Tick **pick pairs**, then click a point of the frame shown in the camera's frustum (3D view) and "
        "the same point on the model, in either order; six or more pairs spread over the frame. "
        "Zoom in on the frustum (or enlarge it) to click precisely.")


# ---------------------------------------------------------------- clicks -> pixels and points


@dataclass(frozen=True)
class FramePlane:
    """Where the 3D scene shows the frame: the camera frustum's image plane.

    Attributes
    ----------
    position : (3,) float64
        The frustum's apex (the camera's centre), world ENU metres.
    rotation : (3, 3) float64
        Columns: the camera's right, down and forward axes in world ENU (OpenCV's frame, as
        viser's frustum uses it).
    depth : float
        The image plane's distance along ``forward``, metres.
    half_width, half_height : float
        Half the image's extent on the plane, metres.
    """

    position: NDArray[np.float64]
    rotation: NDArray[np.float64]
    depth: float
    half_width: float
    half_height: float


def frustum_plane(position: ArrayLike, rotation: ArrayLike, *, fov: float, aspect: float,
                  scale: float | tuple[float, float, float]) -> FramePlane:
    """The image plane of a viser camera frustum (``add_camera_frustum(fov, aspect, scale)``).

    viser's client (``CameraFrustumVariants.tsx``) draws the frustum to ``x = tan(fov/2) aspect``,
    ``y = tan(fov/2)``, ``z = 1``, all divided by ``cbrt(x y z / 3)`` and multiplied by ``scale``,
    and the image on the plane ``z`` over ``2 aspect y`` by ``2 y``, its top row towards ``-y``.

    Parameters
    ----------
    position : (3,) float
        The frustum's position, world ENU metres.
    rotation : (3, 3) float
        Its orientation (columns right, down, forward), world ENU.
    fov : float
        The vertical field of view, radians.
    aspect : float
        Width over height.
    scale : float or (3,) float
        viser's ``scale``.
    """
    y = float(np.tan(fov / 2.0))
    unit = float(np.cbrt(y * aspect * y / 3.0))
    sx, sy, sz = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    half_height = y * sy / unit
    return FramePlane(np.asarray(position, dtype=np.float64), np.asarray(rotation, dtype=np.float64),
                      depth=float(sz / unit), half_width=float(aspect * half_height), half_height=float(half_height))


def ray_to_pixel(plane: FramePlane, origin: ArrayLike, direction: ArrayLike, width: int,
                 height: int) -> tuple[NDArray[np.float64], float] | None:
    """The frame's pixel a ray meets on the frustum's image plane.

    Parameters
    ----------
    plane : FramePlane
    origin, direction : (3,) float
        The click's ray, world ENU (``direction`` unit length).
    width, height : int
        The frame's size in pixels.

    Returns
    -------
    (uv, distance) or None
        ``uv`` (2,) float64, SPEC §3 continuous pixel coordinates, and the distance along the ray
        (metres); None when the ray runs parallel to the plane, meets it behind its origin, or
        outside the image.
    """
    o, d = np.asarray(origin, dtype=np.float64), np.asarray(direction, dtype=np.float64)
    forward = plane.rotation[:, 2]
    along = float(d @ forward)
    if abs(along) < tol.parallel_sin:
        return None
    distance = float((plane.position + plane.depth * forward - o) @ forward) / along
    if distance <= 0.0:
        return None
    local = (o + distance * d - plane.position) @ plane.rotation          # right, down, forward
    u = width * 0.5 * (local[0] / plane.half_width + 1.0)
    v = height * 0.5 * (local[1] / plane.half_height + 1.0)
    if not (0.0 <= u <= width and 0.0 <= v <= height):
        return None
    return np.array([u, v]), distance


def model_point(caster: RayCaster, origin: ArrayLike, direction: ArrayLike) -> tuple[NDArray[np.float64], float] | None:
    """The first point of the site mesh a ray meets: ``(xyz (3,) world ENU metres, distance)``, or None."""
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    hit = caster.cast(o[None], d[None])
    if not hit.hit[0]:
        return None
    distance = float(hit.distance[0])
    return o + distance * d, distance


@dataclass(frozen=True)
class Pick:
    """One click's meaning: a pixel of the frame (``kind == "pixel"``, ``value`` (2,) SPEC §3 pixels)
    or a point of the model (``"point"``, ``value`` (3,) world ENU metres)."""

    kind: str
    value: NDArray[np.float64]


def pick(plane: FramePlane, caster: RayCaster, origin: ArrayLike, direction: ArrayLike, width: int,
         height: int) -> Pick | None:
    """What a click's ray picks: the frame's pixel or the model's point, whichever is nearer along
    the ray (the frustum's image hides the model behind it); None when it meets neither.

    ``direction`` need not be unit length.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / max(float(np.linalg.norm(d)), tol.min_norm)
    pixel = ray_to_pixel(plane, origin, d, width, height)
    point = model_point(caster, origin, d)
    if pixel is not None and (point is None or pixel[1] <= point[1]):
        return Pick("pixel", pixel[0])
    if point is not None:
        return Pick("point", point[0])
    return None


# ---------------------------------------------------------------- the pairs


@dataclass
class PairBook:
    """The pairs clicked so far, and the half of the next pair that waits for its other half.

    Attributes
    ----------
    uv : list of (2,) float64
        The pairs' pixels, SPEC §3.
    xyz : list of (3,) float64
        Their model points, world ENU metres.
    pending_uv, pending_xyz : (2,) or (3,) float64, or None
        A pixel (or a point) clicked whose pair is not complete yet.
    """

    uv: list[NDArray[np.float64]] = field(default_factory=list)
    xyz: list[NDArray[np.float64]] = field(default_factory=list)
    pending_uv: NDArray[np.float64] | None = None
    pending_xyz: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return len(self.uv)

    def add(self, picked: Pick) -> bool:
        """Take a click: it replaces the pending half of its kind; True when it completed a pair."""
        if picked.kind == "pixel":
            self.pending_uv = np.asarray(picked.value, dtype=np.float64)
        elif picked.kind == "point":
            self.pending_xyz = np.asarray(picked.value, dtype=np.float64)
        else:
            raise ValueError(f"unknown pick kind {picked.kind!r}")
        if self.pending_uv is None or self.pending_xyz is None:
            return False
        self.uv.append(self.pending_uv)
        self.xyz.append(self.pending_xyz)
        self.pending_uv = self.pending_xyz = None
        return True

    def undo(self) -> None:
        """Drop the pending half if there is one, else the last pair."""
        if self.pending_uv is not None or self.pending_xyz is not None:
            self.pending_uv = self.pending_xyz = None
        elif self.uv:
            self.uv.pop()
            self.xyz.pop()

    def clear(self) -> None:
        self.uv, self.xyz = [], []
        self.pending_uv = self.pending_xyz = None

    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``uv`` (N, 2) and ``xyz`` (N, 3) of the complete pairs."""
        return np.reshape(self.uv, (-1, 2)).astype(np.float64), np.reshape(self.xyz, (-1, 3)).astype(np.float64)

    def pairs(self) -> Pairs:
        """The complete pairs as :func:`sunlit.calibrate.calibrate` takes them (rows 0..N-1)."""
        from ..calibrate import Pairs

        uv, xyz = self.arrays()
        return Pairs(uv, xyz, np.arange(len(uv)))

    def csv(self) -> str:
        """The complete pairs as the CSV ``sunlit calibrate --points`` reads (``u,v,x,y,z``)."""
        uv, xyz = self.arrays()
        rows = ["u,v,x,y,z"] + [",".join(f"{x:.6f}" for x in (*p, *q)) for p, q in zip(uv, xyz)]
        return "\n".join(rows) + "\n"


def save_pairs(path: Path, book: PairBook) -> None:
    """Write ``book``'s pairs to ``path`` as ``u,v,x,y,z`` (atomically)."""
    write_text(path, book.csv())


# ---------------------------------------------------------------- the solve and its residuals


def solve(camera: Camera, pairs: Pairs, *, fit_fov: bool = False) -> tuple[Calibration | None, str]:
    """The camera from the clicked pairs, or why not, as a message (never an exception for bad pairs).

    Parameters
    ----------
    camera : Camera
        The scene's camera (its size and intrinsics; the pose is not used).
    pairs : Pairs
    fit_fov : bool
        Fit the field of view too.

    Returns
    -------
    (Calibration, summary markdown), or (None, the reason)
        The reason: fewer than six pairs, the checks ``sunlit calibrate`` makes of its CSV (the
        world points on one line, the pixels bunched), or :func:`~sunlit.calibrate.calibrate`'s
        :class:`InputError` (no pose explains them, a degenerate set).
    """
    from ..calibrate import MIN_PAIRS, check_pairs, calibrate   # the CSV's checks, shared with the CLI

    n = len(pairs.uv)
    if n < MIN_PAIRS:
        return None, f"{n} pair(s): at least {MIN_PAIRS} are needed to solve (pick {MIN_PAIRS - n} more)"
    try:
        check_pairs(pairs, camera, Path(PAIRS_SOURCE))
        calib = calibrate(camera, pairs, fit_fov=fit_fov, path=Path(PAIRS_SOURCE))
    except InputError as exc:
        return None, exc.message
    return calib, calibration_text(calib)


def reprojected(calib: Calibration, xyz: NDArray) -> NDArray[np.float64]:
    """The model points (N, 3) projected with the solved camera: (N, 2) SPEC §3 pixels, NaN behind it."""
    u, v, depth = project(calib.camera, xyz)
    uv = np.stack([u, v], axis=-1)
    uv[depth <= 0] = np.nan
    return uv


def inlier_mask(calib: Calibration, n: int) -> NDArray[np.bool_]:
    """(n,) True for the pairs ``calib`` counts as inliers (its rows are 0..n-1)."""
    mask = np.zeros(n, bool)
    mask[np.asarray(calib.inliers, dtype=np.int64)] = True
    return mask


def calibration_text(calib: Calibration) -> str:
    """The solve's summary (markdown): RMS, inliers and outliers, position, look_at, fov."""
    fmt = ", ".join
    outliers = ", ".join(f"#{k + 1}" for k in calib.outliers) or "none"
    fov = f"fov {calib.fov_deg:.2f}°" + (f" ± {calib.fov_sd_deg:.2f}° (fitted)" if "fov" in calib.fitted
                                         else " (the scene's)")
    return "  \n".join([
        f"**RMS {calib.rms_px:.2f} px** · {len(calib.inliers)} inliers, {len(calib.outliers)} outliers ({outliers})",
        f"position ({fmt(f'{x:.3f}' for x in calib.camera.position)}) m ± {calib.position_sd_m:.3f} m",
        f"look_at ({fmt(f'{x:.3f}' for x in calib.look_at)}) m", fov])


def pairs_text(book: PairBook, errors_px: NDArray | None = None, inliers: NDArray | None = None) -> str:
    """The list of pairs (markdown), with each pair's reprojection error after a solve."""
    lines = []
    for k, (p, q) in enumerate(zip(book.uv, book.xyz)):
        line = f"#{k + 1} ({p[0]:.1f}, {p[1]:.1f}) px ↔ ({q[0]:.2f}, {q[1]:.2f}, {q[2]:.2f}) m"
        if errors_px is not None:
            line += f" · {errors_px[k]:.2f} px" + ("" if inliers is None or inliers[k] else " **outlier**")
        lines.append(line)
    if book.pending_uv is not None:
        lines.append(f"waiting for the model point of pixel ({book.pending_uv[0]:.1f}, {book.pending_uv[1]:.1f})")
    if book.pending_xyz is not None:
        q = book.pending_xyz
        lines.append(f"waiting for the pixel of point ({q[0]:.2f}, {q[1]:.2f}, {q[2]:.2f}) m")
    return "  \n".join(lines) if lines else "no pairs yet"


# ---------------------------------------------------------------- the picture


def _to_picture(uv: NDArray, scale: tuple[float, float]) -> tuple[int, int]:
    """SPEC §3 pixel coordinates to OpenCV's fixed-point drawing coordinates of the picture."""
    x = (uv[0] * scale[0] - 0.5) * (1 << SHIFT)
    y = (uv[1] * scale[1] - 0.5) * (1 << SHIFT)
    return int(round(x)), int(round(y))


def draw_pairs(image: NDArray[np.uint8], uv: NDArray, *, camera_size: tuple[int, int],
               reprojected_uv: NDArray | None = None, inliers: NDArray | None = None,
               pending_uv: NDArray | None = None, caption: str | None = None) -> NDArray[np.uint8]:
    """The frame with the pairs drawn on it: each clicked pixel a ring (numbered), after a solve
    joined by a line to its reprojected model point (a dot), inliers green, outliers red.

    Parameters
    ----------
    image : (h, w, 3) uint8
        The frame as shown (any size: coordinates are scaled from the camera's to it).
    uv : (N, 2) float
        The clicked pixels, SPEC §3, in the camera's pixels.
    camera_size : (int, int)
        The camera's width and height, pixels.
    reprojected_uv : (N, 2) float, optional
        The model points projected with the solved camera (NaN: behind it, not drawn).
    inliers : (N,) bool, optional
        Which pairs the solve kept (all, when not given).
    pending_uv : (2,) float, optional
        A clicked pixel still waiting for its model point (a cross).
    caption : str, optional
        A line written along the top.

    Returns
    -------
    (h, w, 3) uint8
        A copy of ``image`` with the drawing.
    """
    out = np.ascontiguousarray(image, dtype=np.uint8).copy()
    scale = (out.shape[1] / camera_size[0], out.shape[0] / camera_size[1])
    ring, dot = MARKER_RADIUS_PX << SHIFT, DOT_RADIUS_PX << SHIFT
    uv = np.reshape(np.asarray(uv, dtype=np.float64), (-1, 2))
    keep = np.ones(len(uv), bool) if inliers is None else np.asarray(inliers, bool)
    for k, p in enumerate(uv):
        colour = PAIR_COLOUR if reprojected_uv is None else (INLIER_COLOUR if keep[k] else OUTLIER_COLOUR)
        at = _to_picture(p, scale)
        if reprojected_uv is not None and np.all(np.isfinite(reprojected_uv[k])):
            to = _to_picture(reprojected_uv[k], scale)
            cv2.line(out, at, to, colour, 1, cv2.LINE_AA, SHIFT)
            cv2.circle(out, to, dot, colour, -1, cv2.LINE_AA, SHIFT)
        cv2.circle(out, at, ring, colour, 1, cv2.LINE_AA, SHIFT)
        label = (at[0] // (1 << SHIFT) + MARKER_RADIUS_PX + 1, at[1] // (1 << SHIFT) - MARKER_RADIUS_PX - 1)
        cv2.putText(out, str(k + 1), label, cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
    if pending_uv is not None:
        x, y = _to_picture(pending_uv, scale)
        arm = (MARKER_RADIUS_PX + 2) << SHIFT
        cv2.line(out, (x - arm, y), (x + arm, y), PENDING_COLOUR, 1, cv2.LINE_AA, SHIFT)
        cv2.line(out, (x, y - arm), (x, y + arm), PENDING_COLOUR, 1, cv2.LINE_AA, SHIFT)
    if caption:
        cv2.rectangle(out, (0, 0), (out.shape[1] - 1, 16), (0, 0, 0), -1)
        cv2.putText(out, caption, (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def pairs_view(frame: NDArray[np.uint8], book: PairBook, calib: Calibration | None,
               camera_size: tuple[int, int]) -> tuple[NDArray[np.uint8], str, NDArray[np.bool_] | None]:
    """What the panel shows of the pairs: the frame with them drawn (:func:`draw_pairs`; after a solve
    with the residuals and a caption), their list (:func:`pairs_text`), and the inlier mask (None
    before a solve)."""
    uv, xyz = book.arrays()
    if calib is None:
        return (draw_pairs(frame, uv, camera_size=camera_size, pending_uv=book.pending_uv), pairs_text(book),
                None)
    again = reprojected(calib, xyz)
    inliers = inlier_mask(calib, len(uv))
    caption = f"RMS {calib.rms_px:.2f} px, {len(calib.inliers)} inliers, {len(calib.outliers)} outliers"
    picture = draw_pairs(frame, uv, camera_size=camera_size, reprojected_uv=again, inliers=inliers,
                         pending_uv=book.pending_uv, caption=caption)
    return picture, pairs_text(book, np.hypot(*(again - uv).T), inliers), inliers


def frame_image(codes: NDArray | None, camera: Camera) -> NDArray[np.uint8]:
    """The frame to pick on and draw over: its code values as 8-bit, enlarged (nearest) to about
    the viewer's frame width; black when the frame could not be read."""
    img = to_uint8(codes) if codes is not None else np.zeros((camera.height, camera.width, 3), np.uint8)
    scale = max(1, FRAME_WIDTH // img.shape[1])
    return np.repeat(np.repeat(img, scale, axis=0), scale, axis=1) if scale > 1 else img


# ---------------------------------------------------------------- the panel


class CalibratePanel:
    """The Calibrate folder of one viewer page: picking pairs, solving, saving and writing the pose;
    the pairs drawn on the frame (in the folder, and on the frustum while picking) and in 3D.

    Parameters
    ----------
    server : viser.ViserServer
    camera : Camera
        The scene's camera (its size and intrinsics are what a solve starts from).
    caster : RayCaster
        The site mesh's ray caster (read only: safe beside the viewer's worker).
    frustum : viser.CameraFrustumHandle
        The frustum that shows the frame in the 3D scene: pixels are picked on its image plane.
    scene_file : Path
        The scene's ``scene.toml``, which "write to scene.toml" changes.
    show_on_frustum : callable
        Puts a picture (H, W, 3) uint8 on the frustum.
    marker_m : float
        The size of the picked model points in the 3D scene, metres.
    """

    def __init__(self, server: viser.ViserServer, camera: Camera, caster: RayCaster,
                 frustum: viser.CameraFrustumHandle, scene_file: Path, *,
                 show_on_frustum: Callable[[NDArray[np.uint8]], None], marker_m: float = 0.1):
        self.server, self.camera, self.caster, self.frustum = server, camera, caster, frustum
        self.scene_file = Path(scene_file)
        self.show_on_frustum = show_on_frustum
        self.marker_m = marker_m
        self.book = PairBook()
        self.calib: Calibration | None = None
        self._changes = 0                        # bumped on every change of the pairs: a solve of old pairs is dropped
        self._solving = False
        self._lock = threading.RLock()
        self._frame = frame_image(None, camera)
        self._shown: NDArray[np.uint8] | None = None     # what the viewer puts on the frustum when not picking
        self._base_scale = frustum.scale
        self._points: viser.PointCloudHandle | None = None       # the picked model points in 3D
        self._solved: viser.CameraFrustumHandle | None = None    # the solved camera
        self._on_click = self._guarded(self._clicked)
        self._layout()

    def _layout(self) -> None:
        gui = self.server.gui
        with gui.add_folder(CALIBRATE_FOLDER, expand_by_default=False):
            gui.add_markdown(HELP)
            self.picking = gui.add_checkbox("pick pairs", initial_value=False,
                                            hint="clicks in the 3D view pick a pixel of the frame (on the "
                                                 "frustum) or a point of the model")
            self.frame_size = gui.add_slider("frame size in 3D", min=1.0, max=6.0, step=0.5, initial_value=1.0,
                                             hint="enlarge the frustum and its frame for precise clicks")
            self.pairs_list = gui.add_markdown(pairs_text(self.book))
            edit = gui.add_button_group("pairs", ("undo last", "clear"))
            self.fit_fov = gui.add_checkbox("fit field of view", initial_value=False,
                                            hint="fit the focal length too (sunlit calibrate --fit-fov)")
            solve_button = gui.add_button("solve", hint="the camera from the pairs (six or more)")
            self.message = gui.add_markdown("")
            self.picture = gui.add_image(self._frame, label="pairs and residuals (green: inlier, red: outlier)",
                                         format="png")
            self.csv_path = gui.add_text("pairs file", initial_value=str(self.scene_file.parent / PAIRS_FILE),
                                         hint="u,v,x,y,z as sunlit calibrate --points reads; relative to the "
                                              "scene's folder")
            save_button = gui.add_button("save pairs CSV")
            self.write_button = gui.add_button("write to scene.toml", disabled=True,
                                               hint="the solved pose (and fov) into [camera], comments kept")
        self.picking.on_update(self._guarded(lambda _: self._set_picking(bool(self.picking.value))))
        self.frame_size.on_update(self._guarded(lambda _: self._resize()))
        edit.on_click(self._guarded(lambda ev: self.edit(ev.target.value)))
        solve_button.on_click(self._guarded(lambda _: self.solve_pairs()))
        save_button.on_click(self._guarded(lambda _: self.save()))
        self.write_button.on_click(self._guarded(lambda _: self.write()))

    def _guarded(self, action: Callable[[Any], None]) -> Callable[[Any], None]:
        """``action`` as a viser callback: an error becomes the panel's message (the trace goes to the
        terminal), never an end of the page."""
        def run(event: Any) -> None:
            try:
                action(event)
            except Exception as exc:
                traceback.print_exc(file=sys.stderr)
                self.message.content = f"**internal error:** {type(exc).__name__}: {exc}"
        return run

    # ------------------------------------------------------------------ picking

    def _set_picking(self, on: bool) -> None:
        scene = self.server.scene
        scene.remove_click_callback(self._on_click)
        if on:
            scene.on_click()(self._on_click)
        self.refresh()

    def _resize(self) -> None:
        scale = np.asarray(self._base_scale, dtype=np.float64) * float(self.frame_size.value)
        self.frustum.scale = float(scale) if scale.ndim == 0 else tuple(scale.tolist())

    def plane(self) -> FramePlane:
        """The frustum's image plane as it is drawn now."""
        f = self.frustum
        return frustum_plane(f.position, tf.SO3(np.asarray(f.wxyz)).as_matrix(), fov=f.fov, aspect=f.aspect,
                             scale=f.scale)

    def _clicked(self, event: Any) -> None:
        self.click(event.ray_origin, event.ray_direction)

    def click(self, origin: ArrayLike, direction: ArrayLike) -> Pick | None:
        """A click's ray (world ENU) while picking: a pixel or a model point for the pairs."""
        got = pick(self.plane(), self.caster, origin, direction, self.camera.width, self.camera.height)
        if got is None:
            self.message.content = "the click met neither the frame (on the frustum) nor the model"
            return None
        with self._lock:
            completed = self.book.add(got)
            self._changed()
        if completed:
            self.message.content = f"pair #{len(self.book)} added"
        elif got.kind == "pixel":
            self.message.content = "pixel picked: now click the same point on the model"
        else:
            self.message.content = "model point picked: now click the same point in the frame"
        self.refresh()
        return got

    def edit(self, what: str) -> None:
        """``"undo last"`` or ``"clear"`` the pairs."""
        with self._lock:
            if what == "clear":
                self.book.clear()
            else:
                self.book.undo()
            self._changed()
        self.message.content = ""
        self.refresh()

    def _changed(self) -> None:
        self._changes += 1
        self.calib = None

    # ------------------------------------------------------------------ solve, save, write

    def solve_pairs(self) -> Calibration | None:
        """Solve the camera from the pairs (the panel's message says how well, or why not)."""
        with self._lock:
            if self._solving:
                return None
            self._solving = True
            pairs, changes = self.book.pairs(), self._changes
        try:
            self.message.content = "solving ..."
            calib, text = solve(self.camera, pairs, fit_fov=bool(self.fit_fov.value))
        finally:
            with self._lock:
                self._solving = False
        with self._lock:
            if changes != self._changes:
                self.message.content = "the pairs changed while solving: solve again"
                return None
            self.calib = calib
        self.message.content = text if calib is not None else f"**cannot solve:** {text}"
        self.refresh()
        return calib

    def save(self, path: Path | None = None) -> Path | None:
        """Write the pairs as ``u,v,x,y,z`` to ``path`` (default: the "pairs file" field)."""
        path = Path(path if path is not None else self.csv_path.value.strip())
        if not path.is_absolute():
            path = self.scene_file.parent / path
        with self._lock:
            if not len(self.book):
                self.message.content = "no pairs to save yet"
                return None
            book = PairBook(list(self.book.uv), list(self.book.xyz))
        try:
            save_pairs(path, book)
        except OSError as exc:
            self.message.content = f"**cannot save** `{path}`: {exc.strerror or exc}"
            return None
        self.message.content = f"{len(book)} pairs saved to `{path}` (sunlit calibrate SCENE --points {path.name})"
        return path

    def write(self) -> bool:
        """Put the solved pose (and a fitted fov) into ``scene.toml``'s ``[camera]``, comments kept."""
        from ..calibrate import write_pose

        calib = self.calib
        if calib is None:
            self.message.content = "solve first: there is no calibration to write"
            return False
        try:
            write_pose(self.scene_file, calib)
        except (OSError, ValueError, KeyError) as exc:
            self.message.content = f"**cannot write** `{self.scene_file}`: {exc}"
            return False
        self.message.content = (f"pose written to `{self.scene_file}`; this viewer keeps the camera it started "
                                "with: run `sunlit view` again to use it")
        return True

    # ------------------------------------------------------------------ what is shown

    def show_frame(self, codes: NDArray | None, shown: NDArray[np.uint8]) -> None:
        """The viewer shows a frame: ``codes`` (H, W, 3) its code values (None: unreadable), ``shown``
        the viewer's picture of it for the frustum (shown there while not picking)."""
        with self._lock:
            self._frame = frame_image(codes, self.camera)
            self._shown = shown
        self.refresh(markers=False)

    def refresh(self, *, markers: bool = True) -> None:
        """Redraw the picture, the list of pairs, the frustum's image and (``markers``) the 3D markers."""
        with self._lock:
            book, calib, shown = self.book, self.calib, self._shown
            picture, text, inliers = pairs_view(self._frame, book, calib, (self.camera.width, self.camera.height))
            if markers:
                self._show_3d(book.arrays()[1], book.pending_xyz, inliers, calib)
        self.picture.image = picture
        self.pairs_list.content = text
        self.write_button.disabled = calib is None
        if self.picking.value:
            self.show_on_frustum(picture)
        elif shown is not None:
            self.show_on_frustum(shown)

    def _show_3d(self, xyz: NDArray, pending: NDArray | None, inliers: NDArray | None,
                 calib: Calibration | None) -> None:
        """The picked model points (coloured as in the picture) and the solved camera's frustum."""
        scene = self.server.scene
        colours = np.tile(np.array(PAIR_COLOUR, np.uint8), (len(xyz), 1))
        if inliers is not None:
            colours[inliers], colours[~inliers] = INLIER_COLOUR, OUTLIER_COLOUR
        if pending is not None:
            xyz, colours = np.vstack([xyz, pending]), np.vstack([colours, np.array([PENDING_COLOUR], np.uint8)])
        if self._points is not None:
            self._points.remove()
            self._points = None
        if len(xyz):
            self._points = scene.add_point_cloud("/calibrate/points", xyz.astype(np.float32), colours,
                                                 point_size=self.marker_m, point_shape="circle")
        if self._solved is not None:
            self._solved.remove()
            self._solved = None
        if calib is not None:
            cam = calib.camera
            self._solved = scene.add_camera_frustum(
                "/calibrate/solved", fov=float(2.0 * np.arctan(cam.height / 2.0 / cam.fy)),
                aspect=cam.width / cam.height, scale=self.frustum.scale, color=SOLVED_FRUSTUM_COLOUR,
                wxyz=tf.SO3.from_matrix(cam.rotation).wxyz, position=cam.position)
