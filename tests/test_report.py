"""Plots and figures: the estimates plot with its frame marker, sample points; what prepare found,
as lines; which figure checks what."""

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np


def test_estimates_plot_marks_the_current_frame_in_a_copy():
    from sunlit.report import EstimatesPlot

    rows = [{"frame": k, "status": "ok" if k != 3 else "no-lit-samples",
             **{f"ambient_{c}": 0.2 + 0.01 * k for c in "rgb"}, **{f"direct_{c}": 2.0 - 0.05 * k for c in "rgb"}}
            for k in range(10)]
    plot = EstimatesPlot(rows, width=400, height=360)
    plain = plot.image(None)
    assert plain.shape == (360, 400, 3) and plain.dtype == np.uint8
    columns = []
    for k in (0, 5, 9):
        img = plot.image(k)
        diff = np.any(img != plain, axis=(0, 2))
        cols = np.flatnonzero(diff)
        assert 0 < len(cols) <= 2                   # a thin line
        columns.append(cols.mean())
    assert columns[0] < columns[1] < columns[2]
    assert np.array_equal(plot.image(None), plain)  # the background is never drawn on
    assert abs((columns[1] - columns[0]) - (columns[2] - columns[1]) * 5 / 4) < 2


def test_draw_samples_colours_the_sample_pixels():
    from types import SimpleNamespace

    from sunlit.estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED
    from sunlit.report import SAMPLE_COLOURS, draw_samples

    img = np.zeros((20, 30, 3), np.uint8)
    samples = SimpleNamespace(pixels=np.array([0 * 30 + 0, 10 * 30 + 15, 19 * 30 + 29]),
                              kind=np.array([SAMPLE_DIRECT, SAMPLE_AMBIENT, SAMPLE_REJECTED], np.int8))
    out = draw_samples(img, samples, scale=2, radius=1)
    assert out.shape == (40, 60, 3) and not img.any()
    assert tuple(out[21, 31]) == SAMPLE_COLOURS[SAMPLE_AMBIENT]
    assert tuple(out[1, 1]) == SAMPLE_COLOURS[SAMPLE_DIRECT]
    assert tuple(out[39, 59]) == SAMPLE_COLOURS[SAMPLE_REJECTED]
    assert tuple(out[30, 10]) == (0, 0, 0)


HEADING = {"heading_deg": 37.21, "heading_uncertainty_deg": 0.3, "start_deg": 36.04, "contrast": 1.031,
           "source": "auto"}
POSE = {"angle_deg": 0.4213, "rotation_camera_deg": [0.1, 0.4, 0.02], "shift_px": [1.31, -0.42], "roll_deg": 0.0209,
        "correlation": 0.712, "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0], "applied": True}


def test_found_lines_say_the_heading_and_pose_prepare_found():
    from sunlit.report import found_lines

    assert found_lines({"heading": HEADING, "pose_correction": POSE, "warnings": []}) == [
        "heading: 37.2 deg +- 0.3 (found from the capture's shadows, contrast 1.03)",
        "camera pose: turned by 0.42 deg (shift 1.3, -0.4 px, roll 0.02 deg), correlation 0.71"]
    # a heading the scene gave, and no refine_pose: nothing found, nothing said
    assert found_lines({"heading": {"heading_deg": 12.0, "heading_uncertainty_deg": None, "source": "given"}}) == []
    assert found_lines({}) == []


def test_found_lines_read_the_records_defensively():
    """A record's keys may grow (the edge registration's residual, uncertainty, position move) or be
    fewer (an older cache, no sky for a start)."""
    from sunlit.report import found_lines

    edges = dict(POSE, shift_m=[0.05, -0.1, 0.0], residual_px=0.214, edge_points=412, uncertainty_deg=0.0123,
                 uncertainty_m=[0.021, 0.034, 0.011], uncertainty_px=0.11, frames=8, edge_lift=1.6)
    del edges["correlation"]
    assert found_lines({"pose_correction": edges}) == [
        "camera pose: turned by 0.42 deg, moved 0.11 m (shift 1.3, -0.4 px, roll 0.02 deg), residual 0.214 px, "
        "uncertainty 0.0123 deg / 0.021, 0.034, 0.011 m / 0.11 px, 412 edge points, 8 frames"]
    rotation_only = dict(edges, shift_m=[0.0, 0.0, 0.0], uncertainty_m=[0.0, 0.0, 0.0])
    assert found_lines({"pose_correction": rotation_only}) == [      # the position kept: no move, no spread
        "camera pose: turned by 0.42 deg (shift 1.3, -0.4 px, roll 0.02 deg), residual 0.214 px, "
        "uncertainty 0.0123 deg / 0.11 px, 412 edge points, 8 frames"]
    assert found_lines({"heading": {"heading_deg": -7.0, "start_deg": None, "source": "auto"},
                        "pose_correction": {"angle_deg": 0.5}}) == [
        "heading: -7.0 deg (found from the capture's shadows)", "camera pose: turned by 0.50 deg"]
    skyline = dict(HEADING, found_by="skyline", contrast=0.02)
    assert found_lines({"heading": skyline}) == [
        "heading: 37.2 deg +- 0.3 (found from the panorama's skyline, the shadows' contrast 0.02 too low)"]


def test_a_pose_left_uncorrected_says_so_and_its_warning_once():
    from sunlit.report import found_lines

    warning = "[camera] refine_pose: the frames align with the model only 4.2 deg away"
    kept = {"angle_deg": 4.2, "residual_px": 0.5, "applied": False, "warning": warning}
    assert found_lines({"pose_correction": kept}) == [
        f"camera pose: not corrected, the surveyed pose kept (the frames aligned 4.20 deg away, residual 0.5 px): "
        f"{warning}"]
    assert found_lines({"pose_correction": kept, "warnings": [warning]}) == [   # printed as a warning already
        "camera pose: not corrected, the surveyed pose kept (the frames aligned 4.20 deg away, residual 0.5 px); "
        "the warning says why"]
    not_found = {"applied": False, "frames": 8, "warning": warning}
    assert found_lines({"pose_correction": not_found, "warnings": [warning]}) == [
        "camera pose: not corrected, the surveyed pose kept; the warning says why"]


REPO = Path(__file__).resolve().parents[1]


def test_shadow_over_frame0_does_not_depend_on_the_panorama(courtyard, tmp_path):
    """The alignment check is the camera's shadow at frame 0's time: camera pose, times and site only.
    Drawn for a scene without its panorama, it is the same picture (so it cannot show the heading)."""
    from dataclasses import replace

    from sunlit.conventions import camera_rays
    from sunlit.geometry import RayCaster, cast_view
    from sunlit.io.images import read_ldr_codes
    from sunlit.report import _shadow_over_first_frame
    from sunlit.scene import load_scene

    scene = load_scene(courtyard)
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    cam = scene.camera.camera
    position, normal, depth = cast_view(caster, cam.position, camera_rays(cam))
    prep = SimpleNamespace(camera=SimpleNamespace(position=position, normal=normal, depth=depth))
    with_panorama = _shadow_over_first_frame(scene, prep, tmp_path / "a", caster)
    without = _shadow_over_first_frame(replace(scene, envmap=None), prep, tmp_path / "b", caster)
    assert np.array_equal(read_ldr_codes(with_panorama), read_ldr_codes(without))


def test_the_readme_checks_the_heading_in_a_figure_of_the_panorama():
    """'Your own site' sent a turned shadow in shadow_over_frame0.png to the heading (issue #18): the
    heading is checked in a panorama map, named as prepare's report writes it."""
    from sunlit.report import map_images

    step = next(p for p in (REPO / "README.md").read_text().split("\n\n") if "report/shadow_over_frame0.png" in p)
    assert step.index("envmap_sun_visibility.png") < step.index("heading_deg")
    view = SimpleNamespace(**{k: np.zeros((2, 4, 3)) for k in ("albedo", "normal", "position")},
                           **{k: np.zeros((2, 4)) for k in ("depth", "sky_visibility", "sun_visibility")})
    written = {f"{v}_{name}.png" for v in ("envmap", "camera") for name in [*map_images(view), "maps"]}
    written |= {"envmap_radiance.png", "shadow_over_frame0.png", "sun_measurement.png"}
    assert set(re.findall(r"[a-z0-9_]+\.png", step)) <= written
