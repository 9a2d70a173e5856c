"""The scene bundle (SPEC §4): ``load_scene(path) -> Scene``, validated once.

Every problem is raised as :class:`~sunlit.validate.InputError` naming the
file and key, before any work starts. Heavy inputs (mesh, environment map)
are read here too, since checking them needs their contents.
"""

from __future__ import annotations

import csv
import glob
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
from numpy.typing import NDArray

from .conventions import Camera, make_camera
from .io.images import (HDR_SUFFIXES, LDR_SUFFIXES, ToneCurve, image_size, parse_tone_curve,
                        read_hdr, read_mask)
from .io.meshes import MESH_SUFFIXES, Mesh, load_mesh
from .io.video import probe_video
from .options import CompositeOptions, EstimationOptions, PrepareOptions, keys, parse_section  # the options re-exported here too
from .solar import parse_time
from .validate import (InputError, expect_file, expect_finite_image, expect_number,
                       expect_string, expect_vector, reject_unknown)

SCENE_FILE = "scene.toml"

SECTIONS = {
    "site": {"latitude", "longitude", "elevation_m", "timezone"},
    "geometry": {"mesh", "non_diffuse", "non_diffuse_boxes"},
    "envmap": {"image", "position", "captured_at", "heading_deg", "diffuse_mask",
               "sun_irradiance"},
    "camera": {"width", "height", "fov_deg", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2",
               "position", "look_at", "up", "transfer", "diffuse_mask", "stabilize", "refine_pose",
               "exposure_ev", "reference_luminance"},
    "frames": {"video", "start", "interval_s", "count", "images", "timestamps"},
    "objects": {"mesh", "position", "rotation_deg", "scale", "albedo", "roughness", "metallic"},
    "prepare": keys(PrepareOptions),
    "probes": {"bounds", "spacing_m"},
    "estimation": keys(EstimationOptions),
    "composite": keys(CompositeOptions),
    "truth": {"file"},
}
REQUIRED_SECTIONS = ("site", "geometry", "envmap", "camera", "frames")


@dataclass(frozen=True)
class Site:
    latitude: float
    longitude: float
    elevation_m: float
    timezone: str | None


MAX_NAMES_LISTED = 30   # part names an unmatched [geometry] non_diffuse pattern's message lists


@dataclass(frozen=True)
class NonDiffuse:
    """``[geometry] non_diffuse`` and ``non_diffuse_boxes``: the parts of the site that are not Lambertian
    (glass, water, metal), which ``prepare`` renders into both views' diffuse masks.

    Attributes
    ----------
    patterns : tuple of str
        Glob patterns of the mesh's part names (:meth:`~sunlit.io.meshes.Mesh.named_faces`).
    faces : (F,) bool or None
        The mesh's faces that a pattern names; None without patterns.
    boxes : (B, 2, 3) float64
        Axis-aligned boxes, each ``[min, max]`` corner, world ENU metres.
    """

    patterns: tuple[str, ...]
    faces: NDArray[np.bool_] | None
    boxes: NDArray[np.float64]


@dataclass
class Envmap:
    """The captured HDR panorama and where/when it was taken.

    Attributes
    ----------
    radiance : (H, 2H, 3) float32
        Linear HDR radiance, equirectangular (SPEC §3).
    position : (3,) float64
        Capture point, world ENU metres.
    diffuse_mask : (H, 2H) bool or None
        True where the surface is Lambertian and usable.
    sun_irradiance : (3,) float64 or None
        Sun irradiance at capture time in the panorama's units, if given.
    """

    path: Path
    radiance: NDArray[np.float32]
    position: NDArray[np.float64]
    captured_at: datetime
    heading_deg: float
    diffuse_mask: NDArray[np.bool_] | None
    sun_irradiance: NDArray[np.float64] | None
    heading_auto: bool = False       # heading_deg = "auto": prepare finds it (and sets heading_deg)

    @property
    def height(self) -> int:
        return self.radiance.shape[0]


@dataclass(frozen=True)
class Photometry:
    """How the camera's units turn into photometric ones (``[camera] exposure_ev`` or
    ``reference_luminance``; SPEC §14's "photometric units when the user gives them").

    ``exposure_ev``: the frames' EV100 (``log2(N^2 / t) - log2(ISO / 100)``; a frame whose timestamps row
    gives ``exposure`` stops has ``exposure_ev - stops``). ``reference``: the mean luminance in cd/m^2
    measured over the pixel box ``(x0, y0, x1, y1)`` (end-exclusive) of the frame ``reference_frame``.
    """

    exposure_ev: float | None = None
    reference_frame: int | None = None
    reference_box: tuple[int, int, int, int] | None = None
    reference_cd_m2: float | None = None


@dataclass
class CameraSetup:
    """``[camera]``: the pinhole camera, its tone curve, its diffuse mask and the real-camera options.

    ``stabilize``: register each frame to the first before estimating (SPEC §12);
    ``refine_pose``: ``prepare`` aligns the model to the first frame and corrects the pose.
    """

    camera: Camera
    tone_curve: ToneCurve
    diffuse_mask: NDArray[np.bool_] | None
    stabilize: bool = False
    refine_pose: bool = False
    photometry: Photometry | None = None


@dataclass(frozen=True)
class Frame:
    """One input frame: a still file or an index into the video."""

    index: int
    time: datetime
    file: Path | None = None
    video_index: int | None = None
    exposure_stops: float | None = None


@dataclass
class Frames:
    frames: list[Frame]
    video: Path | None = None
    fps: float | None = None


MIN_ROUGHNESS = 0.05   # glTF roughness; below it a reflection is sharper than the sky bins and nodes resolve


@dataclass
class SceneObject:
    """An ``[[objects]]`` table: a mesh vertex ``v`` goes to ``R @ (scale * v) + position`` (``place_objects``).

    Attributes
    ----------
    position : (3,) float64
        Where the mesh's own origin goes, world ENU metres (not its centre or base).
    rotation_deg : (3,) float64
        Degrees about the world x, then y, then z axis (extrinsic, ``R = Rz @ Ry @ Rx``), right-handed:
        a positive z angle turns the object counter-clockwise seen from above, from east toward north.
    scale : float
        About the mesh's origin.
    """

    mesh_path: Path
    mesh: Mesh
    position: NDArray[np.float64]
    rotation_deg: NDArray[np.float64]
    scale: float
    albedo: NDArray[np.float64] | None
    roughness: float | None = None     # glTF metallic-roughness; None: Lambertian (no specular)
    metallic: float = 0.0


@dataclass
class Scene:
    """A validated scene bundle."""

    root: Path
    file: Path
    raw: dict[str, Any]
    site: Site
    mesh_path: Path
    mesh: Mesh
    envmap: Envmap
    camera: CameraSetup
    frames: Frames
    objects: list[SceneObject] = field(default_factory=list)
    non_diffuse: NonDiffuse | None = None
    prepare: PrepareOptions = field(default_factory=PrepareOptions)
    probes: dict[str, Any] = field(default_factory=dict)
    estimation: EstimationOptions = field(default_factory=EstimationOptions)
    composite: CompositeOptions = field(default_factory=CompositeOptions)
    truth_path: Path | None = None


# ---------------------------------------------------------------- sections


def _site(t: dict, f: Path) -> Site:
    for key in ("latitude", "longitude"):
        if key not in t:
            raise InputError(f, f"site.{key}", "missing required key")
    lat = expect_number(t["latitude"], f, "site.latitude", lo=-90.0, hi=90.0)
    lon = expect_number(t["longitude"], f, "site.longitude", lo=-180.0, hi=180.0)
    elev = expect_number(t.get("elevation_m", 0.0), f, "site.elevation_m", lo=-500.0, hi=9000.0)
    tz = t.get("timezone")
    if tz is not None:
        expect_string(tz, f, "site.timezone")
        try:
            ZoneInfo(tz)
        except (ZoneInfoNotFoundError, ValueError):
            raise InputError(f, "site.timezone", f"unknown IANA timezone {tz!r}") from None
    return Site(float(lat), float(lon), float(elev), tz)


def _time(value: Any, f: Path, key: str, site: Site) -> datetime:
    try:
        return parse_time(value, timezone=site.timezone, what=key)
    except ValueError as exc:
        msg = str(exc).split(": ", 1)[-1]
        raise InputError(f, key, msg) from None


def _need(t: dict, key: str, f: Path, section: str) -> Any:
    if key not in t:
        raise InputError(f, f"{section}.{key}", "missing required key")
    return t[key]


def _mesh(root: Path, value: Any, f: Path, key: str) -> tuple[Path, Mesh]:
    path = expect_file(root, value, f, key)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f, key, f"unsupported mesh format {path.suffix!r} "
                         f"(expected {', '.join(MESH_SUFFIXES)})")
    try:
        mesh = load_mesh(path)
    except ValueError as exc:
        raise InputError(path, key, str(exc).replace(f"mesh {path} ", "mesh ")) from None
    return path, mesh


def _non_diffuse(t: dict, f: Path, mesh_path: Path, mesh: Mesh) -> NonDiffuse | None:
    """``[geometry] non_diffuse`` (glob patterns of the mesh's part names, each matching one at least) and
    ``non_diffuse_boxes`` (``[xmin, ymin, zmin, xmax, ymax, zmax]`` each, ENU metres)."""
    if "non_diffuse" not in t and "non_diffuse_boxes" not in t:
        return None
    patterns = t.get("non_diffuse", [])
    if not isinstance(patterns, list):
        raise InputError(f, "geometry.non_diffuse", f"expected a list of part names or glob patterns, got {patterns!r}")
    faces = None
    for i, pattern in enumerate(patterns):
        key = f"geometry.non_diffuse[{i}]"
        if not expect_string(pattern, f, key):
            raise InputError(f, key, "expected a part name or glob pattern, got an empty string")
        named = mesh.named_faces(pattern)
        if not named.any():
            names = mesh.names()
            if not names:
                raise InputError(f, key, f"{pattern!r}: {mesh_path.name} names none of its parts (PLY, STL and OFF "
                                 "hold no names; OBJ's o, g, usemtl and glTF's node, mesh and material names are "
                                 "read): give non_diffuse_boxes instead")
            listed = ", ".join(names[:MAX_NAMES_LISTED]) + (f" and {len(names) - MAX_NAMES_LISTED} more"
                                                             if len(names) > MAX_NAMES_LISTED else "")
            raise InputError(f, key, f"{pattern!r} matches no part of {mesh_path.name} (its parts are named: {listed})")
        faces = named if faces is None else faces | named
    boxes = t.get("non_diffuse_boxes", [])
    if not isinstance(boxes, list):
        raise InputError(f, "geometry.non_diffuse_boxes", "expected a list of boxes "
                         f"[xmin, ymin, zmin, xmax, ymax, zmax], got {boxes!r}")
    corners = []
    for i, box in enumerate(boxes):
        key = f"geometry.non_diffuse_boxes[{i}]"
        b = expect_vector(box, f, key, length=6)
        if np.any(b[3:] <= b[:3]):
            raise InputError(f, key, f"expected [xmin, ymin, zmin, xmax, ymax, zmax] with max > min on every axis, "
                             f"got {box!r}")
        corners.append(b.reshape(2, 3))
    return NonDiffuse(tuple(patterns), faces, np.array(corners, np.float64).reshape(-1, 2, 3))


def _mask(root: Path, value: Any, f: Path, key: str, shape: tuple[int, int]) -> NDArray[np.bool_]:
    path = expect_file(root, value, f, key)
    try:
        mask = read_mask(path)
    except ValueError as exc:
        raise InputError(path, key, str(exc)) from None
    if mask.shape != shape:
        raise InputError(path, key, f"mask is {mask.shape[1]}x{mask.shape[0]}, "
                         f"expected {shape[1]}x{shape[0]}")
    return mask


def _envmap(t: dict, f: Path, root: Path, site: Site) -> Envmap:
    path = expect_file(root, _need(t, "image", f, "envmap"), f, "envmap.image")
    if path.suffix.lower() not in HDR_SUFFIXES:
        raise InputError(f, "envmap.image", f"expected an HDR image ({', '.join(HDR_SUFFIXES)}), "
                         f"got {path.name!r}")
    try:
        radiance = read_hdr(path)
    except ValueError as exc:
        raise InputError(path, "envmap.image", str(exc)) from None
    expect_finite_image(radiance, path, "envmap.image")
    h, w = radiance.shape[:2]
    if w != 2 * h:
        raise InputError(path, "envmap.image", f"equirectangular panorama must be 2:1, got {w}x{h}")
    if np.any(radiance < 0):
        raise InputError(path, "envmap.image", "radiance must be non-negative")
    position = expect_vector(_need(t, "position", f, "envmap"), f, "envmap.position")
    captured = _time(_need(t, "captured_at", f, "envmap"), f, "envmap.captured_at", site)
    auto = t.get("heading_deg") == "auto"
    if isinstance(t.get("heading_deg"), str) and not auto:
        raise InputError(f, "envmap.heading_deg", f'expected degrees or "auto", got {t["heading_deg"]!r}')
    heading = 0.0 if auto else float(expect_number(t.get("heading_deg", 0.0), f, "envmap.heading_deg"))
    mask = None
    if "diffuse_mask" in t:
        mask = _mask(root, t["diffuse_mask"], f, "envmap.diffuse_mask", (h, w))
    sun = None
    if "sun_irradiance" in t:
        sun = expect_vector(t["sun_irradiance"], f, "envmap.sun_irradiance", lo=0.0)
    return Envmap(path, radiance, position, captured, heading, mask, sun, heading_auto=auto)


def camera_intrinsics(t: dict, f: Path, *, default_fov_deg: float | None = None, missing_hint: str = ""
                      ) -> tuple[int, int, dict[str, Any], list[float]]:
    """``[camera]``'s size, intrinsics (``fov_deg`` or ``fx, fy, cx, cy``, as ``make_camera``'s keywords)
    and distortion ``k1, k2, p1, p2``, checked. ``default_fov_deg``: taken when neither is given
    (a calibration that fits the field of view); else that is an error, ``missing_hint`` added."""
    w = expect_number(_need(t, "width", f, "camera"), f, "camera.width", integer=True, positive=True)
    h = expect_number(_need(t, "height", f, "camera"), f, "camera.height", integer=True, positive=True)
    has_fov = "fov_deg" in t
    intr = [k for k in ("fx", "fy", "cx", "cy") if k in t]
    if has_fov and intr:
        raise InputError(f, "camera.fov_deg", f"give fov_deg or fx, fy, cx, cy, not both (also got {', '.join(intr)})")
    kwargs: dict[str, Any] = {}
    if has_fov:
        kwargs["fov_deg"] = expect_number(t["fov_deg"], f, "camera.fov_deg", lo=1e-3, hi=179.0)
    elif len(intr) == 4:
        for k in intr:
            kwargs[k] = expect_number(t[k], f, f"camera.{k}", positive=k in ("fx", "fy"))
    elif not intr and default_fov_deg is not None:
        kwargs["fov_deg"] = default_fov_deg
    else:
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in t]
        raise InputError(f, "camera.fov_deg" if not intr else f"camera.{missing[0]}",
                         "missing: give fov_deg or all of fx, fy, cx, cy" + missing_hint)
    dist = [float(expect_number(t.get(k, 0.0), f, f"camera.{k}")) for k in ("k1", "k2", "p1", "p2")]
    return int(w), int(h), kwargs, dist


def _camera(t: dict, f: Path, root: Path) -> CameraSetup:
    w, h, kwargs, dist = camera_intrinsics(t, f)
    position = expect_vector(_need(t, "position", f, "camera"), f, "camera.position")
    look_at = expect_vector(_need(t, "look_at", f, "camera"), f, "camera.look_at")
    up = expect_vector(t.get("up", [0.0, 0.0, 1.0]), f, "camera.up")
    try:
        camera = make_camera(w, h, position, look_at, up, distortion=dist, **kwargs)
    except ValueError as exc:
        raise InputError(f, "camera.look_at", str(exc)) from None
    transfer_spec = expect_string(t.get("transfer", "srgb"), f, "camera.transfer")
    try:
        transfer = parse_tone_curve(transfer_spec, root)
    except ValueError as exc:
        raise InputError(f, "camera.transfer", str(exc)) from None
    mask = None
    if "diffuse_mask" in t:
        mask = _mask(root, t["diffuse_mask"], f, "camera.diffuse_mask", (h, w))
    flags = {}
    for key in ("stabilize", "refine_pose"):
        value = t.get(key, False)
        if not isinstance(value, bool):
            raise InputError(f, f"camera.{key}", f"expected true or false, got {value!r}")
        flags[key] = value
    return CameraSetup(camera, transfer, mask, **flags, photometry=_photometry(t, f, w, h))


def _photometry(t: dict, f: Path, w: int, h: int) -> Photometry | None:
    """``[camera] exposure_ev`` (a number) or ``reference_luminance = {frame, box, cd_m2}`` (not both)."""
    if "exposure_ev" in t and "reference_luminance" in t:
        raise InputError(f, "camera.reference_luminance", "give exposure_ev or reference_luminance, not both")
    if "exposure_ev" in t:
        return Photometry(exposure_ev=expect_number(t["exposure_ev"], f, "camera.exposure_ev", lo=-10.0, hi=30.0))
    if "reference_luminance" not in t:
        return None
    ref, key = t["reference_luminance"], "camera.reference_luminance"
    if not isinstance(ref, dict):
        raise InputError(f, key, f"expected a table {{frame = 0, box = [x0, y0, x1, y1], cd_m2 = ...}}, got {ref!r}")
    reject_unknown(ref, {"frame", "box", "cd_m2"}, f, key)
    for need in ("frame", "box", "cd_m2"):
        if need not in ref:
            raise InputError(f, f"{key}.{need}", "missing")
    frame = int(expect_number(ref["frame"], f, f"{key}.frame", lo=0, integer=True))
    box = expect_vector(ref["box"], f, f"{key}.box", length=4, lo=0)
    x0, y0, x1, y1 = (int(v) for v in box)
    if not (np.all(box == np.round(box)) and x0 < x1 <= w and y0 < y1 <= h):
        raise InputError(f, f"{key}.box", f"expected whole pixels x0 < x1 <= {w}, y0 < y1 <= {h}, got {box.tolist()}")
    cd = expect_number(ref["cd_m2"], f, f"{key}.cd_m2", positive=True)
    return Photometry(reference_frame=frame, reference_box=(x0, y0, x1, y1), reference_cd_m2=cd)


def _read_timestamps(path: Path, f: Path, site: Site) -> list[tuple[str, datetime, float | None]]:
    rows = []
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = [c.strip() for c in (reader.fieldnames or [])]
        if "file" not in cols or "time" not in cols:
            raise InputError(path, "frames.timestamps", f"CSV needs columns file,time[,exposure], got {cols}")
        extra = set(cols) - {"file", "time", "exposure"}
        if extra:
            raise InputError(path, "frames.timestamps", f"unknown CSV column(s) {sorted(extra)}")
        for line_no, row in enumerate(reader, start=2):
            row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
            where = f"frames.timestamps (line {line_no})"
            t = _time(row["time"], path, where, site)
            exposure = None
            if row.get("exposure"):
                try:
                    exposure = float(row["exposure"])
                except ValueError:
                    raise InputError(path, where, f"exposure: expected a number of stops, got {row['exposure']!r}") from None
                if not np.isfinite(exposure):
                    raise InputError(path, where, f"exposure must be finite, got {row['exposure']!r}")
            rows.append((row["file"], t, exposure))
    if not rows:
        raise InputError(path, "frames.timestamps", "CSV has no rows")
    return rows


def _frames(t: dict, f: Path, root: Path, site: Site, camera: Camera) -> Frames:
    has_video, has_images = "video" in t, "images" in t
    if has_video == has_images:
        raise InputError(f, "frames", "give either video (with start, interval_s) or images (with timestamps)")
    count = None
    if "count" in t:
        count = int(expect_number(t["count"], f, "frames.count", integer=True, positive=True))
    if has_video:
        for k in ("timestamps",):
            if k in t:
                raise InputError(f, f"frames.{k}", "only used with frames.images")
        path = expect_file(root, t["video"], f, "frames.video")
        try:
            info = probe_video(path)
        except ValueError as exc:
            raise InputError(path, "frames.video", str(exc)) from None
        if (info.width, info.height) != (camera.width, camera.height):
            raise InputError(path, "frames.video", f"video is {info.width}x{info.height}, "
                             f"camera is {camera.width}x{camera.height}")
        start = _time(_need(t, "start", f, "frames"), f, "frames.start", site)
        interval = float(expect_number(_need(t, "interval_s", f, "frames"), f, "frames.interval_s", positive=True))
        n = info.frame_count
        if count is not None:
            if count > n:
                raise InputError(f, "frames.count", f"count = {count} but {path.name} has {n} frames")
            n = count
        frames = [Frame(i, start + timedelta(seconds=interval * i), video_index=i) for i in range(n)]
        return Frames(frames, video=path, fps=info.fps or 1.0 / interval)
    for k in ("start", "interval_s"):
        if k in t:
            raise InputError(f, f"frames.{k}", "only used with frames.video")
    pattern = expect_string(t["images"], f, "frames.images")
    matched = sorted(Path(p).resolve() for p in glob.glob(str(root / pattern)))
    matched = [p for p in matched if p.suffix.lower() in LDR_SUFFIXES + HDR_SUFFIXES]
    if not matched:
        raise InputError(f, "frames.images", f"no image matches {pattern!r}")
    ts_path = expect_file(root, _need(t, "timestamps", f, "frames"), f, "frames.timestamps")
    rows = _read_timestamps(ts_path, f, site)
    by_path = {p: p for p in matched}
    frames = []
    for i, (name, time, exposure) in enumerate(rows):
        candidates = [(root / name).resolve(), (ts_path.parent / name).resolve()]
        path = next((c for c in candidates if c.is_file()), None)
        if path is None:
            raise InputError(ts_path, "frames.timestamps", f"names a missing image {name!r}")
        if path not in by_path:
            raise InputError(ts_path, "frames.timestamps", f"{name!r} does not match frames.images = {pattern!r}")
        frames.append(Frame(i, time, file=path, exposure_stops=exposure))
    named = {fr.file for fr in frames}
    unnamed = [p for p in matched if p not in named]
    if unnamed:
        raise InputError(ts_path, "frames.timestamps", f"no timestamp for image {unnamed[0].name!r}")
    if count is not None:
        if count > len(frames):
            raise InputError(f, "frames.count", f"count = {count} but only {len(frames)} images are given")
        frames = frames[:count]
    for fr in frames:
        try:
            size = image_size(fr.file)
        except Exception:  # a broken file is the frame's problem: reported and skipped when it is read
            continue
        if size != (camera.width, camera.height):
            raise InputError(fr.file, "frames.images", f"image is {size[0]}x{size[1]}, "
                             f"camera is {camera.width}x{camera.height}")
    return Frames(frames)


def _objects(items: Any, f: Path, root: Path) -> list[SceneObject]:
    if not isinstance(items, list):
        raise InputError(f, "objects", "expected [[objects]] tables")
    out = []
    for i, t in enumerate(items):
        sec = f"objects[{i}]"
        if not isinstance(t, dict):
            raise InputError(f, sec, "expected a table")
        reject_unknown(t, SECTIONS["objects"], f, sec)
        path, mesh = _mesh(root, _need(t, "mesh", f, sec), f, f"{sec}.mesh")
        position = expect_vector(t.get("position", [0.0, 0.0, 0.0]), f, f"{sec}.position")
        if isinstance(t.get("rotation_deg"), (int, float)) and not isinstance(t["rotation_deg"], bool):
            turn = t["rotation_deg"]         # one angle: the likely meaning is a turn about the vertical
            raise InputError(f, f"{sec}.rotation_deg", f"expected [x, y, z], degrees about the world x, then y, then "
                             f"z axis, got {turn!r}: a turn about the vertical is [0, 0, {turn!r}] (a positive angle "
                             "turns the object counter-clockwise seen from above, from east toward north)")
        rotation = expect_vector(t.get("rotation_deg", [0.0, 0.0, 0.0]), f, f"{sec}.rotation_deg")
        scale = float(expect_number(t.get("scale", 1.0), f, f"{sec}.scale", positive=True))
        albedo = None
        if "albedo" in t:
            albedo = expect_vector(t["albedo"], f, f"{sec}.albedo", lo=0.0, hi=1.0)
        roughness = None
        if "roughness" in t:
            roughness = float(expect_number(t["roughness"], f, f"{sec}.roughness", lo=MIN_ROUGHNESS, hi=1.0))
        metallic = float(expect_number(t.get("metallic", 0.0), f, f"{sec}.metallic", lo=0.0, hi=1.0))
        if "metallic" in t and roughness is None:
            raise InputError(f, f"{sec}.metallic", f"a metallic object needs its roughness too ({MIN_ROUGHNESS} "
                             "polished .. 1 matt)")
        out.append(SceneObject(path, mesh, position, rotation, scale, albedo, roughness, metallic))
    return out


def _probes(t: dict, f: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "bounds" in t:
        b = t["bounds"]
        if not isinstance(b, list) or len(b) != 2:
            raise InputError(f, "probes.bounds", f"expected [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {b!r}")
        lo = expect_vector(b[0], f, "probes.bounds[0]")
        hi = expect_vector(b[1], f, "probes.bounds[1]")
        if np.any(hi <= lo):
            raise InputError(f, "probes.bounds", f"max must exceed min on every axis, got {b!r}")
        out["bounds"] = np.stack([lo, hi])
    if "spacing_m" in t:
        out["spacing_m"] = float(expect_number(t["spacing_m"], f, "probes.spacing_m", positive=True))
    return out


def read_scene_file(path: str | Path) -> tuple[Path, dict[str, Any]]:
    """The scene file of ``path`` (a bundle folder or the ``.toml`` itself) and its TOML, not yet
    validated.

    Raises
    ------
    InputError
        When the file is missing, not UTF-8 or not TOML.
    """
    path = Path(path)
    f = path if (path.suffix == ".toml" and not path.is_dir()) else path / SCENE_FILE
    if not f.is_file():
        raise InputError(f, None, "scene file not found")
    data = f.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:      # TOML is UTF-8 (a Latin-1 or Windows-1252 editor writes otherwise)
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f, None, f"not UTF-8 (TOML files must be): byte 0x{data[exc.start]:02x} on line {line}; "
                         "save the file as UTF-8") from None
    try:
        return f, tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f, None, f"invalid TOML: {exc}") from None


def load_scene(path: str | Path) -> Scene:
    """Parse and validate a scene bundle.

    Parameters
    ----------
    path : folder holding ``scene.toml``, or the ``.toml`` file itself.

    Raises
    ------
    InputError
        For any problem, naming the file and key (SPEC §4).
    """
    f, raw = read_scene_file(path)
    root = f.parent.resolve()
    reject_unknown(raw, set(SECTIONS), f, "")
    for sec in REQUIRED_SECTIONS:
        if sec not in raw:
            raise InputError(f, sec, "missing required section")
    for sec, table in raw.items():
        if sec == "objects":
            continue
        if not isinstance(table, dict):
            raise InputError(f, sec, f"expected a [{sec}] table, got {table!r}")
        reject_unknown(table, SECTIONS[sec], f, sec)
    site = _site(raw["site"], f)
    mesh_path, mesh = _mesh(root, _need(raw["geometry"], "mesh", f, "geometry"), f, "geometry.mesh")
    non_diffuse = _non_diffuse(raw["geometry"], f, mesh_path, mesh)
    envmap = _envmap(raw["envmap"], f, root, site)
    camera = _camera(raw["camera"], f, root)
    frames = _frames(raw["frames"], f, root, site, camera.camera)
    ph = camera.photometry
    if ph is not None and ph.reference_frame is not None and ph.reference_frame >= len(frames.frames):
        raise InputError(f, "camera.reference_luminance.frame",
                         f"frame {ph.reference_frame} of {len(frames.frames)} (0-based)")
    objects = _objects(raw.get("objects", []), f, root)
    truth = None
    if "truth" in raw:
        truth = expect_file(root, _need(raw["truth"], "file", f, "truth"), f, "truth.file")
    return Scene(root=root, file=f.resolve(), raw=raw, site=site, mesh_path=mesh_path, mesh=mesh,
                 envmap=envmap, camera=camera, frames=frames, objects=objects, non_diffuse=non_diffuse,
                 prepare=parse_section(PrepareOptions, raw.get("prepare", {}), f, "prepare"),
                 probes=_probes(raw.get("probes", {}), f),
                 estimation=parse_section(EstimationOptions, raw.get("estimation", {}), f, "estimation"),
                 composite=parse_section(CompositeOptions, raw.get("composite", {}), f, "composite"),
                 truth_path=truth)


def bundled_scene() -> Path:
    """The sample scene shipped in the repository (``examples/courtyard``)."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent / "examples" / "courtyard"
        if (cand / "scene.toml").is_file():
            return cand
    raise InputError(None, None, "the bundled sample scene examples/courtyard was not found "
                     "(run from a checkout of the sunlit repository)")
