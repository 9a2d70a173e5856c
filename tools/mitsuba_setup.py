"""Mitsuba 3 set-up shared by the fixture tools: variant, ENU panorama sensor,
Z-up environment map transform, meshes from numpy.

``llvm_ad_rgb`` needs Debian's libLLVM 19 (the machine's libLLVM 15 aborts
it); ``DRJIT_LIBLLVM_PATH`` is pointed at it when found, else ``scalar_rgb``
is used (about 5x slower).
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1", "/usr/lib/aarch64-linux-gnu/libLLVM.so.19.1",
                   "/usr/lib/llvm-19/lib/libLLVM.so.19.1")


def init(variant: str | None = None):
    """Import mitsuba with a working variant and register the ``enu_panorama`` sensor."""
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        for cand in LLVM_CANDIDATES:
            if Path(cand).exists():
                os.environ["DRJIT_LIBLLVM_PATH"] = cand
                break
    import mitsuba as mi

    if variant is None:
        variant = "llvm_ad_rgb" if "DRJIT_LIBLLVM_PATH" in os.environ else "scalar_rgb"
    mi.set_variant(variant)
    _register_panorama(mi)
    return mi


def _register_panorama(mi):
    import drjit as dr

    class EnuPanorama(mi.Sensor):
        """Equirectangular sensor in sunlit's convention (SPEC §3), world Z up.

        Film x in [0, 1] -> azimuth ``2*pi*(x - 0.5) + heading`` clockwise from
        north (+y); film y in [0, 1] -> polar angle ``pi*y`` from the zenith.
        """

        def __init__(self, props):
            super().__init__(props)
            o = props.get("origin", [0.0, 0.0, 0.0])
            self.origin = mi.ScalarPoint3f(o[0], o[1], o[2]) if not isinstance(o, mi.ScalarPoint3f) else o
            self.heading = float(props.get("heading_rad", 0.0))

        def sample_ray(self, time, wavelength_sample, position_sample, aperture_sample, active=True):
            wavelengths, weight = self.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f),
                                                          wavelength_sample, active)
            phi = 2.0 * dr.pi * (position_sample.x - 0.5) + self.heading
            theta = dr.pi * position_sample.y
            st, ct = dr.sincos(theta)
            sp, cp = dr.sincos(phi)
            d = mi.Vector3f(st * sp, st * cp, ct)
            return mi.Ray3f(mi.Point3f(self.origin), d, time, wavelengths), weight

        def sample_ray_differential(self, time, wavelength_sample, position_sample, aperture_sample,
                                    active=True):
            ray, weight = self.sample_ray(time, wavelength_sample, position_sample, aperture_sample, active)
            return mi.RayDifferential3f(ray), weight

    mi.register_sensor("enu_panorama", lambda props: EnuPanorama(props))


def envmap_to_world(mi, heading_deg: float = 0.0):
    """Transform that makes Mitsuba's Y-up ``envmap`` read a bitmap in sunlit's
    equirect convention in the Z-up world (checked by ``check_orientation``)."""
    T = mi.ScalarTransform4f
    return T().rotate([0, 0, 1], -heading_deg) @ T().rotate([0, 0, 1], 180.0) @ T().rotate([1, 0, 0], 90.0)


def panorama_sensor(origin, height: int, spp: int, seed: int = 0, heading_deg: float = 0.0) -> dict:
    return {"type": "enu_panorama", "origin": [float(x) for x in origin],
            "heading_rad": float(np.radians(heading_deg)),
            "film": {"type": "hdrfilm", "width": 2 * height, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed}}


def perspective_sensor(mi, position, look_at, up, width: int, height: int, fov_deg: float,
                       spp: int, seed: int = 0) -> dict:
    return {"type": "perspective", "fov": float(fov_deg), "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=[float(x) for x in position],
                                                       target=[float(x) for x in look_at],
                                                       up=[float(x) for x in up]),
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "box"}, "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": spp, "seed": seed}}


def write_ply_uv(path: Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray | None = None,
                 normals: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with optional per-vertex u, v and normals (Mitsuba reads them)."""
    path = Path(path)
    props = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else []) + (["u", "v"] if uv is not None else [])
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}"]
    header += [f"property float {p}" for p in props]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    cols = [vertices.astype(np.float32)] + ([normals.astype(np.float32)] if normals is not None else []) \
        + ([uv.astype(np.float32)] if uv is not None else [])
    vdata = np.hstack(cols).astype("<f4").tobytes()
    fdata = b"".join(struct.pack("<Biii", 3, *map(int, f)) for f in faces)
    path.write_bytes(("\n".join(header) + "\n").encode() + vdata + fdata)


SEED_OFFSET = 0   # render_fixture.py --seed: another sampler draw for every render of a fixture


def render(mi, scene_dict: dict, spp_total: int, spp_pass: int = 32) -> np.ndarray:
    """Render in passes of ``spp_pass`` (bounded memory) and average; (H, W, C) float32. The passes'
    seeds start at :data:`SEED_OFFSET`."""
    passes = max(1, int(np.ceil(spp_total / spp_pass)))
    acc = None
    scene = mi.load_dict(scene_dict)
    for k in range(passes):
        img = np.asarray(mi.render(scene, spp=spp_pass, seed=k * 7919 + 1 + SEED_OFFSET), dtype=np.float64)
        acc = img if acc is None else acc + img
    return (acc / passes).astype(np.float32)
