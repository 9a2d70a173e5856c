"""``[camera] refine_pose``: the surveyed camera registered to the frames (the step before the maps)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..conventions import Camera
from ..geometry import RayCaster
from ..io.frames import FrameReader, FrameSource
from ..pose import PoseNotFound, refine_pose
from ..scene import Scene
from ..solar import sun_direction
from ..validate import InputError
from .prepared import Prepared

MAX_POSE_CORRECTION_DEG = 3.0   # refine_pose corrects a survey; a larger turn is a wrong pose, not a refinement
POSE_FRAMES = 8                 # frames spread over the sequence whose edges are registered together


def pose_frames(scene: Scene) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to :data:`POSE_FRAMES` frames spread evenly over the sequence, the first one first, with the sun
    at each one's time; unreadable ones are left out.

    Raises
    ------
    InputError
        The first frame cannot be read (``camera.refine_pose``): it is the view the maps are made in.
    """
    cam = scene.camera.camera
    frames = scene.frames.frames
    reader = FrameReader(FrameSource(scene.frames, scene.camera.tone_curve, (cam.width, cam.height)), keep=1)
    chosen = np.unique(np.linspace(0, len(frames) - 1, min(POSE_FRAMES, len(frames))).round().astype(int))
    times = [frames[i].time for i in chosen]
    suns = sun_direction(times, scene.site.latitude, scene.site.longitude, scene.site.elevation_m)
    out = []
    for k, (i, sun) in enumerate(zip(chosen, suns)):
        codes, error = reader.read(int(i))
        if codes is None and k == 0:
            raise InputError(frames[0].file or scene.frames.video, "camera.refine_pose",
                             f"the first frame cannot be read: {error}")
        if codes is not None and (k == 0 or sun[2] > 0.0):     # a night frame shows no shadow edges
            out.append((codes, sun))
    return out


def refine_camera(scene: Scene, caster: RayCaster) -> tuple[Camera, dict[str, Any]]:
    """The camera registered to the frames, and the record of it (``prepare.json``'s ``pose_correction``).

    The surveyed camera is kept, with a ``warning`` in the record that says why with numbers, when the
    frames do not constrain the pose or align more than :data:`MAX_POSE_CORRECTION_DEG` away.
    """
    cam = scene.camera.camera
    frames = pose_frames(scene)
    try:
        corr = refine_pose(frames, caster, cam, seed=scene.prepare.seed)
    except PoseNotFound as exc:
        return cam, {"applied": False, "frames": len(frames),
                     "warning": f"[camera] refine_pose: {exc}; the surveyed pose is kept (check the pose: "
                     "`sunlit calibrate`, and the frames' times)"}
    record = corr.record(float(np.linalg.norm(np.asarray(scene.raw["camera"]["look_at"], float) - cam.position)))
    if corr.angle_deg > MAX_POSE_CORRECTION_DEG:
        record.update(applied=False, warning=f"[camera] refine_pose: the frames align with the model "
                      f"only {corr.angle_deg:.1f} deg away from the surveyed pose (more than "
                      f"{MAX_POSE_CORRECTION_DEG} deg): the surveyed pose is kept; check [camera] position, "
                      "look_at and up")
        return cam, record
    record["applied"] = True
    return corr.camera, record


def camera_of(scene: Scene, prep: Prepared) -> Camera:
    """The camera the prepared maps were made with: the scene's, turned and moved by ``refine_pose``'s
    correction."""
    cam = scene.camera.camera
    pose = (prep.info or {}).get("pose_correction") or {}
    rotation = cam.rotation if prep.camera_rotation is None else np.asarray(prep.camera_rotation, dtype=np.float64)
    position = (np.asarray(pose["position"], dtype=np.float64) if pose.get("applied") and "position" in pose
                else cam.position)
    if np.array_equal(rotation, cam.rotation) and np.array_equal(position, cam.position):
        return cam
    return replace(cam, rotation=rotation, position=position)
