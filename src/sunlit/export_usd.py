"""``sunlit export --format usd``: the light, the site, the camera and the objects as a USD stage (SPEC §14).

``DIR/scene.usda``: ``upAxis = "Z"``, ``metersPerUnit = 1``, ENU; one time
code per frame (the frame index). ``/World/Sun`` is a ``DistantLight``
whose local +Z points at the sun at every time code (it emits along -Z),
``inputs:intensity`` the largest channel of ``Pd`` and ``inputs:color``
``Pd`` over it (camera units), ``inputs:angle`` the sun's 0.53 degrees.
``/World/Sky`` is a ``DomeLight`` whose ``inputs:texture:file`` is, per
time code, the frame's re-lit panorama (``DIR/dome/NNNN.exr``, linear,
camera units, the sun's disc replaced by the sky around it), turned by its
transform from UsdLux's Y-pole latlong convention into the Z-up ENU stage
at the panorama's heading (:func:`dome_rotation`). ``/World/Site``
and ``/World/Objects/*`` are the meshes (the objects with their albedo as
``displayColor``), ``/World/Camera`` the camera with its intrinsics.

usd-core (``pxr``) writes it; it is imported only here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .io.atomic import atomic_path
from .io.images import write_exr
from .validate import InputError

SUN_ANGLE_DEG = 0.53
APERTURE_MM = 36.0          # the camera's horizontal aperture; the focal length follows from fx


def sun_orientation(sun_dir: NDArray) -> tuple[float, float, float, float]:
    """(w, x, y, z) unit quaternion turning local +Z onto ``sun_dir`` by the shortest arc."""
    z = np.array([0.0, 0.0, 1.0])
    d = np.asarray(sun_dir, np.float64) / np.linalg.norm(sun_dir)
    c = float(z @ d)
    if c < -1.0 + 1e-12:                           # straight down: half a turn about x
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross(z, d)
    w = np.sqrt((1.0 + c) / 2.0)
    xyz = axis / (2.0 * w)
    return (float(w), float(xyz[0]), float(xyz[1]), float(xyz[2]))


def dome_rotation(heading_deg: float) -> NDArray[np.float64]:
    """(3, 3) turning a ``DomeLight``'s local frame into world ENU (``world = R @ local``) so that its
    latlong texture, in UsdLux's (OpenEXR's) convention (pole +Y; latitude 0, longitude 0 along +Z,
    longitude pi/2 along +X; the image's left edge at longitude +pi), shows sunlit's panorama where it
    belongs: SPEC §3's column ``c`` at azimuth ``2 pi ((c + 0.5) / W - 0.5) + heading``, so azimuth
    ``heading - longitude``."""
    h = np.radians(heading_deg)
    base = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])     # heading 0: (x, y, z) -> (-x, z, y)
    turn = np.array([[np.cos(h), np.sin(h), 0.0], [-np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])  # azimuth + h
    return turn @ base


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, Vt
    except ImportError:
        raise InputError(None, "--format", "usd export needs usd-core (pip install usd-core)") from None
    return Gf, Sdf, Usd, UsdGeom, UsdLux, Vt


def _mesh(stage, UsdGeom, Vt, Gf, path: str, vertices: NDArray, faces: NDArray, colours: NDArray | None = None):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, np.int32).ravel()))
    mesh.CreateSubdivisionSchemeAttr("none")
    if colours is not None:
        pv = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
        pv.Set(Vt.Vec3fArray.FromNumpy(np.asarray(colours, np.float32)))
    return mesh


def _camera(stage, UsdGeom, Gf, cam) -> None:
    c = UsdGeom.Camera.Define(stage, "/World/Camera")
    r = np.asarray(cam.rotation, np.float64)          # columns: x right, y down, z forward (ENU)
    usd_axes = np.stack([r[:, 0], -r[:, 1], -r[:, 2]], axis=1)   # a USD camera: x right, y up, looking along -z
    m = np.eye(4)
    m[:3, :3] = usd_axes.T                             # USD matrices are row-vector: rows are the axes
    m[3, :3] = cam.position
    UsdGeom.Xformable(c).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
    c.CreateHorizontalApertureAttr(APERTURE_MM)
    c.CreateVerticalApertureAttr(APERTURE_MM * cam.height / cam.width)
    c.CreateFocalLengthAttr(float(cam.fx * APERTURE_MM / cam.width))
    c.CreateClippingRangeAttr(Gf.Vec2f(0.05, 10000.0))


def export_usd(runner, rows: list[dict[str, Any]], out: Path) -> Path:
    """``DIR/scene.usda`` (and ``DIR/dome/NNNN.exr``) for ``runner``'s scene and the estimate ``rows``."""
    from .export import row_light
    from .pipeline import frame_suns

    Gf, Sdf, Usd, UsdGeom, UsdLux, Vt = _pxr()
    scene = runner.scene
    out = Path(out)
    (out / "dome").mkdir(parents=True, exist_ok=True)
    suns = frame_suns(scene)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    frames = [int(r["frame"]) for r in rows]
    stage.SetStartTimeCode(min(frames, default=0))
    stage.SetEndTimeCode(max(frames, default=0))
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateAngleAttr(SUN_ANGLE_DEG)
    orient = UsdGeom.Xformable(sun).AddOrientOp()
    intensity, colour = sun.CreateIntensityAttr(), sun.CreateColorAttr()
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
    m = np.eye(4)
    m[:3, :3] = dome_rotation(float(scene.envmap.heading_deg)).T          # USD's row-vector matrices
    UsdGeom.Xformable(dome).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
    texture = dome.CreateTextureFileAttr()
    for row in rows:
        t = Usd.TimeCode(int(row["frame"]))
        i = int(row["frame"])
        pa, pd = row_light(row)
        orient.Set(Gf.Quatf(*sun_orientation(suns[i])), t)
        if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pd))):
            continue
        peak = float(max(pd.max(), 1e-12))
        intensity.Set(peak, t)
        colour.Set(Gf.Vec3f(*(pd / peak).tolist()), t)
        rel = f"dome/{i:04d}.exr"
        write_exr(out / rel, runner.relit_panorama(suns[i], pa, pd), half=True)
        texture.Set(Sdf.AssetPath(rel), t)
    _mesh(stage, UsdGeom, Vt, Gf, "/World/Site", scene.mesh.vertices, scene.mesh.faces)
    placed = runner.placed
    if placed is not None:
        for k in np.unique(placed.object_of_face):
            sel = placed.object_of_face == k
            used, faces = np.unique(placed.mesh.faces[sel], return_inverse=True)
            _mesh(stage, UsdGeom, Vt, Gf, f"/World/Objects/Object_{k}", placed.mesh.vertices[used],
                  faces.reshape(-1, 3), placed.face_albedo[sel])
    _camera(stage, UsdGeom, Gf, scene.camera.camera)
    path = out / "scene.usda"
    with atomic_path(path) as tmp:
        stage.GetRootLayer().Export(str(tmp))
    return path


__all__ = ["export_usd", "sun_orientation", "dome_rotation", "SUN_ANGLE_DEG"]
