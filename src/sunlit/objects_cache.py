"""The objects' cache: what the :class:`~sunlit.shade.Compositor`'s set-up traces, kept beside the prepare cache.

The set-up casts the objects' gather rays, their glossy rays and the contact
rays of the scene's pixels near them, and folds the probes into them: 5 s at
640x480, 30-35 s at 1080p for the courtyard's statue, paid by every ``sunlit
run``, every batch chunk and the viewer's start. It depends only on the
prepared data, the placed objects, the probe grid, the camera and the seed,
so it is written once, as ``SCENE/.sunlit/cache/objects.npz``, and read back
by the next run whose inputs hash the same (:func:`objects_key`). Only the
bundle's own placement is written (the viewer's moved objects are traced
fresh and not kept).

The file is plain arrays (``np.load`` without pickle): a structure of
dicts, lists, a few dataclasses and CSR matrices, described by a JSON
``schema`` entry beside them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from . import __version__, object_light
from .io.atomic import atomic_path
from .object_light import HemisphereRays, RayEnds
from .prepare.cache import write_npz

OBJECTS_FORMAT = 1            # raise when what the set-up traces, or how, changes
FILE = Path("cache") / "objects.npz"
DATACLASSES = {cls.__name__: cls for cls in (HemisphereRays, RayEnds)}
# object_light's constants that shape the traced rays and their folds (the key reads them when it is made)
TRACE_CONSTANTS = ("GATHER_RAYS", "CONTACT_RAYS", "SPECULAR_RAYS", "CONTACT_ALBEDO_GROUPS", "SMOOTH_RADIUS",
                   "SMOOTH_COS")


def objects_key(prepare_key: str, placed, grid, camera, seed: int, contact_reach: float) -> str:
    """Hash of everything the set-up's rays depend on: the prepare cache's key (the site, its maps and nodes),
    the placed objects' triangles and materials, the probe grid, the camera, the seed and the ray counts."""
    h = hashlib.sha256()
    constants = {name: getattr(object_light, name) for name in TRACE_CONSTANTS}     # as they are now
    h.update(f"sunlit {__version__} objects {OBJECTS_FORMAT} {prepare_key} seed {seed} reach {contact_reach} "
             f"{json.dumps(constants, sort_keys=True)}".encode())
    arrays = [placed.mesh.vertices, placed.mesh.faces, placed.vertex_normals, placed.face_albedo,
              placed.face_roughness, placed.face_metallic, grid.origin, np.asarray(grid.spacing), grid.cells,
              grid.refined, grid.index, grid.positions, camera.position, camera.rotation,
              np.array([camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy], np.float64),
              np.asarray(camera.distortion, np.float64)]
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def load_traced(cache_dir: Path, key: str) -> dict | None:
    """The traced set-up in ``cache_dir`` when it was made for ``key``, else None (missing, stale, unreadable)."""
    path = Path(cache_dir) / FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            schema = json.loads(str(z["schema"]))
            return _unflatten(schema, "traced", z)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, TypeError):
        return None


def save_traced(cache_dir: Path, key: str, traced: dict) -> None:
    """Write ``traced`` for ``key`` atomically (uncompressed: its float rays do not compress, and it is read
    more often than written)."""
    arrays: dict[str, NDArray] = {}
    schema = _flatten(traced, "traced", arrays)
    arrays["key"] = np.array(key)
    arrays["schema"] = np.array(json.dumps(schema))
    with atomic_path(Path(cache_dir) / FILE) as tmp:
        write_npz(tmp, arrays, level=None)


def _flatten(value: Any, name: str, arrays: dict[str, NDArray]) -> dict:
    """``value``'s structure (the schema) with its arrays put in ``arrays`` under names below ``name``."""
    if value is None:
        return {"t": "none"}
    if isinstance(value, (bool, int, float, np.integer, np.floating)):
        return {"t": "number", "v": value.item() if isinstance(value, np.generic) else value}
    if isinstance(value, np.ndarray):
        arrays[name] = value
        return {"t": "array"}
    if sp.issparse(value):
        m = value.tocsr()
        arrays[f"{name}.data"], arrays[f"{name}.indices"], arrays[f"{name}.indptr"] = m.data, m.indices, m.indptr
        return {"t": "csr", "shape": list(m.shape)}
    if isinstance(value, dict):
        return {"t": "dict", "items": {k: _flatten(v, f"{name}.{k}", arrays) for k, v in value.items()}}
    if isinstance(value, (list, tuple)):
        return {"t": type(value).__name__, "items": [_flatten(v, f"{name}.{i}", arrays) for i, v in enumerate(value)]}
    if dataclasses.is_dataclass(value) and type(value).__name__ in DATACLASSES:
        return {"t": "dataclass", "class": type(value).__name__,
                "fields": {f.name: _flatten(getattr(value, f.name), f"{name}.{f.name}", arrays)
                           for f in dataclasses.fields(value)}}
    raise TypeError(f"the objects' cache cannot hold {name} ({type(value).__name__})")


def _unflatten(schema: dict, name: str, z) -> Any:
    t = schema["t"]
    if t == "none":
        return None
    if t == "number":
        return schema["v"]
    if t == "array":
        return z[name]
    if t == "csr":
        return sp.csr_matrix((z[f"{name}.data"], z[f"{name}.indices"], z[f"{name}.indptr"]),
                             shape=tuple(schema["shape"]))
    if t == "dict":
        return {k: _unflatten(v, f"{name}.{k}", z) for k, v in schema["items"].items()}
    if t in ("list", "tuple"):
        items = [_unflatten(v, f"{name}.{i}", z) for i, v in enumerate(schema["items"])]
        return items if t == "list" else tuple(items)
    if t == "dataclass":
        cls = DATACLASSES[schema["class"]]
        return cls(**{k: _unflatten(v, f"{name}.{k}", z) for k, v in schema["fields"].items()})
    raise ValueError(f"unknown entry {t!r} in the objects' cache")


__all__ = ["OBJECTS_FORMAT", "objects_key", "load_traced", "save_traced"]
