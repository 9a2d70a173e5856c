"""The prepare cache in ``SCENE/.sunlit/``: its key, ``cache/prepared.npz``, the EXR maps and ``prepare.json``."""

from __future__ import annotations

import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .. import __version__
from ..io.atomic import atomic_path, write_text
from ..io.images import write_exr
from ..scene import Scene
from ..transfer import LightTransport, NodeLayout, Nodes
from .prepared import Prepared, ViewMaps

CACHE_FORMAT = 3
MAP_NAMES = ("albedo", "normal", "position", "sky_visibility", "sun_visibility")
VIEW_ARRAYS = ("position", "normal", "depth", "sky_visibility", "sun_visibility", "albedo", "node")  # ViewMaps'
TRANSFER_NAMES = ("envmap", "camera", "nodes")


ONLINE_CAMERA_KEYS = ("stabilize", "exposure_ev", "reference_luminance")


def cache_key(scene: Scene) -> str:
    """Hash of everything the offline stage depends on."""
    h = hashlib.sha256()
    h.update(f"sunlit {__version__} cache {CACHE_FORMAT}".encode())
    relevant = {k: scene.raw.get(k) for k in ("site", "geometry", "envmap", "camera", "prepare")}
    if relevant["camera"]:            # stabilisation and photometry are online: the maps do not depend on them
        relevant["camera"] = {k: v for k, v in relevant["camera"].items() if k not in ONLINE_CAMERA_KEYS}
    h.update(json.dumps(relevant, sort_keys=True, default=str).encode())
    files = [scene.mesh_path, scene.envmap.path]
    for sec in ("envmap", "camera"):
        mask = scene.raw.get(sec, {}).get("diffuse_mask")
        if mask:
            files.append(scene.root / mask)
    if scene.camera.refine_pose:
        first = scene.frames.frames[0]
        files.append(first.file if first.file is not None else scene.frames.video)
    for f in files:
        h.update(Path(f).read_bytes())
    return h.hexdigest()


def default_cache_dir(scene: Scene) -> Path:
    return scene.root / ".sunlit"


def _pack_transfer(prefix: str, t: LightTransport) -> dict[str, NDArray]:
    """A transfer's arrays, its matrices as ray counts and column numbers in the smallest integers that
    hold them (a ray count per point and a sky bin fit 8 and 16 bits: a third of float32 and int32)."""
    arrays = {f"{prefix}.lost": t.lost, f"{prefix}.rays": np.asarray(t.rays)}
    for kind in ("sky", "hits"):
        m, key = getattr(t, kind), f"{prefix}.{kind}"
        arrays[f"{key}.indices"] = m.indices.astype(np.min_scalar_type(max(m.shape[1] - 1, 0)))
        arrays[f"{key}.indptr"], arrays[f"{key}.shape"] = m.indptr, np.asarray(m.shape)
        if t.rays:
            arrays[f"{key}.counts"] = np.rint(m.data * t.rays).astype(np.min_scalar_type(t.rays))
        else:
            arrays[f"{key}.data"] = m.data
    return arrays


def _unpack_transfer(z, prefix: str) -> LightTransport:
    rays = int(z[f"{prefix}.rays"])
    matrices = []
    for kind in ("sky", "hits"):
        key = f"{prefix}.{kind}"
        data = (z[f"{key}.counts"].astype(np.float32) * np.float32(1.0 / rays) if rays else z[f"{key}.data"])
        matrices.append(sp.csr_matrix((data, z[f"{key}.indices"].astype(np.int32), z[f"{key}.indptr"]),
                                      shape=tuple(z[f"{key}.shape"])))
    return LightTransport(*matrices, z[f"{prefix}.lost"], rays)


def write_maps(prep: Prepared, maps_dir: Path) -> list[Path]:
    """The float32 EXR maps of SPEC §5 (``envmap_*.exr``, ``camera_*.exr``)."""
    written = []
    for view_name, view in (("envmap", prep.envmap), ("camera", prep.camera)):
        for name in MAP_NAMES:
            value = getattr(view, name)
            path = maps_dir / f"{view_name}_{name}.exr"
            write_exr(path, value, channels="Y" if value.ndim == 2 else "RGB")
            written.append(path)
        path = maps_dir / f"{view_name}_depth.exr"
        depth = np.where(np.isfinite(view.depth), view.depth, np.nan)
        write_exr(path, depth, channels="Y")
        written.append(path)
    return written


def _cache_arrays(prep: Prepared) -> dict[str, NDArray]:
    """Every array of ``prep`` by its name in ``prepared.npz``."""
    arrays: dict[str, NDArray] = {}
    for view_name, view in (("envmap", prep.envmap), ("camera", prep.camera)):
        for name in VIEW_ARRAYS:
            arrays[f"{view_name}.{name}"] = getattr(view, name)
    for name, t in prep.transfer.items():
        arrays.update(_pack_transfer(f"transfer.{name}", t))
    n = prep.nodes
    arrays.update({"nodes.keys": n.keys, "nodes.position": n.position, "nodes.normal": n.normal,
                   "nodes.area": n.area, "nodes.layout": np.array([n.layout.spacing_m, n.layout.near_m,
                                                                   n.layout.max_level]),
                   "nodes.viewpoints": n.layout.viewpoints, "nodes.albedo": prep.node_albedo,
                   "nodes.measured": prep.node_measured, "nodes.sun_visibility": prep.node_sun_visibility,
                   "sky_bins": prep.sky_bins, "sky_bins_seen": prep.sky_bins_seen,
                   "sun_dir_capture": prep.sun_dir_capture,
                   "sun_irradiance": prep.sun_irradiance,
                   "camera_rotation": prep.camera_rotation if prep.camera_rotation is not None else np.eye(3)})
    for view_name, mask in (("envmap", prep.envmap_diffuse), ("camera", prep.camera_diffuse)):
        if mask is not None:
            arrays[f"{view_name}.diffuse"] = mask
    return arrays


def _record(prep: Prepared, key: str, seconds: dict[str, float], maps_dir: Path) -> dict[str, Any]:
    """``prepare.json``: the sun at capture, the pose correction, the step timings and ``prep.info``."""
    return {
        "sunlit_version": __version__,
        "cache_key": key,
        "sun_irradiance": [float(x) for x in prep.sun_irradiance],
        "sun_irradiance_source": prep.sun_irradiance_source,
        "sun_irradiance_method": prep.sun_irradiance_source,
        "sun_irradiance_spread": prep.info.get("sun_measurement", {}).get("sun_irradiance_spread"),
        "pose_correction": prep.info.get("pose_correction"),
        "heading_deg": prep.info.get("heading", {}).get("heading_deg"),
        "heading_uncertainty_deg": prep.info.get("heading", {}).get("heading_uncertainty_deg"),
        "sun_direction_capture": [float(x) for x in prep.sun_dir_capture],
        "seconds": seconds,
        "info": prep.info,
        "maps": sorted(p.name for p in maps_dir.glob("*.exr")),
    }


def save_prepared(prep: Prepared, cache_dir: Path, key: str, seconds: dict[str, float]) -> None:
    """Write the cache (``cache/prepared.npz``), the maps and ``prepare.json`` atomically."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    write_maps(prep, cache_dir / "maps")
    with atomic_path(cache_dir / "cache" / "prepared.npz") as tmp:
        write_npz(tmp, _cache_arrays(prep))
    record = _record(prep, key, seconds, cache_dir / "maps")
    write_text(cache_dir / "prepare.json", json.dumps(record, indent=2, default=_json_default) + "\n")


def write_npz(path: Path, arrays: dict[str, NDArray], *, level: int | None = 1) -> None:
    """``np.savez_compressed`` at zlib level ``level``: level 1 keeps 96 % of level 6's saving (the ray
    counts and sorted column numbers compress well) in a third of its time (1.3 s against 3.8 s on the
    courtyard's 109 MB). ``level=None``: stored, as ``np.savez``."""
    method = zipfile.ZIP_STORED if level is None else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(path, "w", method, compresslevel=level) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def load_prepared(cache_dir: Path) -> Prepared:
    """Read what :func:`save_prepared` wrote."""
    record = json.loads((cache_dir / "prepare.json").read_text())
    with np.load(cache_dir / "cache" / "prepared.npz") as z:
        views = {view_name: ViewMaps(*(z[f"{view_name}.{n}"] for n in VIEW_ARRAYS))
                 for view_name in ("envmap", "camera")}
        transfers = {name: _unpack_transfer(z, f"transfer.{name}") for name in TRANSFER_NAMES}
        spacing, near, max_level = z["nodes.layout"]
        layout = NodeLayout(float(spacing), float(near), z["nodes.viewpoints"], int(max_level))
        nodes = Nodes(layout, z["nodes.keys"], z["nodes.position"], z["nodes.normal"], z["nodes.area"])
        return Prepared(views["envmap"], views["camera"], nodes, z["nodes.albedo"], z["nodes.measured"],
                        z["nodes.sun_visibility"], transfers, z["sky_bins"], z["sky_bins_seen"], z["sun_dir_capture"],
                        z["sun_irradiance"], record["sun_irradiance_source"], record.get("info", {}),
                        camera_rotation=z["camera_rotation"] if "camera_rotation" in z else None,
                        envmap_diffuse=z["envmap.diffuse"] if "envmap.diffuse" in z else None,
                        camera_diffuse=z["camera.diffuse"] if "camera.diffuse" in z else None)


def cache_is_current(cache_dir: Path, key: str) -> bool:
    """True when ``cache_dir`` holds a complete cache made from the same inputs."""
    try:
        record = json.loads((cache_dir / "prepare.json").read_text())
    except (OSError, ValueError):
        return False
    if record.get("cache_key") != key:
        return False
    needed = [cache_dir / "cache" / "prepared.npz"]
    needed += [cache_dir / "maps" / f"{v}_{n}.exr" for v in ("envmap", "camera") for n in MAP_NAMES]
    return all(p.is_file() for p in needed)
