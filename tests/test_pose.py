"""Camera pose refinement (sunlit.pose): the surveyed pose corrected against the first frame.

Truth: the degraded courtyard (tools/degrade_fixture.py) keeps the pose its Mitsuba frames were rendered
from (``camera_pose_true``) and each frame's shake; the surveyed pose in its scene.toml is turned away.
"""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sunlit.conventions import camera_rays, look_at_rotation, project
from sunlit.geometry import RayCaster, cast_view
from sunlit.io.images import read_ldr_codes
from sunlit.pose import PoseCorrection, model_image, refine_pose
from sunlit.scene import load_scene
from sunlit.solar import sun_direction

REPO = Path(__file__).resolve().parents[1]


def _degraded(tmp_path_factory, courtyard, preset):
    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    out = tmp_path_factory.mktemp(preset) / "bundle"
    degrade_fixture.degrade(courtyard, out, degrade_fixture.PRESETS[preset], seed=0)
    return out


def _pixel_errors(bundle, camera):
    """How far ``camera`` projects the scene from where frame 0 shows it (true pose plus its shake), px."""
    scene = load_scene(bundle)
    truth = json.loads((bundle / "truth.json").read_text())
    pose = truth["camera_pose_true"]
    true = replace(camera, rotation=look_at_rotation(pose["position"], pose["look_at"], pose["up"]))
    shake = np.array(truth["frames"][0]["degrade"]["shift_px"])
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    pos, _, depth = cast_view(caster, true.position, camera_rays(true))
    points = pos[np.isfinite(depth)][::37]
    ut, vt, _ = project(true, points)
    u, v, _ = project(camera, points)
    return np.hypot(u - ut - shake[0], v - vt - shake[1])


@pytest.mark.parametrize("preset", ["mild", "harsh"])
def test_the_surveyed_pose_is_corrected_to_a_fraction_of_a_pixel(tmp_path_factory, courtyard, preset):
    bundle = _degraded(tmp_path_factory, courtyard, preset)
    scene = load_scene(bundle)
    cam = scene.camera.camera
    first = scene.frames.frames[0]
    sun = sun_direction([first.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    corr = refine_pose(read_ldr_codes(first.file), RayCaster(scene.mesh.vertices, scene.mesh.faces), cam, sun)
    assert isinstance(corr, PoseCorrection)
    before, after = _pixel_errors(bundle, cam), _pixel_errors(bundle, corr.camera)
    print(f"{preset}: surveyed pose off by {np.median(before):.2f} px (max {before.max():.2f}), corrected by "
          f"{corr.angle_deg:.3f} deg to {np.median(after):.2f} px (max {after.max():.2f})")
    assert np.median(after) < 0.25 and after.max() < 0.5
    assert np.median(after) < 0.5 * np.median(before)
    np.testing.assert_allclose(corr.camera.position, cam.position)
    assert np.allclose(corr.camera.rotation.T @ corr.camera.rotation, np.eye(3), atol=1e-9)
    record = corr.record(10.0)
    assert record["angle_deg"] == corr.angle_deg and len(record["look_at"]) == 3


def test_a_frame_with_nothing_in_common_is_no_alignment(courtyard, rng):
    scene = load_scene(courtyard)
    cam = scene.camera.camera
    noise = rng.random((cam.height, cam.width, 3)).astype(np.float32)
    sun = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    assert refine_pose(noise, RayCaster(scene.mesh.vertices, scene.mesh.faces), cam, sun) is None


def test_model_image_is_bright_sky_over_shaded_faces(courtyard):
    scene = load_scene(courtyard)
    cam = scene.camera.camera
    sun = sun_direction([scene.frames.frames[0].time], scene.site.latitude, scene.site.longitude)[0]
    img = model_image(RayCaster(scene.mesh.vertices, scene.mesh.faces), cam, sun)
    assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.float32
    assert img.max() == pytest.approx(1.0) and 0 < img.min() < 0.2
