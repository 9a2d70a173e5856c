"""``sunlit export --format usd``: the light, the site, the camera and the objects as a USD stage (SPEC §14).

``DIR/scene.usda``: ``upAxis = "Z"``, ``metersPerUnit = 1``, ENU; one time
code per frame (the frame index). ``/World/Sun`` is a ``DistantLight``
whose local +Z points at the sun at every time code (it emits along -Z),
``inputs:normalize = true`` (so that, in UsdLux's terms, its intensity is
the irradiance it gives, not its disc's radiance), ``inputs:intensity`` the
largest channel of ``Pd`` and ``inputs:color`` ``Pd`` over it (camera
units; with ``[camera] exposure_ev`` or ``reference_luminance`` also
``sunlit:illuminanceLux`` and the layer's ``customLayerData``), and
``inputs:angle`` the sun's 0.53 degrees.
``/World/Sky`` is a ``DomeLight`` whose ``inputs:texture:file`` is, per
time code, the frame's re-lit panorama (``DIR/dome/NNNN.exr``, linear,
camera units, the sun's disc replaced by the sky around it), turned by its
transform from UsdLux's Y-pole latlong convention into the Z-up ENU stage
at the panorama's heading (:func:`dome_rotation`). Its variant set ``dome``
chooses ``panorama`` (that, the default) or ``sky`` (``NNNN_sky.exr``:
the sky alone above the horizon, :func:`sky_panorama`), the better dome
where the site's meshes are rendered too. ``/World/Site``
and ``/World/Objects/*`` are the meshes, their albedo per face as
``displayColor`` and a ``UsdPreviewSurface`` each (``/World/Looks``), the
objects with their smooth normals; ``/World/Camera`` the camera with its
intrinsics. The first frame's values are also the attributes' defaults, for
clients that read no time samples (Blender's importer reads a dome at time
code 0 only).

usd-core (``pxr``) writes it; it is imported only here.
"""

from __future__ import annotations

import functools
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


@functools.cache
def _sky_lookup(height: int, heading_deg: float) -> tuple[NDArray, NDArray[np.bool_]]:
    """For a (height, 2 height) panorama: each pixel's fractional (row, column) in the sky-bin grid,
    measured from bin centres (columns padded by one on each side), and whether it looks above the
    horizon."""
    from .conventions import equirect_directions
    from .transfer import sky_bin_coordinates

    d = equirect_directions(height, heading_deg).reshape(-1, 3)
    row, col = sky_bin_coordinates(d)
    return np.stack([row - 0.5, col - 0.5 + 1.0]), d[:, 2] > 0


def sky_panorama(sky: NDArray, ambient: NDArray, relit: NDArray, heading_deg: float) -> NDArray[np.float32]:
    """The ``sky`` dome: above the horizon the sky alone (``SunState.sky``, radiance per unit ``Pa`` per
    upper bin, times ``Pa``, bilinear between bin centres), below it the re-lit panorama ``relit``. With the
    site's meshes in the stage this is the dome a path tracer wants: the buildings the capture point saw
    are geometry there, not texture (Blender's statue came out 0-4 % dark and blue-poor under the
    ``panorama`` dome, and at a median ratio of 1.00 per channel under this one)."""
    from scipy.ndimage import map_coordinates

    from .transfer import SKY_BINS_COLS, SKY_BINS_ROWS, upper_bins

    h = relit.shape[0]
    grid = np.zeros((SKY_BINS_ROWS * SKY_BINS_COLS, 3))
    grid[upper_bins()] = np.asarray(sky) * np.asarray(ambient)[None, :]
    grid = grid.reshape(SKY_BINS_ROWS, SKY_BINS_COLS, 3)
    last_upper = SKY_BINS_ROWS // 2 - 1
    grid[last_upper + 1:] = grid[last_upper]                  # no dark band where the bins meet the horizon
    grid = np.concatenate([grid[:, -1:], grid, grid[:, :1]], axis=1)      # azimuth wraps
    coords, up = _sky_lookup(h, float(heading_deg))
    out = relit.reshape(-1, 3).copy()
    for c in range(3):
        out[up, c] = map_coordinates(grid[..., c], coords[:, up], order=1, mode="nearest")
    return out.reshape(relit.shape).astype(np.float32)


def _pxr():
    try:
        from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt
    except ImportError:
        raise InputError(None, "--format", "usd export needs usd-core (pip install usd-core)") from None
    return Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt


def _mesh(stage, UsdGeom, Vt, path: str, vertices: NDArray, faces: NDArray, colours: NDArray,
          normals: NDArray | None = None):
    """A triangle mesh with its per-face albedo as ``displayColor`` (uniform) and, when given, its
    smooth-shading vertex normals."""
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, np.int32).ravel()))
    mesh.CreateSubdivisionSchemeAttr("none")
    if normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    pv = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.uniform)
    pv.Set(Vt.Vec3fArray.FromNumpy(np.asarray(colours, np.float32)))
    return mesh


def _material(stage, Sdf, UsdShade, Gf, path: str, colours: NDArray, roughness: float | None,
              metallic: float):
    """A ``UsdPreviewSurface``: the albedo as ``diffuseColor`` (a constant where the faces share one, else
    read from ``displayColor``); sunlit's Lambertian surfaces as roughness 1 with ``ior = 1`` (no
    specular: F0 = ((ior - 1) / (ior + 1))^2 = 0), glossy ones with their roughness and metallic and
    ``ior = 1.5`` (F0 = 0.04, glTF's and sunlit's)."""
    mat = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    colours = np.asarray(colours, np.float64)
    diffuse = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    if np.ptp(colours, axis=0).max() < 1e-6:
        diffuse.Set(Gf.Vec3f(*colours[0].tolist()))
    else:
        reader = UsdShade.Shader.Define(stage, f"{path}/DisplayColor")
        reader.CreateIdAttr("UsdPrimvarReader_float3")
        reader.CreateInput("varname", Sdf.ValueTypeNames.Token).Set("displayColor")
        diffuse.ConnectToSource(reader.CreateOutput("result", Sdf.ValueTypeNames.Float3))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0 if roughness is None else float(roughness))
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0 if roughness is None else float(metallic))
    shader.CreateInput("ior", Sdf.ValueTypeNames.Float).Set(1.0 if roughness is None else 1.5)
    mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return mat


def _bind(UsdShade, mesh, mat) -> None:
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)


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


DOME_VARIANTS = ("panorama", "sky")


class UsdExport:
    """``DIR/scene.usda`` (and ``DIR/dome/NNNN.exr``, ``NNNN_sky.exr``), one frame at a time
    (:class:`sunlit.export.Exporter` drives it, with its :class:`~sunlit.export.ExportContext`): :meth:`frame` authors the frame's time samples and
    writes its dome textures, :meth:`close` the dome's variants, the meshes, the camera and the file."""

    def __init__(self, ctx):
        from .export import units_record

        self.pxr = _pxr()
        Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt = self.pxr
        self.ctx = ctx
        self.runner, self.out = ctx.runner, ctx.out
        (self.out / "dome").mkdir(parents=True, exist_ok=True)
        self.stage = stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        self.photo = ctx.photo
        layer_data = {"sunlit:units": units_record(self.photo)["light"]}
        if self.photo is not None:
            layer_data["sunlit:photometric_source"] = self.photo["source"]
            layer_data["sunlit:lux_per_unit_at_0_stops"] = float(self.photo["lux_per_unit_at_0_stops"])
        stage.GetRootLayer().customLayerData = layer_data
        stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
        sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
        sun.CreateAngleAttr(SUN_ANGLE_DEG)
        sun.CreateNormalizeAttr(True)    # UsdLux: a normalized DistantLight's intensity is the irradiance it gives
        self.orient = UsdGeom.Xformable(sun).AddOrientOp()
        self.intensity, self.colour = sun.CreateIntensityAttr(), sun.CreateColorAttr()
        self.lux = (sun.GetPrim().CreateAttribute("sunlit:illuminanceLux", Sdf.ValueTypeNames.Float)
                    if self.photo else None)
        self.textures: list[tuple[int, dict[str, str]]] = []

    def frame(self, row: dict[str, Any], sun: NDArray, relit: NDArray | None) -> None:
        from .export import LUMA, frame_light, lux_per_unit

        Gf, Sdf, Usd = self.pxr[:3]
        i = int(row["frame"])
        self.orient.Set(Gf.Quatf(*sun_orientation(sun)), Usd.TimeCode(i))
        light = frame_light(row)
        if relit is None or light is None:                     # no light this frame
            return
        pa, pd = light
        peak = float(max(pd.max(), 1e-12))
        self.intensity.Set(peak, Usd.TimeCode(i))
        self.colour.Set(Gf.Vec3f(*(pd / peak).tolist()), Usd.TimeCode(i))
        if self.lux is not None:
            self.lux.Set(float(LUMA @ pd) * lux_per_unit(self.runner.scene, self.photo, i), Usd.TimeCode(i))
        runner = self.runner
        sky = sky_panorama(runner.sun_state(sun).sky, pa, relit, runner.scene.envmap.heading_deg)
        names = {"panorama": f"dome/{i:04d}.exr", "sky": f"dome/{i:04d}_sky.exr"}
        write_exr(self.out / names["panorama"], relit, half=True)
        write_exr(self.out / names["sky"], sky, half=True)
        self.textures.append((i, names))

    def _dome(self) -> None:
        """``/World/Sky`` with its ``dome`` variant set over the textures written."""
        Gf, Sdf, Usd, UsdGeom, UsdLux = self.pxr[:5]
        dome = UsdLux.DomeLight.Define(self.stage, "/World/Sky")
        dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
        m = np.eye(4)
        m[:3, :3] = dome_rotation(float(self.runner.scene.envmap.heading_deg)).T      # USD's row-vector matrices
        UsdGeom.Xformable(dome).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
        dome.CreateIntensityAttr(1.0)
        variants = dome.GetPrim().GetVariantSets().AddVariantSet("dome")
        for name in DOME_VARIANTS:
            variants.AddVariant(name)
            variants.SetVariantSelection(name)
            with variants.GetVariantEditContext():
                texture = dome.CreateTextureFileAttr()
                for n, (i, names) in enumerate(sorted(self.textures)):
                    texture.Set(Sdf.AssetPath(names[name]), Usd.TimeCode(i))
                    if n == 0:
                        texture.Set(Sdf.AssetPath(names[name]))   # the default, for clients that read no samples
        variants.SetVariantSelection(DOME_VARIANTS[0])

    def close(self, rows: list[dict[str, Any]]) -> str:
        Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt = self.pxr
        frames = [int(r["frame"]) for r in rows]
        self.stage.SetStartTimeCode(min(frames, default=0))
        self.stage.SetEndTimeCode(max(frames, default=0))
        if frames:                                             # the first frame's sun is also the default
            self.orient.Set(self.orient.Get(min(frames)))
        if self.textures:                                      # and the first lit frame's light
            first = min(i for i, _ in self.textures)
            for attr in (self.intensity, self.colour, self.lux):
                if attr is not None:
                    attr.Set(attr.Get(first))
        self._dome()
        _geometry((Gf, Sdf, UsdGeom, UsdShade, Vt), self.stage, self.runner, self.ctx.site_albedo)
        path = self.out / "scene.usda"
        with atomic_path(path) as tmp:
            self.stage.GetRootLayer().Export(str(tmp))
        return f"wrote {path} (DistantLight, DomeLight textures in {self.out / 'dome'})"


def _geometry(pxr, stage, runner, site_albedo: NDArray) -> None:
    """``/World/Site`` (with its per-face albedo), ``/World/Objects/*`` with their materials
    (``/World/Looks``), ``/World/Camera``."""
    from .export import object_parts

    Gf, Sdf, UsdGeom, UsdShade, Vt = pxr
    scene = runner.scene
    site = _mesh(stage, UsdGeom, Vt, "/World/Site", scene.mesh.vertices, scene.mesh.faces, site_albedo)
    _bind(UsdShade, site, _material(stage, Sdf, UsdShade, Gf, "/World/Looks/Site", site_albedo, None, 0.0))
    for part in object_parts(runner.placed):
        name = f"Object_{part.index}"
        mesh = _mesh(stage, UsdGeom, Vt, f"/World/Objects/{name}", part.vertices, part.faces, part.face_albedo,
                     part.normals)
        _bind(UsdShade, mesh, _material(stage, Sdf, UsdShade, Gf, f"/World/Looks/{name}", part.face_albedo,
                                        part.roughness, part.metallic))
    _camera(stage, UsdGeom, Gf, scene.camera.camera)


__all__ = ["UsdExport", "sun_orientation", "dome_rotation", "sky_panorama", "SUN_ANGLE_DEG", "DOME_VARIANTS"]
