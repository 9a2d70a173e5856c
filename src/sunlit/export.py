"""``sunlit export``: the estimated light in the terms other tools take (SPEC §14), first ``lighting.json``.

Per frame: the sun (its direction in ENU and in glTF's and three.js's Y-up
axes, its irradiance ``Pd``), the sky alone and the re-lit environment as
order-2 spherical harmonics in three.js ``SphericalHarmonics3``'s basis and
order, and, with objects, the probe grid's SH9. Every convention is written
into the file.

Conventions
-----------
- Y-up axes: ``(x, y, z)_yup = (x_e, z_e, -y_e)`` (east, up, south): glTF's
  and three.js's, with -z_yup pointing north.
- SH9 are *radiance* coefficients ``L_lm = integral of L(w) Y_lm(w) dw``, basis
  ``Y00 = 0.282095``, ``Y1-1 = 0.488603 y``, ``Y10 = 0.488603 z``,
  ``Y11 = 0.488603 x``, ``Y2-2 = 1.092548 xy``, ``Y2-1 = 1.092548 yz``,
  ``Y20 = 0.315392 (3z^2 - 1)``, ``Y21 = 1.092548 xz``,
  ``Y22 = 0.546274 (x^2 - y^2)`` over Y-up directions, so that three.js's
  ``getIrradianceAt(n)`` gives the irradiance on a surface facing ``n``.
- Units: camera units (the linear values the camera's tone curve decodes
  to), for ``Pa``, ``Pd`` and the SH alike.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .conventions import equirect_directions, equirect_solid_angle
from .io.atomic import write_text
from .probes import SH_CONVOLUTION, sh_basis, sphere_directions
from .sky import bin_solid_angles
from .transfer import sky_bin_directions, upper_bins
from .validate import InputError

FORMAT = "sunlit-lighting/1"
FORMATS = ("json", "exr", "usd", "gltf")
LAYER_CHANNELS = ["R", "G", "B", "A", "shadow.R", "shadow.G", "shadow.B", "mask"]
ENU_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Filament's shader-ready irradiance SH from this file's radiance SH9: basis constant x cosine lobe / pi
FILAMENT_FACTORS = (0.282095, 0.325735, 0.325735, 0.325735, 0.273137, 0.273137, 0.078848, 0.273137, 0.136569)
CONDON_SHORTLEY = (1, -1, 1, -1, 1, -1, 1, -1, 1)       # ARCore's and Filament's radiance SH: these signs

CONVENTIONS = {
    "axes_enu": "x east, y true north, z up (metres)",
    "axes_y_up": "glTF / three.js: (x, y, z)_yup = (x_enu, z_enu, -y_enu); -z_yup is north",
    "sun.direction": "unit vector from the scene towards the sun (light travels along its negative)",
    "sun.irradiance": "Pd: irradiance of the sun on a surface facing it, camera units, RGB",
    "sh9": ("radiance SH coefficients L_lm = integral L(w) Y_lm(w) dw, [[r, g, b] x 9] in three.js "
            "SphericalHarmonics3 order and basis (Y00; Y1-1 y, Y10 z, Y11 x; Y2-2 xy, Y2-1 yz, Y20 3z^2-1, "
            "Y21 xz, Y22 x^2-y^2; constants 0.282095, 0.488603, 1.092548, 0.315392, 0.546274) over Y-up "
            "directions: SphericalHarmonics3.fromArray(flat).getIrradianceAt(n) is the irradiance"),
    "sky.sh9": "the sky alone: sun excluded, nothing below the horizon; its irradiance at n = up is about Pa",
    "environment.sh9": "the panorama re-lit for the frame, at its capture point, sun excluded",
    "probes": "irradiance probes: positions in Y-up metres, sh9 each (the light at that point, objects absent)",
    "units": ("camera units: the linear values the camera's tone curve decodes code values to; with [camera] "
              "exposure_ev or reference_luminance, units.photometric and each frame's lux_per_unit give lux"),
    "arcore_filament": ("Filament's IndirectLight::Builder::irradiance(3, sh) takes SH pre-scaled for its shader "
                        "(Irradiance_SphericalHarmonics: iblSH[0] + iblSH[1] y + iblSH[2] z + iblSH[3] x + iblSH[4] yx "
                        "+ iblSH[5] yz + iblSH[6] (3z^2 - 1) + iblSH[7] zx + iblSH[8] (x^2 - y^2), which returns E/pi): "
                        "iblSH[k] = F[k] * sh9[k] with F = " + ", ".join(f"{v:.6f}" for v in FILAMENT_FACTORS) + " "
                        "(basis constant times the band's cosine lobe pi, 2pi/3, pi/4, over pi). ARCore's "
                        "environmental HDR SH and Filament's own radiance SH use the Condon-Shortley phase: their "
                        "coefficients 1, 3, 5, 7 (y, x, yz, xz) are this file's negated, which is why ARCore's "
                        "factors for Filament carry minus signs there (Sceneform's ARCore-to-Filament conversion also "
                        "swaps coefficients 6 and 7: check the order your ARCore release documents). Axes are the "
                        "same Y-up ones"),
    "webxr": ("XRLightProbe.sphericalHarmonicsCoefficients is 27 floats, coefficient-major [r0, g0, b0, r1, ...], "
              "the same basis as three.js: this file's sh9 flattened"),
}


LUMA = np.array([0.2126, 0.7152, 0.0722])      # luminance of linear Rec. 709 / sRGB primaries
SATURATION_CD_M2_AT_EV0 = 1.2                   # ISO 12232 saturation: 78 / (ISO 100 * q 0.65) cd/m^2 at EV100 0


def photometry(scene) -> dict[str, Any] | None:
    """How camera units become lux (and cd/m^2), from ``[camera] exposure_ev`` or ``reference_luminance``:
    ``{"source", ..., "lux_per_unit_at_0_stops"}``, or None without either (the export stays in camera
    units). :func:`lux_per_unit` gives a frame's factor.

    A camera unit is a decoded linear code value. At EV100 ``E`` the clip code (decoding to 1 with the
    built-in curves; a response-curve file's last value otherwise) is the saturation luminance ``1.2 * 2^E`` cd/m^2 (ISO 12232's saturation-based speed with a lens
    transmittance of 0.65, as Filament and Frostbite expose); a white Lambertian surface reading ``P/pi``
    under irradiance ``P`` (SPEC §1) is then lit by ``1.2 * 2^E * P`` lux, and radiance in camera units
    times the same factor is luminance in cd/m^2. A reference instead gives the factor directly:
    ``cd_m2`` over the box's mean decoded luminance (Rec. 709 weights)."""
    ph = scene.camera.photometry
    if ph is None:
        return None
    if ph.exposure_ev is not None:               # the clip code is the saturation luminance
        clip = float(scene.camera.tone_curve.decode(np.ones(1, np.float32))[0])
        base = SATURATION_CD_M2_AT_EV0 * 2.0 ** ph.exposure_ev / clip
        how: dict[str, Any] = {"source": "exposure_ev", "exposure_ev": ph.exposure_ev}
    else:
        base = _reference_scale(scene, ph) * 2.0 ** (scene.frames.frames[ph.reference_frame].exposure_stops or 0.0)
        how = {"source": "reference_luminance", "frame": ph.reference_frame, "box": list(ph.reference_box),
               "cd_m2": ph.reference_cd_m2}
    how["lux_per_unit_at_0_stops"] = base
    return how


def lux_per_unit(scene, photo: dict[str, Any], frame: int) -> float:
    """Frame ``frame``'s factor: a frame ``stops`` brighter than its neighbours (the timestamps CSV's
    ``exposure``) gets ``2^-stops`` of it."""
    return float(photo["lux_per_unit_at_0_stops"] * 2.0 ** -(scene.frames.frames[frame].exposure_stops or 0.0))


def _reference_scale(scene, ph) -> float:
    """cd/m^2 per camera unit at the reference frame: its measured luminance over the box's mean."""
    from .pipeline import frame_source

    for i, (_, codes, error) in enumerate(frame_source(scene)):
        if i < ph.reference_frame:
            continue
        if codes is None:
            raise InputError(scene.file, "camera.reference_luminance.frame",
                             f"frame {i} cannot be read ({error})")
        x0, y0, x1, y1 = ph.reference_box
        y = float(np.mean(scene.camera.tone_curve.decode(codes[y0:y1, x0:x1]) @ LUMA))
        if not y > 0:
            raise InputError(scene.file, "camera.reference_luminance.box", f"the box is black in frame {i}")
        return ph.reference_cd_m2 / y
    raise InputError(scene.file, "camera.reference_luminance.frame", f"no frame {ph.reference_frame}")


def to_y_up(v: NDArray) -> NDArray[np.float64]:
    """ENU vectors (..., 3) in glTF's and three.js's Y-up axes."""
    return np.asarray(v, np.float64) @ ENU_TO_YUP.T


def project_sh9(radiance: NDArray, directions: NDArray, solid_angle: NDArray) -> NDArray[np.float64]:
    """Radiance SH9 (9, 3) in the Y-up basis of samples of radiance (N, 3) over ENU directions (N, 3)
    standing for ``solid_angle`` (N,) steradians each."""
    y = sh_basis(to_y_up(directions))
    return y.T @ (np.asarray(radiance, np.float64) * np.asarray(solid_angle, np.float64)[:, None])


def irradiance_sh9(sh9: NDArray, normals_y_up: NDArray) -> NDArray[np.float64]:
    """Irradiance (N, 3) at Y-up normals from radiance SH9 (9, 3): three.js's ``getIrradianceAt``."""
    return sh_basis(normals_y_up) @ (np.asarray(sh9) * SH_CONVOLUTION[:, None])


@functools.cache
def enu_to_y_up_sh() -> NDArray[np.float64]:
    """(9, 9): SH9 coefficients over ENU directions to the same function's over Y-up directions (the
    bands do not mix under a rotation; found by least squares on directions spread over the sphere)."""
    d = sphere_directions(2048)
    return np.linalg.lstsq(sh_basis(to_y_up(d)), sh_basis(d), rcond=None)[0]


def sky_sh9(sky: NDArray, pa: NDArray) -> NDArray[np.float64]:
    """The sky's SH9 (9, 3): its radiance per unit ``Pa`` per upper bin (``SunState.sky``) times ``Pa``."""
    up = upper_bins()
    return project_sh9(np.asarray(sky) * np.asarray(pa)[None, :], sky_bin_directions()[up],
                       bin_solid_angles()[up])


def panorama_sh9(panorama: NDArray, heading_deg: float) -> NDArray[np.float64]:
    """A (H, 2H, 3) panorama's SH9 (9, 3)."""
    h = panorama.shape[0]
    omega = np.repeat(equirect_solid_angle(h), 2 * h)
    return project_sh9(panorama.reshape(-1, 3), equirect_directions(h, heading_deg).reshape(-1, 3), omega)


def _sh_list(sh9: NDArray) -> list[list[float]]:
    return [[round(float(x), 7) for x in row] for row in np.asarray(sh9)]


def row_light(row: dict[str, Any]) -> tuple[NDArray, NDArray]:
    """``Pa``, ``Pd`` (3,) each of an ``estimates.jsonl`` row."""
    return (np.array([float(row[f"ambient_{c}"]) for c in "rgb"]),
            np.array([float(row[f"direct_{c}"]) for c in "rgb"]))


def frame_light(row: dict[str, Any]) -> tuple[NDArray, NDArray] | None:
    """``Pa``, ``Pd`` of a row the export gives light for, else None: no finite light, or an unreadable
    frame (its row holds the last light, but nothing was measured, and the export does no sun work for
    it, which would move the sun tracker the estimator reads in a one-pass export)."""
    pa, pd = row_light(row)
    if row.get("status") == "unreadable" or not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pd))):
        return None
    return pa, pd


def frame_record(row: dict[str, Any], sun_dir: NDArray, sky: NDArray, panorama: NDArray | None,
                 heading_deg: float, probes: NDArray | None) -> dict[str, Any]:
    """One frame of ``lighting.json`` from its estimate row, sun direction, sky distribution, re-lit
    panorama and probe coefficients (irradiance SH over ENU, (P, 9, 3), sunlit's own; or None)."""
    pa, pd = row_light(row)
    rec: dict[str, Any] = {
        "frame": int(row["frame"]), "time": row["time"], "status": row["status"],
        "sun": {"direction_enu": [round(float(x), 9) for x in sun_dir],
                "direction_y_up": [round(float(x), 9) for x in to_y_up(sun_dir)],
                "irradiance": [round(float(x), 7) for x in pd],
                "above_horizon": bool(sun_dir[2] > 0)},
        "sky": {"sh9": _sh_list(sky_sh9(sky, pa)), "irradiance_up": [round(float(x), 7) for x in pa]},
    }
    if panorama is not None:
        rec["environment"] = {"sh9": _sh_list(panorama_sh9(panorama, heading_deg))}
    if probes is not None:
        radiance = probes / SH_CONVOLUTION[None, :, None]            # sunlit keeps irradiance coefficients
        yup = np.einsum("jk,pkc->pjc", enu_to_y_up_sh(), radiance)
        rec["probes"] = {"sh9": [_sh_list(p) for p in yup]}
    return rec


class ExportContext:
    """What every format of one export shares: the runner, the output folder, and, made once on first
    use, the photometry (a reference reads its frame) and the site's per-face albedo (a k-d tree query
    per face point; the USD and the glTF both write it)."""

    def __init__(self, runner, out: Path):
        self.runner, self.out = runner, Path(out)

    @functools.cached_property
    def photo(self) -> dict[str, Any] | None:
        return photometry(self.runner.scene)

    @functools.cached_property
    def site_albedo(self) -> NDArray[np.float32]:
        runner = self.runner
        return site_face_albedo(runner.scene.mesh, runner.prep.nodes, runner.prep.node_albedo)


class JsonExport:
    """``OUT/lighting.json``, one frame at a time (:func:`export_all` drives it): :meth:`frame` with the
    runner's sun state already at the frame's sun, :meth:`close` writes the file (atomically)."""

    def __init__(self, ctx: ExportContext):
        runner = ctx.runner
        self.runner, self.out, self.photo = runner, ctx.out, ctx.photo
        scene = runner.scene
        probes = runner.probes
        self.doc: dict[str, Any] = {
            "format": FORMAT, "scene": str(scene.root), "conventions": CONVENTIONS, "units": units_record(self.photo),
            "site": {"latitude": scene.site.latitude, "longitude": scene.site.longitude,
                     "elevation_m": scene.site.elevation_m}}
        if probes is not None:
            self.doc["probes"] = {
                "positions_y_up": [[round(float(x), 6) for x in p] for p in to_y_up(probes.grid.positions)],
                "positions_enu": [[round(float(x), 6) for x in p] for p in probes.grid.positions]}
        self.frames: list[dict[str, Any]] = []

    def frame(self, row: dict[str, Any], sun: NDArray, relit: NDArray | None) -> None:
        """An estimate row; ``relit`` its re-lit panorama (None: no light)."""
        light = frame_light(row)
        if light is None:                                    # no light for this frame
            self.frames.append({"frame": int(row["frame"]), "time": row["time"], "status": row["status"],
                                "sun": None, "sky": None})
            return
        pa, pd = light
        runner = self.runner
        state = runner.sun_state(sun)
        coeff = runner.probes.coefficients(pa, pd) if runner.probes is not None else None
        rec = frame_record(row, sun, state.sky, relit, runner.scene.envmap.heading_deg, coeff)
        if self.photo is not None:
            lux = lux_per_unit(runner.scene, self.photo, int(row["frame"]))
            rec["lux_per_unit"] = round(lux, 6)
            rec["sun"]["illuminance_lux"] = round(float(LUMA @ pd) * lux, 3)
            rec["sky"]["illuminance_lux"] = round(float(LUMA @ pa) * lux, 3)
        self.frames.append(rec)

    def close(self, rows: list[dict[str, Any]]) -> str:
        self.doc["frames"] = sorted(self.frames, key=lambda f: f["frame"])
        path = self.out / "lighting.json"
        write_text(path, json.dumps(self.doc) + "\n")
        return f"wrote {path} ({len(self.frames)} frames)"


def units_record(photo: dict[str, Any] | None) -> dict[str, Any]:
    """``lighting.json``'s ``units``: camera units always; with :func:`photometry`, how lux follow."""
    rec: dict[str, Any] = {"light": "camera units (decoded linear code values; a white Lambertian surface "
                                    "under irradiance P reads P/pi)"}
    if photo is None:
        rec["photometric"] = None
        rec["note"] = ("no [camera] exposure_ev or reference_luminance was given: the light is in camera units "
                       "only, with the camera's unknown exposure inside them")
    else:
        rec["photometric"] = photo
        rec["note"] = ("per frame, lux_per_unit turns camera-unit irradiance (sun.irradiance, sky.irradiance_up, "
                       "SH irradiance) into lux and camera-unit radiance (the SH coefficients, the USD dome) "
                       "into cd/m^2; sun.illuminance_lux and sky.illuminance_lux are those, luminance-weighted")
    return rec


def layers_path(out: Path, index: int) -> Path:
    """``DIR/layers/NNNN.exr``."""
    return Path(out) / "layers" / f"{index:04d}.exr"


class LayerExport:
    """Per frame ``DIR/layers/NNNN.exr`` (linear float, ZIP): the objects' RGBA premultiplied, the ratio
    ``shadow.RGB`` by which they change the scene's light, and ``mask`` (their coverage, = A), so that
    ``comp = plate * shadow * (1 - A) + RGB`` in linear light rebuilds sunlit's composite (without
    ``[composite] grain``; with ``[camera] stabilize`` the layers are in the first frame's view).
    A frame that cannot be read, or has no light, has none."""

    needs_codes = True

    def __init__(self, ctx: ExportContext):
        if ctx.runner.compositor is None:
            raise InputError(ctx.runner.scene.file, "objects", "EXR layers need [[objects]] to composite")
        self.runner, self.out, self.written = ctx.runner, ctx.out, 0

    def frame(self, row: dict[str, Any], sun: NDArray, codes: NDArray | None) -> None:
        from .io.images import write_exr

        light = frame_light(row)
        if codes is None or light is None:
            return
        pa, pd = light
        runner = self.runner
        runner.sun_state(sun)
        rgba, shadow = runner.compositor.layers(codes, pa, pd, runner.scene.camera.tone_curve)
        path = layers_path(self.out, int(row["frame"]))
        path.parent.mkdir(parents=True, exist_ok=True)
        write_exr(path, np.concatenate([rgba, shadow, rgba[..., 3:]], axis=-1), channels=LAYER_CHANNELS)
        self.written += 1

    def close(self, rows: list[dict[str, Any]]) -> str:
        return (f"wrote {self.written} EXR layer files in {self.out / 'layers'} (R G B A premultiplied, "
                f"shadow.R G B, mask)")


class Exporter:
    """The formats of ``formats`` written as the frames come (:meth:`frame`, in any order; each frame's
    sun state made once and its re-lit panorama once for all the formats), then finished by :meth:`close`.
    ``sunlit export`` feeds it from the estimation pass itself, or from a run's rows (:func:`export_all`)."""

    def __init__(self, runner, out: Path, formats: list[str]):
        from .export_gltf import GltfExport
        from .export_usd import UsdExport

        makers = {"json": JsonExport, "exr": LayerExport, "usd": UsdExport, "gltf": GltfExport}
        self.runner = runner
        ctx = ExportContext(runner, out)
        self.writers = [makers[f](ctx) for f in FORMATS if f in formats]
        self.needs_codes = any(isinstance(w, LayerExport) for w in self.writers)
        self.relit = any(isinstance(w, (JsonExport, UsdExport)) for w in self.writers)

    def frame(self, row: dict[str, Any], codes: NDArray | None) -> None:
        """One estimate row and its frame's code values (None: unreadable, or not needed)."""
        runner = self.runner
        sun = runner.suns[int(row["frame"])]
        light = frame_light(row)
        relit = runner.relit_panorama(sun, *light) if self.relit and light is not None else None
        for w in self.writers:
            w.frame(row, sun, codes if isinstance(w, LayerExport) else relit)

    def close(self, rows: list[dict[str, Any]]) -> list[str]:
        """Finish every format; a line each saying what was written."""
        rows = sorted(rows, key=lambda r: int(r["frame"]))
        return [w.close(rows) for w in self.writers]


def export_all(runner, rows: list[dict[str, Any]], out: Path, formats: list[str], *,
               progress: bool = False) -> list[str]:
    """Every format of ``formats`` for a run's estimate ``rows`` in one pass over the frames."""
    from .pipeline import frame_source
    from .progress import Steps

    exporter = Exporter(runner, out, formats)
    by_frame = {int(r["frame"]): r for r in rows}
    if exporter.needs_codes:
        frames = ((f.index, codes) for f, codes, _ in frame_source(runner.scene))
    else:
        frames = ((i, None) for i in sorted(by_frame))
    with Steps(enabled=progress).step(f"export {', '.join(formats)}", total=len(rows)) as advance:
        for i, codes in frames:
            if i in by_frame:
                exporter.frame(by_frame[i], codes)
                advance(1)
    return exporter.close(rows)


def export_sequence(scene, out: Path, formats: list[str], *, cache_dir: Path | None = None,
                    rows: list[dict[str, Any]] | None = None, progress: bool = True) -> list[str]:
    """``sunlit export``: the formats of ``formats`` for a run's estimate ``rows`` or, without them, for the
    sequence estimated here (into ``out``, as ``sunlit estimate`` writes it), each frame exported as soon as
    it is estimated. A line per format saying what was written."""
    from .pipeline import Runner, run_estimate

    runner = Runner(scene, cache_dir=cache_dir, progress=progress)
    if rows is not None:
        return export_all(runner, rows, out, formats, progress=progress)
    exporter = Exporter(runner, out, formats)
    rows = run_estimate(scene, out, runner=runner, progress=progress, on_frame=exporter.frame)
    return exporter.close(rows)


@dataclass
class ObjectPart:
    """One placed object as the USD and glTF exports write it: its own vertices (world ENU), faces,
    smooth-shading normals and per-face albedo, and its glTF metallic-roughness (``roughness`` None where
    sunlit shades it as Lambertian)."""

    index: int
    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    normals: NDArray[np.float64]
    face_albedo: NDArray[np.float32]
    roughness: float | None
    metallic: float


def object_parts(placed) -> list[ObjectPart]:
    """The placed objects (``Runner.placed``) one by one; [] without objects."""
    if placed is None:
        return []
    parts = []
    for k in np.unique(placed.object_of_face):
        sel = placed.object_of_face == k
        used, faces = np.unique(placed.mesh.faces[sel], return_inverse=True)
        first = int(np.flatnonzero(sel)[0])
        rough = None if placed.face_roughness is None else float(placed.face_roughness[first])
        metal = 0.0 if placed.face_metallic is None else float(placed.face_metallic[first])
        parts.append(ObjectPart(int(k), placed.mesh.vertices[used], faces.reshape(-1, 3),
                                placed.vertex_normals[used], placed.face_albedo[sel],
                                None if rough is None or not np.isfinite(rough) else rough, metal))
    return parts


def site_face_albedo(mesh, nodes, node_albedo: NDArray, *, grid: int = 4) -> NDArray[np.float32]:
    """(F, 3) albedo per face of the site ``mesh`` for the USD and glTF materials: the mean of the recovered
    albedo of the surface nodes nearest to points on a barycentric grid over each face (either side; nodes
    facing the face's way within two voxels, :meth:`Nodes.nearest`). A face no node reaches takes the
    median albedo; so does every face when the scene has no nodes."""
    albedo = np.asarray(node_albedo, np.float64)
    known = np.all(np.isfinite(albedo), axis=1)
    fallback = np.nanmedian(albedo[known], axis=0) if known.any() else np.full(3, 0.5)
    faces = np.asarray(mesh.faces)
    out = np.tile(fallback, (len(faces), 1))
    if not known.any():
        return out.astype(np.float32)
    ij = [(i, j) for i in range(grid) for j in range(grid - i)]
    bary = np.array([((i + 1 / 3) / grid, (j + 1 / 3) / grid) for i, j in ij])
    tri = mesh.triangles                                             # (F, 3, 3)
    points = (tri[:, None, 0] + bary[None, :, :1] * (tri[:, None, 1] - tri[:, None, 0])
              + bary[None, :, 1:] * (tri[:, None, 2] - tri[:, None, 0])).reshape(-1, 3)
    normals = np.repeat(mesh.face_normals(), len(bary), axis=0)
    total, count = np.zeros((len(points), 3)), np.zeros(len(points))
    for side in (1.0, -1.0):
        idx = nodes.nearest(points, side * normals)
        ok = idx >= 0
        ok[ok] = known[idx[ok]]
        total[ok] += albedo[idx[ok]]
        count[ok] += 1
    total, count = total.reshape(len(faces), -1, 3).sum(axis=1), count.reshape(len(faces), -1).sum(axis=1)
    seen = count > 0
    out[seen] = total[seen] / count[seen, None]
    return out.astype(np.float32)


def check_formats(text: str) -> list[str]:
    """``--format``: comma-separated names out of :data:`FORMATS` (exit 2 naming the unknown one)."""
    names = [t.strip() for t in text.split(",") if t.strip()]
    for n in names:
        if n not in FORMATS:
            raise InputError(None, "--format", f"unknown format {n!r} (sunlit export writes: {', '.join(FORMATS)})")
    if not names:
        raise InputError(None, "--format", "no format given")
    return names


__all__ = ["FORMAT", "FORMATS", "CONVENTIONS", "to_y_up", "project_sh9", "irradiance_sh9", "enu_to_y_up_sh",
           "sky_sh9", "panorama_sh9", "row_light", "frame_record", "ExportContext", "JsonExport", "LayerExport", "Exporter", "frame_light", "export_all", "export_sequence", "lux_per_unit", "layers_path",
           "LAYER_CHANNELS", "check_formats", "site_face_albedo",
           "ObjectPart", "object_parts", "photometry", "units_record", "LUMA", "FILAMENT_FACTORS", "CONDON_SHORTLEY"]
