"""sunlit calibrate (SPEC §13): the camera from 2D-3D pairs. Reference: the courtyard's own camera
(the pose its Mitsuba frames were rendered from); the pairs are model corners it sees, projected
with it (SPEC §3's pixel convention), with noise and gross outliers added."""

import json

import numpy as np
import pytest

from sunlit.calibrate import Pairs, calibrate, read_pairs
from sunlit.cli import main
from sunlit.conventions import make_camera, project
from sunlit.geometry import RayCaster
from sunlit.scene import load_scene
from sunlit.validate import InputError

OUTLIER_ROWS = [3, 11]


def _corners(scene, n=30, seed=1):
    """Model vertices the camera sees (in the image, not hidden), n of them."""
    cam = scene.camera.camera
    v = np.unique(scene.mesh.vertices, axis=0)
    u, w, depth = project(cam, v)
    v = v[(depth > 0) & (u > 2) & (u < cam.width - 2) & (w > 2) & (w < cam.height - 2)]
    d = v - cam.position
    dist = np.linalg.norm(d, axis=1)
    hits = RayCaster(scene.mesh.vertices, scene.mesh.faces).cast(np.repeat(cam.position[None], len(v), 0),
                                                                 d / dist[:, None])
    v = v[np.abs(hits.distance - dist) < 0.02 * dist + 0.02]
    return v[np.random.default_rng(seed).choice(len(v), size=n, replace=False)]


def _pairs(scene, noise_px=0.3, outliers=True):
    xyz = _corners(scene)
    u, v, _ = project(scene.camera.camera, xyz)
    uv = np.stack([u, v], axis=1) + np.random.default_rng(2).normal(0.0, noise_px, (len(xyz), 2))
    if outliers:
        uv[OUTLIER_ROWS] += [[35.0, -20.0], [-25.0, 30.0]]     # two gross mismatches
    return Pairs(uv, xyz, np.arange(len(xyz)))


def _write_csv(path, pairs):
    rows = ["u,v,x,y,z"] + [",".join(f"{x:.6f}" for x in (*uv, *p)) for uv, p in zip(pairs.uv, pairs.xyz)]
    path.write_text("\n".join(rows) + "\n")
    return path


def _errors(got, true):
    """Position (m), view direction (deg), roll about the optical axis (deg), fov (deg)."""
    g, t = got.camera.rotation, true.rotation
    view = np.degrees(np.arccos(np.clip(g[:, 2] @ t[:, 2], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(g[:, 0] @ t[:, 1], g[:, 0] @ t[:, 0]))
    fov_true = np.degrees(2 * np.arctan(true.width / 2 / true.fx))
    return np.linalg.norm(got.camera.position - true.position), view, abs(roll), abs(got.fov_deg - fov_true)


@pytest.mark.parametrize("fit_fov", [False, True])
def test_the_courtyard_camera_from_noisy_corners_with_outliers(courtyard, fit_fov):
    """The issue's case: 0.3 px noise, 2 gross outliers, a start 1 m and 5 degrees off (the fov 4 off)."""
    scene = load_scene(courtyard)
    true = scene.camera.camera
    start = make_camera(true.width, true.height, true.position + [0.6, -0.6, 0.55], [-0.5, 3.0, 0.8],
                        [0.05, 0.0, 1.0], fov_deg=58.0 if fit_fov else 62.0)
    got = calibrate(start, _pairs(scene), fit_fov=fit_fov)
    position, view, roll, fov = _errors(got, true)
    print(f"fit_fov={fit_fov}: position {position * 100:.2f} cm, view {view:.3f} deg, roll {roll:.3f} deg, "
          f"fov {fov:.3f} deg, RMS {got.rms_px:.2f} px, outliers {got.outliers}")
    assert position <= 0.05 and view <= 0.1 and roll <= 0.15 and fov <= 0.2
    assert got.rms_px <= 1.0 and got.outliers == OUTLIER_ROWS
    assert len(got.inliers) == 28
    assert 0 < got.position_sd_m < 0.05 and (got.fov_sd_deg > 0) == fit_fov   # what the pairs can tell


def test_coplanar_points_face_on_cannot_fix_the_field_of_view():
    """Points on a plane square to the view: moving closer with a wider lens projects them identically."""
    cam = make_camera(320, 240, [0, 0, 1.5], [0, 10, 1.5], [0, 0, 1], fov_deg=60)
    rng = np.random.default_rng(0)
    xyz = np.stack([rng.uniform(-4, 4, 20), np.full(20, 10.0), rng.uniform(-1, 4, 20)], 1)
    u, v, _ = project(cam, xyz)
    pairs = Pairs(np.stack([u, v], 1) + rng.normal(0, 0.2, (20, 2)), xyz, np.arange(20))
    np.testing.assert_allclose(calibrate(cam, pairs).camera.position, cam.position, atol=0.2)   # the pose alone: fine
    with pytest.raises(InputError, match="degenerate"):
        calibrate(cam, pairs, fit_fov=True)


def test_pixel_centres_are_at_half_pixels(courtyard):
    """Noise-free pairs projected by SPEC §3's convention come back to the pixel: OpenCV's integer
    centres would leave half a pixel everywhere."""
    scene = load_scene(courtyard)
    got = calibrate(scene.camera.camera, _pairs(scene, noise_px=0.0, outliers=False))
    assert got.rms_px < 1e-3 and not got.outliers
    np.testing.assert_allclose(got.camera.position, scene.camera.camera.position, atol=1e-4)


def test_cli_json_and_write_keep_the_comments(bundle_copy, capsys):
    scene = load_scene(bundle_copy)
    csv = _write_csv(bundle_copy / "pairs.csv", _pairs(scene))
    toml = bundle_copy / "scene.toml"
    moved = toml.read_text().replace("position = [10.0, 17.0, 4.5]", "position = [10.6, 16.4, 5.05]")
    toml.write_text(moved.replace("[camera]\n", "[camera]   # surveyed with a phone: about a metre off\n"))
    assert main(["calibrate", str(bundle_copy), "--points", str(csv), "--json", "--write"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert {"position", "look_at", "up", "fov_deg", "rms_px", "inliers", "outliers"} <= set(record)
    assert record["outliers"] == OUTLIER_ROWS and record["rms_px"] < 1.0
    text = toml.read_text()
    assert "# surveyed with a phone" in text and "# Rendered by tools/render_fixture.py" in text
    again = load_scene(bundle_copy).camera.camera
    np.testing.assert_allclose(again.position, [10.0, 17.0, 4.5], atol=0.05)
    np.testing.assert_allclose(again.rotation, scene.camera.camera.rotation, atol=2e-3)


BAD = {
    "fewer than 6 pairs": (lambda p: Pairs(p.uv[:5], p.xyz[:5], p.rows[:5]), "at least 6"),
    "collinear world points": (lambda p: Pairs(p.uv, np.outer(np.linspace(0, 1, len(p.uv)), [1.0, 2.0, 0.5]),
                                               p.rows), "one line"),
    "pixel outside the image": (lambda p: Pairs(p.uv * [2.0, 1.0], p.xyz, p.rows), "outside the 320x240 image"),
    "pixels bunched in one spot": (lambda p: Pairs(p.uv * 0.01 + 100.0, p.xyz, p.rows), "one spot"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_pairs_are_exit_2_naming_the_file(case, bundle_copy, capsys):
    scene = load_scene(bundle_copy)
    breaker, words = BAD[case]
    csv = _write_csv(bundle_copy / "pairs.csv", breaker(_pairs(scene)))
    with pytest.raises(InputError, match=words):
        read_pairs(csv, scene.camera.camera)
    assert main(["calibrate", str(bundle_copy), "--points", str(csv)]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "pairs.csv" in err[0] and "points" in err[0] and words in err[0]


def test_a_csv_without_the_columns_or_numbers(tmp_path, courtyard):
    cam = load_scene(courtyard).camera.camera
    (tmp_path / "a.csv").write_text("u,v,x,y\n1,2,3,4\n")
    with pytest.raises(InputError, match="missing column"):
        read_pairs(tmp_path / "a.csv", cam)
    (tmp_path / "b.csv").write_text("u,v,x,y,z\n1,2,3,4,five\n")
    with pytest.raises(InputError, match="row 0: z = 'five'"):
        read_pairs(tmp_path / "b.csv", cam)
    with pytest.raises(InputError, match="file not found"):
        read_pairs(tmp_path / "c.csv", cam)


def test_pairs_no_pose_explains_are_an_error(courtyard):
    scene = load_scene(courtyard)
    p = _pairs(scene, outliers=False)
    scrambled = Pairs(p.uv[np.random.default_rng(0).permutation(len(p.uv))], p.xyz, p.rows)
    with pytest.raises(InputError, match="no camera pose explains"):
        calibrate(scene.camera.camera, scrambled)
