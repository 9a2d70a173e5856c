"""What the viewer's panels show, as pictures and text: functions of the scene, the runner and the frame on show.

The frame on show (``current``) is the dict :class:`~sunlit.viewer.app.Viewer`
keeps: ``index``, ``frame``, ``sun``, ``codes``, ``rec`` (the
:class:`~sunlit.estimate.FrameEstimate`), ``composite``, ``seconds`` and
``row`` (its ``estimates.csv`` row).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED, FrameEstimate
from ..pipeline import Runner
from ..report import draw_samples
from ..scene import Scene

PANORAMA_WIDTH = 512      # the re-lit panorama as shown
FRAME_WIDTH = 640         # frames narrower than this are enlarged (nearest) so the sample points stay small


def to_uint8(codes: NDArray) -> NDArray[np.uint8]:
    """Code values in [0, 1] as 8-bit."""
    return (np.clip(codes, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def frame_picture(scene: Scene, current: dict[str, Any], show_samples: bool) -> NDArray[np.uint8]:
    """The composite (else the frame, else black), with the frame's sample points when asked."""
    shown = current["composite"] if current["composite"] is not None else current["codes"]
    if shown is None:
        cam = scene.camera.camera
        shown = np.zeros((cam.height, cam.width, 3), np.float32)
    img = to_uint8(shown)
    samples = current["rec"].samples
    if show_samples and samples is not None:
        img = draw_samples(img, samples, scale=max(1, FRAME_WIDTH // img.shape[1]))
    return img


def envmap_picture(scene: Scene, runner: Runner, current: dict[str, Any]) -> NDArray[np.uint8] | None:
    """The environment map re-lit for the frame's light, in the camera's units and tone curve (None: no light)."""
    rec = current["rec"]
    if not np.all(np.isfinite(rec.ambient)):
        return None
    pano = runner.relit_panorama(current["sun"], rec.ambient, rec.direct)
    codes = scene.camera.tone_curve.encode(np.clip(pano, 0.0, None))
    h = PANORAMA_WIDTH // 2
    return to_uint8(cv2.resize(codes, (PANORAMA_WIDTH, h), interpolation=cv2.INTER_AREA))


def _known(x: float | None) -> bool:
    return x is not None and bool(np.isfinite(x))


def _sample_lines(rec: FrameEstimate) -> list[str]:
    lines = []
    if rec.samples is not None:
        count = np.bincount(rec.samples.kind, minlength=3)
        lines.append(f"samples: {count[SAMPLE_DIRECT]} direct (blue), {count[SAMPLE_AMBIENT]} ambient (green), "
                     f"{count[SAMPLE_REJECTED]} rejected (purple)")
    lines.append(f"rejected: saturation {rec.rejected_saturation}, difference {rec.rejected_difference}, "
                 f"region {rec.rejected_region}; penumbra pixels {rec.penumbra_pixels or 0}")
    if _known(rec.recon_mean_levels):
        lines.append(f"reconstruction: mean {rec.recon_mean_levels:+.2f}, std {rec.recon_std_levels:.2f} "
                     "(8-bit levels)")
    if _known(rec.shift_x_px):
        roll = f", turned {rec.roll_deg:+.3f} deg" if _known(rec.roll_deg) else ""
        lines.append(f"stabilised: the frame is moved ({rec.shift_x_px:+.2f}, {rec.shift_y_px:+.2f}) px{roll} "
                     "from the first")
    return lines


def status_text(runner: Runner, current: dict[str, Any], *, frames: int, overridden: bool, processed: int) -> str:
    """The Status panel: the frame, its sun, its estimate and how it was had (markdown)."""
    rec, row = current["rec"], current["row"]
    lines = [f"**frame {current['index']}** of {frames} · {current['frame'].time.isoformat()}"
             + (" (overridden)" if overridden else ""),
             f"sun azimuth {row['sun_azimuth_deg']:.1f}°, elevation {row['sun_elevation_deg']:.1f}°",
             f"status **{rec.status}** (updated: {rec.updated})"]
    if rec.advice:
        lines.append(f"advice: {rec.advice}")
    fmt = ", ".join
    lines.append(f"Pa = ({fmt(f'{x:.4g}' for x in rec.ambient)})")
    lines.append(f"Pd = ({fmt(f'{x:.4g}' for x in rec.direct)})")
    lines += _sample_lines(rec)
    pose = runner.prep.info.get("pose_correction")
    if pose and pose.get("applied"):
        lines.append(f"camera pose refined by {pose['angle_deg']:.2f}° against the first frame")
    lines.append(f"estimate + composite: {current['seconds'] * 1000:.0f} ms · frames processed: {processed}")
    for w in runner.warnings:
        lines.append(f"warning: {w}")
    return "  \n".join(lines)


def placement_text(scene: Scene, overrides: dict[int, dict] | None) -> str:
    """The Object panel: where each object is (its gizmo's placement, else the scene file's)."""
    placed = []
    overrides = overrides or {}
    for i, obj in enumerate(scene.objects):
        o = overrides.get(i, {})
        pos = o.get("position", obj.position)
        rot = o.get("rotation_deg", obj.rotation_deg)
        placed.append(f"**{obj.mesh_path.name}**: position ({', '.join(f'{x:.2f}' for x in pos)}) m, "
                      f"rotation ({', '.join(f'{x:.1f}' for x in rot)})°, scale {obj.scale:g}")
    if not placed:
        return "the scene has no [[objects]]"
    return "  \n".join(placed + ["drag the gizmo in the 3D view to move an object"])


def files_text(scene: Scene, runner: Runner) -> str:
    """The Scene files panel: what was read and what prepare made of it (markdown)."""
    s = scene
    cam = s.camera.camera
    prep = runner.prep
    fr = s.frames
    lines = [f"**scene**: `{s.file}`",
             f"**geometry**: `{s.mesh_path.name}`: {len(s.mesh.vertices)} vertices, {len(s.mesh.faces)} faces",
             f"**environment map**: `{s.envmap.path.name}`: {s.envmap.radiance.shape[1]}x"
             f"{s.envmap.radiance.shape[0]}, captured {s.envmap.captured_at.isoformat()}",
             f"**camera**: {cam.width}x{cam.height}, fx {cam.fx:.1f} px"]
    if fr.video is not None:
        fps = fr.fps or 0.0
        length = f", {len(fr.frames) / fps:.1f} s at {fps:g} fps" if fps else ""
        lines.append(f"**video**: `{fr.video.name}`: {cam.width}x{cam.height}, {len(fr.frames)} frames{length}")
    else:
        lines.append(f"**frames**: {len(fr.frames)} stills, {cam.width}x{cam.height}, "
                     f"{fr.frames[0].time.isoformat()} .. {fr.frames[-1].time.isoformat()}")
    for obj in s.objects:
        lines.append(f"**object**: `{obj.mesh_path.name}`: {len(obj.mesh.vertices)} vertices, "
                     f"{len(obj.mesh.faces)} faces")
    lines.append(f"**maps**: camera {prep.camera.depth.shape[1]}x{prep.camera.depth.shape[0]}, "
                 f"environment {prep.envmap.depth.shape[1]}x{prep.envmap.depth.shape[0]}; "
                 f"{len(prep.nodes)} surface nodes")
    if runner.probes is not None:
        lines.append(f"**probes**: {len(runner.probes.grid)} ({int(runner.probes.transfer.valid.sum())} valid)")
    return "  \n".join(lines)
