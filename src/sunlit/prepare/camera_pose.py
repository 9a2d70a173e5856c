"""``[camera] refine_pose``: the surveyed camera turned to match the first frame (the step before the maps)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..conventions import Camera
from ..geometry import RayCaster
from ..io.frames import FrameSource
from ..pose import refine_pose
from ..scene import Scene
from ..solar import sun_direction
from ..validate import InputError
from .prepared import Prepared

MAX_POSE_CORRECTION_DEG = 3.0   # refine_pose corrects a survey; a larger turn is a wrong pose, not a refinement


def refine_camera(scene: Scene, caster: RayCaster) -> tuple[Camera, dict[str, Any]]:
    """The camera aligned to the first frame, and the record of it (``prepare.json``'s ``pose_correction``).

    The surveyed camera is kept, with a ``warning`` in the record, when the frame shares too little
    structure with the model or aligns more than :data:`MAX_POSE_CORRECTION_DEG` away.

    Raises
    ------
    InputError
        The first frame cannot be read (``camera.refine_pose``).
    """
    cam = scene.camera.camera
    first = scene.frames.frames[0]
    frame, error = FrameSource(scene.frames, scene.camera.tone_curve, (cam.width, cam.height)).first()
    if frame is None:     # the key that asked for it is named
        raise InputError(first.file or scene.frames.video, "camera.refine_pose",
                         f"the first frame cannot be read: {error}")
    sun = sun_direction([first.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    corr = refine_pose(frame, caster, cam, sun)
    if corr is None:
        return cam, {"applied": False, "warning": "[camera] refine_pose: the first frame shares too little "
                     "structure with the model to align them; the surveyed pose is kept (check the pose, or "
                     "the first frame's time)"}
    record = corr.record(float(np.linalg.norm(np.asarray(scene.raw["camera"]["look_at"], float) - cam.position)))
    if corr.angle_deg > MAX_POSE_CORRECTION_DEG:
        record.update(applied=False, warning=f"[camera] refine_pose: the first frame aligns with the model "
                      f"only {corr.angle_deg:.1f} deg away from the surveyed pose (more than "
                      f"{MAX_POSE_CORRECTION_DEG} deg): the surveyed pose is kept; check [camera] position, "
                      "look_at and up")
        return cam, record
    record["applied"] = True
    return replace(cam, rotation=corr.camera.rotation), record


def camera_of(scene: Scene, prep: Prepared) -> Camera:
    """The camera the prepared maps were made with: the scene's, turned by ``refine_pose``'s correction."""
    cam = scene.camera.camera
    if prep.camera_rotation is None or np.array_equal(prep.camera_rotation, cam.rotation):
        return cam
    return replace(cam, rotation=np.asarray(prep.camera_rotation, dtype=np.float64))
