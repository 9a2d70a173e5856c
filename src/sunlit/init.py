"""``sunlit init DIR``: a commented ``scene.toml`` from the files a user has (SPEC §13).

It looks in ``DIR`` for the site's mesh, the HDR panorama, the frames (stills
or one video) and the diffuse masks, reads what the files themselves say
(image sizes; frame times from a ``file,time`` CSV, else from EXIF
``DateTimeOriginal`` with ``OffsetTimeOriginal``, else a video's
``creation_time``; the site's position from EXIF GPS; the field of view from
EXIF ``FocalLengthIn35mmFilm``), takes the rest from flags, and writes every
key with what it means. What it could not find is written commented out,
marked ``TODO``, and listed on the command line; so is what is still rough
or to do: the panorama's heading ``"auto"`` when ``--heading`` does not give
it, a camera pose and field of view no calibration has fitted, the objects
(never placed: init cannot know where they go).
"""

from __future__ import annotations

import csv
import json
import os
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from .io.atomic import write_text
from .io.exif import exif_fov, exif_gps, exif_time
from .io.images import HDR_SUFFIXES, LDR_SUFFIXES, image_size, read_hdr
from .io.meshes import MESH_SUFFIXES, load_mesh
from .validate import InputError

VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".m4v", ".webm")
CALIBRATE = "sunlit calibrate {folder} --points PAIRS.csv --fit-fov --write"   # what fits a typed-in pose


@dataclass
class Found:
    """What ``init`` knows of a bundle: each key's value (or None) and the comment it gets."""

    values: dict[tuple[str, str], Any] = field(default_factory=dict)
    notes: dict[tuple[str, str], str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    rough: list[str] = field(default_factory=list)       # written but rough (a guess, a flag's value), or to do
    written: list[Path] = field(default_factory=list)

    def set(self, section: str, key: str, value: Any, note: str) -> None:
        self.values[(section, key)] = value
        self.notes[(section, key)] = note
        if value is None:
            self.missing.append(f"[{section}] {key}: {note}")


def _files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in suffixes
                  and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def _rel(folder: Path, p: Path) -> str:
    return p.relative_to(folder).as_posix()


def _video_start(path: Path) -> tuple[str | None, float | None, tuple[int, int]]:
    """A video's ``creation_time`` (ISO 8601), its frame interval (s) and its size."""
    import av   # heavy: only a video bundle needs it

    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            created = c.metadata.get("creation_time") or s.metadata.get("creation_time")
            rate = float(s.average_rate) if s.average_rate else None
            size = (s.codec_context.width, s.codec_context.height)
    except (av.error.FFmpegError, IndexError) as exc:
        raise InputError(path, "frames.video", f"cannot read the video: {exc}") from None
    if created:
        created = created.replace("Z", "+00:00")
    return created, (1.0 / rate if rate else None), size


# ---------------------------------------------------------------- the sections


def _site(found: Found, args: dict, frames: list[Path]) -> None:
    gps = next((g for g in (exif_gps(p) for p in frames[:3]) if g), None)
    for key, i, what in (("latitude", 0, "degrees north"), ("longitude", 1, "degrees east")):
        value = args.get(key) if args.get(key) is not None else (gps[i] if gps else None)
        note = what + (" (from the frames' EXIF GPS)" if args.get(key) is None and gps else "")
        found.set("site", key, value, note if value is not None else f"{what}: TODO (--{key})")
    elev = args.get("elevation_m") if args.get("elevation_m") is not None else (gps[2] if gps else None)
    found.set("site", "elevation_m", elev if elev is not None else 0.0, "metres above sea level (refraction)")
    found.set("site", "timezone", args.get("timezone") or None,
              "IANA time zone of naive times" if args.get("timezone") else "IANA time zone, e.g. Europe/Copenhagen: "
              "TODO (--timezone): some times have no UTC offset")


def _geometry(found: Found, folder: Path, args: dict) -> list[Path]:
    """The site mesh (``--mesh``, else the mesh of the largest extent: a site is larger than the
    objects placed in it); the other meshes are returned as objects."""
    meshes = _files(folder, MESH_SUFFIXES)
    site = folder / args["mesh"] if args.get("mesh") else (max(meshes, key=_extent) if meshes else None)
    found.set("geometry", "mesh", _rel(folder, site) if site else None,
              "the static site, world ENU metres" if site else "the site's mesh (OBJ, PLY, glTF): TODO")
    return [m for m in meshes if m != site]


def _extent(path: Path) -> float:
    """A mesh's bounding-box diagonal (metres); 0 for one that cannot be read."""
    try:
        v = load_mesh(path).vertices
    except ValueError:
        return 0.0
    return float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0


def _envmap(found: Found, folder: Path, args: dict) -> tuple[Path | None, tuple[int, int] | None]:
    """The [envmap] keys; the panorama and its size (``--panorama``, else the first 2:1 HDR image)."""
    sizes = {p: _hdr_size(p) for p in ([folder / args["panorama"]] if args.get("panorama")
                                       else _files(folder, HDR_SUFFIXES))}
    pano = next((p for p, size in sizes.items() if args.get("panorama") or (size and size[0] == 2 * size[1])), None)
    found.set("envmap", "image", _rel(folder, pano) if pano else None,
              "the HDR panorama, equirectangular 2:1" if pano else "the HDR panorama (EXR): TODO (sunlit hdr makes one)")
    found.set("envmap", "position", args.get("envmap_position"),
              "where the panorama was taken, ENU metres" if args.get("envmap_position") is not None
              else "where the panorama was taken, ENU metres: TODO (--envmap-position)")
    found.set("envmap", "captured_at", args.get("captured_at"),
              "when the panorama was taken" if args.get("captured_at")
              else "when the panorama was taken, ISO 8601: TODO (--captured-at)")
    _heading(found, args.get("heading"))
    return pano, sizes.get(pano)


def _heading(found: Found, heading: float | str | None) -> None:
    """``heading_deg``: ``--heading``'s degrees or ``"auto"``; without it ``"auto"`` too, marked TODO (a
    missing key would mean 0, north, which nothing on the site said)."""
    what = "azimuth of the panorama's centre column, degrees clockwise from north"
    if heading is None:
        found.set("envmap", "heading_deg", "auto", f"{what}: TODO if you know it; \"auto\": prepare finds it "
                  "from the capture's shadows")
        found.rough.append("[envmap] heading_deg: unknown, \"auto\": prepare finds it from the capture's "
                           "shadows and prints it (--heading DEG when you know the centre column's azimuth)")
    elif heading == "auto":
        found.set("envmap", "heading_deg", "auto", f"{what}: \"auto\", prepare finds it from the capture's shadows")
    else:
        found.set("envmap", "heading_deg", float(heading), what)


def _hdr_size(p: Path) -> tuple[int, int] | None:
    """(width, height) of an HDR image; None when it cannot be read."""
    try:
        h, w = read_hdr(p).shape[:2]
    except ValueError:
        return None
    return w, h


def _masks(found: Found, folder: Path, camera_size: tuple[int, int] | None, pano_size: tuple[int, int] | None) -> None:
    for m in _files(folder, (".png",)):
        if "mask" not in m.stem.lower() and "diffuse" not in m.stem.lower():
            continue
        size = image_size(m)
        if size == pano_size:
            found.set("envmap", "diffuse_mask", _rel(folder, m), "white = matte surface sunlit may sample")
        elif size == camera_size:
            found.set("camera", "diffuse_mask", _rel(folder, m), "white = matte surface sunlit may sample")


def _frames(found: Found, folder: Path, args: dict, pano: Path | None) -> tuple[list[Path], tuple[int, int] | None]:
    """Stills (with their times) or a video: the [frames] keys; the stills and the camera's size."""
    videos = _files(folder, VIDEO_SUFFIXES)
    stills = [p for p in _files(folder, LDR_SUFFIXES) if "mask" not in p.stem.lower()
              and "diffuse" not in p.stem.lower() and p != pano]
    if args.get("video") or (videos and not stills):
        video = folder / args["video"] if args.get("video") else videos[0]
        created, interval, size = _video_start(video)
        found.set("frames", "video", _rel(folder, video), "the camera's video")
        start = args.get("start") or created
        found.set("frames", "start", start, "the time of the first frame" + (" (the video's creation_time)"
                  if start and not args.get("start") else "") if start else "the first frame's time: TODO (--start)")
        found.set("frames", "interval_s", args.get("interval_s") or interval, "seconds between frames")
        return [], size
    if not stills:
        found.set("frames", "images", None, "the camera's frames (stills or a video): TODO")
        return [], None
    # the folder (and suffix, as written) holding the most stills is the camera's; their commonest size its size
    where = Counter((p.parent, p.suffix) for p in stills).most_common(1)[0][0]
    stills = [p for p in stills if (p.parent, p.suffix) == where]
    size = Counter(image_size(p) for p in stills).most_common(1)[0][0]
    if any(image_size(p) != size for p in stills):
        found.missing.append(f"[frames] images: the stills in {_rel(folder, where[0]) or '.'} differ in size")
    pattern = _glob_of(folder, stills)
    if pattern is None:
        found.set("frames", "images", None, f"the stills share {_rel(folder, where[0]) or 'the folder'} with other "
                  "images no glob leaves out: TODO put the frames in a folder of their own")
        return stills, size
    found.set("frames", "images", pattern, "the stills (a glob)")
    times = _timestamps(found, folder, stills)
    if times is not None:
        found.set("frames", "timestamps", times, "CSV file,time[,exposure]; frames in its order")
    return stills, size


def _glob_of(folder: Path, stills: list[Path]) -> str | None:
    """A glob (case as written: scene.py's glob is case-sensitive) that matches exactly ``stills``:
    ``*.ext`` in their folder, else their common name prefix; None when no such glob does."""
    parent, suffix = stills[0].parent, stills[0].suffix
    prefix = os.path.commonprefix([p.name for p in stills])
    for name in (f"*{suffix}", f"{prefix}*{suffix}"):
        if set(parent.glob(name)) == set(stills):
            return (Path(_rel(folder, parent)) / name).as_posix() if parent != folder else name
    return None


def _timestamps(found: Found, folder: Path, stills: list[Path]) -> str | None:
    """A ``file,time`` CSV already there, else ``frames.csv`` written from the stills' EXIF times."""
    names = {_rel(folder, p) for p in stills}
    for c in _files(folder, (".csv",)):
        try:
            with open(c, newline="", encoding="utf-8-sig") as fh:
                rows = list(csv.DictReader(fh))
        except (UnicodeDecodeError, csv.Error):
            continue                          # not a timestamps CSV
        if rows and {"file", "time"} <= set(rows[0]) and {r["file"] for r in rows} == names:
            return _rel(folder, c)
    times = [exif_time(p) for p in stills]
    if not all(times):
        found.missing.append(f"[frames] timestamps: {sum(t is None for t in times)} of {len(stills)} stills carry "
                             "no EXIF DateTimeOriginal: write frames.csv (columns file,time) yourself")
        return None
    out = folder / "frames.csv"
    write_text(out, "file,time\n" + "".join(f"{_rel(folder, p)},{t}\n" for p, t in zip(stills, times)))
    found.written.append(out)
    return _rel(folder, out)


def _camera(found: Found, folder: Path, args: dict, stills: list[Path], size: tuple[int, int] | None) -> None:
    found.set("camera", "width", size[0] if size else None, "the frames' size in pixels")
    found.set("camera", "height", size[1] if size else None, "")
    fov = args.get("fov_deg") or (exif_fov(stills[0], *size) if stills else None)
    found.set("camera", "fov_deg", fov, "horizontal field of view, degrees" if fov else
              "horizontal field of view: TODO (--fov-deg, or sunlit calibrate --fit-fov)")
    for key, what in (("position", "the camera's optical centre"), ("look_at", "a point it looks at")):
        value = args.get(key)
        found.set("camera", key, value, f"{what}, ENU metres" if value is not None
                  else f"{what}, ENU metres: TODO (sunlit calibrate finds it from point pairs)")
    # a pose typed in is a guess or a survey: nothing here has fitted it to the frames
    given = [key for key in ("position", "look_at", "fov_deg") if args.get(key) is not None]
    calibrate = CALIBRATE.format(folder=folder)
    if given:
        found.rough.append(f"[camera] {', '.join(given)}: as the flags gave them, not fitted to the frames: "
                           f"{calibrate} fits them to point pairs")
    if fov and not args.get("fov_deg"):
        found.rough.append(f"[camera] fov_deg: from the EXIF 35 mm focal length (rounded; a crop or a video mode "
                           f"changes it): {calibrate} fits it")
    found.set("camera", "up", [0.0, 0.0, 1.0], "the image's up direction")
    found.set("camera", "transfer", "srgb", "tone curve: srgb, linear, gamma:<g> or a response-curve file")


def _objects(found: Found, objects: list[str]) -> None:
    """No object is placed: init cannot know where one goes (the other meshes are written commented out)."""
    if objects:
        found.rough.append(f"[[objects]]: {', '.join(objects)} written commented out: give each its position, "
                           "rotation_deg and scale and uncomment it (sunlit view shows where it stands)")
    else:
        found.rough.append("[[objects]]: none: add one to composite (sunlit run without one writes the frames "
                           "as they are; sunlit estimate and export need none)")


def _has_offset(t: str) -> bool:
    try:
        return datetime.fromisoformat(t).tzinfo is not None
    except ValueError:
        return False


def _times(found: Found, folder: Path) -> list[str]:
    """Every time the bundle will hold: the panorama's, a video's start, the timestamps CSV's."""
    times = [found.values.get(("envmap", "captured_at")), found.values.get(("frames", "start"))]
    csv_path = found.values.get(("frames", "timestamps"))
    if csv_path:
        with open(folder / csv_path, newline="", encoding="utf-8-sig") as fh:
            times += [r["time"] for r in csv.DictReader(fh)]
    return [t for t in times if t]


# ---------------------------------------------------------------- writing

SECTIONS = ("site", "geometry", "envmap", "camera", "frames")


def _toml(value: Any) -> str:
    if isinstance(value, float):
        return repr(round(value, 6))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return json.dumps(value)


def render(found: Found, objects: list[str]) -> str:
    """The commented ``scene.toml``."""
    lines = ["# Written by sunlit init: every key with what it means. Keys commented out and marked TODO are",
             "# still needed; a TODO on a key that is set marks a guess to check.",
             "# examples/templates/stills.toml lists every key sunlit accepts.", ""]
    for sec in SECTIONS:
        lines.append(f"[{sec}]")
        for (s, key), value in found.values.items():
            if s != sec:
                continue
            note = found.notes[(s, key)]
            line = f"{key} = {_toml(value)}" if value is not None else f"# {key} = "
            lines.append(f"{line:<44}# {note}" if note else line)
        lines.append("")
    for obj in objects:
        lines += ["# [[objects]]                              # a virtual object: TODO place it (then uncomment)",
                  f'# mesh = "{obj}"',
                  "# position = [0.0, 0.0, 0.0]               # where the mesh's own origin goes, ENU metres",
                  "# rotation_deg = [0.0, 0.0, 0.0]           # degrees about world x, then y, then z; a positive z "
                  "angle turns it counter-clockwise seen from above",
                  "# scale = 1.0                              # about the mesh's origin", ""]
    return "\n".join(lines)


def init_bundle(folder: Path, *, force: bool = False, **args: Any) -> Found:
    """Write ``folder/scene.toml`` from the files there and ``args`` (the command's flags).

    Raises
    ------
    InputError
        When ``folder`` is not a folder, or holds a ``scene.toml`` and ``force`` is not given.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, None, "not a folder: give the folder that holds the mesh, panorama and frames")
    target = folder / "scene.toml"
    if target.exists() and not force:
        raise InputError(target, None, "exists: sunlit init does not overwrite it (--force to replace it)")
    found = Found()
    objects = _geometry(found, folder, args)
    pano, pano_size = _envmap(found, folder, args)
    stills, size = _frames(found, folder, args, pano)
    _site(found, args, stills)
    if found.values[("site", "timezone")] is None and all(_has_offset(t) for t in _times(found, folder)):
        found.missing.pop(found.missing.index(next(m for m in found.missing if m.startswith("[site] timezone"))))
        found.values.pop(("site", "timezone"))     # every time carries its offset: no zone needed
    _camera(found, folder, args, stills, size)
    _masks(found, folder, size, pano_size)
    order = {s: i for i, s in enumerate(SECTIONS)}
    found.values = dict(sorted(found.values.items(), key=lambda kv: order[kv[0][0]]))
    for notes in (found.missing, found.rough):
        notes.sort(key=lambda m: order.get(m[1:].split("]")[0], len(order)))
    _objects(found, [_rel(folder, o) for o in objects])
    write_text(target, render(found, [_rel(folder, o) for o in objects]))
    found.written.append(target)
    return found


__all__ = ["init_bundle", "render", "exif_time", "exif_gps", "exif_fov", "Found"]
