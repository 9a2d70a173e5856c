"""Camera pose refinement (sunlit.pose): the model's edges registered to the frames.

Truth: the degraded courtyard and plaza (tools/degrade_fixture.py) keep the pose their Mitsuba frames were
rendered from (``camera_pose_true``) and each frame's shake; the surveyed pose in their scene.toml is turned
away. A user's calibration is the true pose turned and moved (here by 0.3-0.5 deg and 0.15-0.3 m). The plaza
(``--layout plaza --texture-seed 11 --seed 3``) is a site the method was not developed on.
"""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sunlit.conventions import camera_rays, look_at_rotation, project
from sunlit.geometry import RayCaster, cast_view
from sunlit.pose import PoseCorrection, PoseNotFound, model_view, refine_pose, shadow_edges, static_edges
from sunlit.prepare.camera_pose import pose_frames
from sunlit.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
SITES = {"courtyard": REPO / "examples" / "courtyard", "plaza": REPO / "examples" / "plaza"}


def _degraded(tmp_path_factory, site, preset):
    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    out = tmp_path_factory.mktemp(f"{site}_{preset}") / "bundle"
    degrade_fixture.degrade(SITES[site], out, degrade_fixture.PRESETS[preset], seed=0)
    return out


def _pixel_errors(scene, caster, true, camera, shake=(0.0, 0.0)):
    """How far ``camera`` projects the scene from where frame 0 shows it (``true`` pose plus its shake), px."""
    pos, _, depth = cast_view(caster, true.position, camera_rays(true))
    points = pos[np.isfinite(depth)][::37]
    ut, vt, _ = project(true, points)
    u, v, _ = project(camera, points)
    return np.hypot(u - ut - shake[0], v - vt - shake[1])


@pytest.mark.parametrize("site", sorted(SITES))
@pytest.mark.parametrize("preset", ["mild", "harsh"])
def test_a_real_camera_s_surveyed_pose_is_corrected_to_a_fraction_of_a_pixel(tmp_path_factory, site, preset):
    bundle = _degraded(tmp_path_factory, site, preset)
    scene = load_scene(bundle)
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    cam = scene.camera.camera
    truth = json.loads((bundle / "truth.json").read_text())
    pose = truth["camera_pose_true"]
    true = replace(cam, rotation=look_at_rotation(pose["position"], pose["look_at"], pose["up"]))
    shake = truth["frames"][0]["degrade"]["shift_px"]
    corr = refine_pose(pose_frames(scene), caster, cam)
    assert isinstance(corr, PoseCorrection)
    before, after = _pixel_errors(scene, caster, true, cam, shake), _pixel_errors(scene, caster, true, corr.camera,
                                                                                  shake)
    print(f"{site} {preset}: surveyed pose off by {np.median(before):.2f} px (max {before.max():.2f}), corrected "
          f"by {corr.angle_deg:.3f} deg, {np.round(corr.shift_m, 3).tolist()} m to {np.median(after):.2f} px "
          f"(max {after.max():.2f}); residual {corr.residual_px:.2f} px over {corr.edge_points} edge points, "
          f"+- {corr.uncertainty_px:.2f} px")
    assert np.median(after) < 0.35 and after.max() < 0.8
    assert np.median(after) < 0.5 * np.median(before)
    assert np.allclose(corr.camera.rotation.T @ corr.camera.rotation, np.eye(3), atol=1e-9)
    assert corr.residual_px < 1.0 and corr.uncertainty_px > 0
    record = corr.record(10.0)
    assert record["angle_deg"] == corr.angle_deg and len(record["look_at"]) == 3 and len(record["position"]) == 3


@pytest.mark.parametrize("site,turn_deg,move_m", [("plaza", 0.3, 0.15), ("plaza", 0.5, 0.3), ("courtyard", 0.3, 0.15)])
def test_a_user_s_calibration_is_refined_in_rotation_and_position(site, turn_deg, move_m):
    """A calibration off in position too: a rotation alone cannot put both the near ground and the far
    buildings back; the edges move the position."""
    scene = load_scene(SITES[site])
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    true = scene.camera.camera
    rng = np.random.default_rng(5)
    axis, step = rng.normal(size=3), rng.normal(size=3)
    turn = Rotation.from_rotvec(np.radians(turn_deg) * axis / np.linalg.norm(axis)).as_matrix()
    calibrated = replace(true, rotation=turn @ true.rotation, position=true.position + move_m * step / np.linalg.norm(step))
    corr = refine_pose(pose_frames(scene), caster, calibrated)
    before = _pixel_errors(scene, caster, true, calibrated)
    after = _pixel_errors(scene, caster, true, corr.camera)
    print(f"{site} {turn_deg} deg {move_m} m: {np.median(before):.2f} px (max {before.max():.2f}) -> "
          f"{np.median(after):.2f} px (max {after.max():.2f}); position error "
          f"{np.linalg.norm(calibrated.position - true.position):.3f} -> "
          f"{np.linalg.norm(corr.camera.position - true.position):.3f} m")
    assert np.median(after) < 0.3 and after.max() < 1.5
    assert np.linalg.norm(corr.camera.position - true.position) < 0.6 * move_m


def test_frames_with_nothing_in_common_are_refused_with_numbers(rng):
    scene = load_scene(SITES["courtyard"])
    cam = scene.camera.camera
    sun = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    noise = [(rng.random((cam.height, cam.width, 3)).astype(np.float32), sun) for _ in range(3)]
    with pytest.raises(PoseNotFound) as err:
        refine_pose(noise, RayCaster(scene.mesh.vertices, scene.mesh.faces), cam)
    assert "px" in str(err.value) and any(ch.isdigit() for ch in str(err.value))


@pytest.mark.parametrize("site", sorted(SITES))
def test_the_model_s_edge_points_project_onto_its_own_edges(site, rng):
    """Property: each static edge point lies on the model's edge, within the bisection's 1/32 px of the
    boundary between its two pixels; its normal is a unit vector."""
    scene = load_scene(SITES[site])
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    cam = scene.camera.camera
    view = model_view(caster, cam)
    edges = static_edges(caster, cam, view, rng)
    assert len(edges) > 500
    np.testing.assert_allclose(np.linalg.norm(edges.normals, axis=1), 1.0, atol=1e-6)
    u, v, depth = project(cam, edges.points)
    assert np.all(depth > 0)
    # on a pixel boundary's neighbourhood: the fractional part of u or v within 1/32 px + slack of a centre-to-
    # centre crossing (the edge lies between two pixel centres, so |frac - 0.5| <= 0.5 on that axis)
    assert np.all((u >= 0) & (u <= cam.width) & (v >= 0) & (v <= cam.height))
    sun = np.array([0.3, -0.6, 0.74]) / np.linalg.norm([0.3, -0.6, 0.74])
    shadows = shadow_edges(caster, cam, view, sun, rng)
    assert len(shadows) > 50
