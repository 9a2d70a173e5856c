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
    "units": "camera units: the linear values the camera's tone curve decodes code values to",
    "arcore_filament": ("Filament's IndirectLight::irradiance (and ARCore's environmental HDR, which feeds it) "
                        "takes SH9 pre-scaled for rendering: coefficient k times its basis constant times the "
                        "band's cosine convolution (pi, 2pi/3, pi/4) over pi, with the Y00 and Y20 constant terms "
                        "folded together; and its cmgen tool mirrors the environment unless given --no-mirror. "
                        "Check the sign of the band-1 terms against a known bright direction before use"),
    "webxr": ("XRLightProbe.sphericalHarmonicsCoefficients is 27 floats, coefficient-major [r0, g0, b0, r1, ...], "
              "the same basis as three.js: this file's sh9 flattened"),
}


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


def export_json(runner, rows: list[dict[str, Any]], out: Path, *, environment: bool = True) -> Path:
    """``OUT/lighting.json`` for the estimate ``rows`` of ``runner``'s scene (atomically)."""
    from .pipeline import frame_suns

    scene = runner.scene
    suns = frame_suns(scene)
    probes = runner.probes
    doc: dict[str, Any] = {"format": FORMAT, "scene": str(scene.root), "conventions": CONVENTIONS,
                           "site": {"latitude": scene.site.latitude, "longitude": scene.site.longitude,
                                    "elevation_m": scene.site.elevation_m}}
    if probes is not None:
        doc["probes"] = {"positions_y_up": [[round(float(x), 6) for x in p] for p in to_y_up(probes.grid.positions)],
                         "positions_enu": [[round(float(x), 6) for x in p] for p in probes.grid.positions]}
    frames = []
    for row in rows:
        i = int(row["frame"])
        sun = suns[i]
        pa, pd = row_light(row)
        if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pd))):       # an unreadable frame: no light
            frames.append({"frame": i, "time": row["time"], "status": row["status"], "sun": None, "sky": None})
            continue
        state = runner.sun_state(sun)                  # the probes follow the frame's sun too
        pano = runner.relit_panorama(sun, pa, pd) if environment else None
        coeff = probes.coefficients(pa, pd) if probes is not None else None
        frames.append(frame_record(row, sun, state.sky, pano, scene.envmap.heading_deg, coeff))
    doc["frames"] = frames
    path = Path(out) / "lighting.json"
    write_text(path, json.dumps(doc) + "\n")
    return path


def layers_path(out: Path, index: int) -> Path:
    """``DIR/layers/NNNN.exr``."""
    return Path(out) / "layers" / f"{index:04d}.exr"


def export_layers(runner, rows: list[dict[str, Any]], out: Path) -> int:
    """Per frame ``DIR/layers/NNNN.exr`` (linear float, ZIP): the objects' RGBA premultiplied, the ratio
    ``shadow.RGB`` by which they change the scene's light, and ``mask`` (their coverage, = A), so that
    ``comp = plate * shadow * (1 - A) + RGB`` in linear light rebuilds sunlit's composite (without
    ``[composite] grain``; with ``[camera] stabilize`` the layers are in the first frame's view).
    Returns the frames written (a frame that cannot be read, or has no light, has none)."""
    from .io.images import write_exr
    from .pipeline import frame_source, frame_suns

    scene = runner.scene
    if runner.compositor is None:
        raise InputError(scene.file, "objects", "EXR layers need [[objects]] to composite")
    suns = frame_suns(scene)
    light = {int(r["frame"]): row_light(r) for r in rows}
    written = 0
    for i, (frame, codes, _) in enumerate(frame_source(scene)):
        if codes is None or i not in light or not np.all(np.isfinite(np.concatenate(light[i]))):
            continue
        runner.sun_state(suns[i])
        rgba, shadow = runner.compositor.layers(codes, *light[i], scene.camera.tone_curve)
        layers = np.concatenate([rgba, shadow, rgba[..., 3:]], axis=-1)
        path = layers_path(out, i)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_exr(path, layers, channels=LAYER_CHANNELS)
        written += 1
    return written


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
           "sky_sh9", "panorama_sh9", "row_light", "frame_record", "export_json", "export_layers", "layers_path",
           "LAYER_CHANNELS", "check_formats"]
