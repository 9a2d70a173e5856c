"""sunlit calibrate (SPEC §13): the camera from 2D-3D pairs. Reference: the fixtures' own cameras
(the poses their Mitsuba frames were rendered from, examples/courtyard and examples/plaza); the
pairs are model points they see, projected with them (SPEC §3's pixel convention), with noise and
gross outliers added; the frames' corners are the Mitsuba renders' own."""

import csv as csvlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from sunlit.calibrate import (SUGGEST_GRID_PX, Pairs, calibrate, model_corners, reprojection_sd, read_pairs,
                              snap_pixels, suggest_corners)
from sunlit.cli import main
from sunlit.conventions import make_camera, pixel_rays, project
from sunlit.geometry import RayCaster
from sunlit.io.images import read_ldr_codes
from sunlit.io.meshes import Mesh
from sunlit.scene import load_scene
from sunlit.validate import InputError

REPO = Path(__file__).resolve().parents[1]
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


# ---------------------------------------------------------------- residuals, uncertainty, coverage


def _surface_pairs(scene, pixels, noise_px=0.3, seed=3):
    """Pairs at model points: the first hits of the true camera's rays through ``pixels`` (misses dropped),
    the pixels with noise."""
    cam = scene.camera.camera
    rays = pixel_rays(cam, pixels[:, 0], pixels[:, 1])
    hits = RayCaster(scene.mesh.vertices, scene.mesh.faces).cast(np.repeat(cam.position[None], len(rays), 0), rays)
    xyz = cam.position + rays[hits.hit] * hits.distance[hits.hit, None]
    uv = pixels[hits.hit] + np.random.default_rng(seed).normal(0.0, noise_px, (len(xyz), 2))
    return Pairs(uv, xyz, np.arange(len(xyz)))


SPREAD_PX = np.array([[20, 120], [110, 90], [200, 110], [300, 100], [40, 220], [130, 170], [230, 200], [300, 225]],
                     float)      # over the frame (the courtyard's sky is above row ~70)
BUNCHED_PX = np.array([[15, 75], [60, 70], [110, 80], [20, 130], [70, 120], [120, 150], [30, 185], [90, 195]],
                      float)     # the frame's left, away from the statue (at about (195, 180))


def _calibrate_json(bundle, pairs, capsys, *flags):
    csv = _write_csv(bundle / "pairs.csv", pairs)
    assert main(["calibrate", str(bundle), "--points", str(csv), "--json", *flags]) == 0
    out = capsys.readouterr()
    return json.loads(out.out), [line for line in out.err.splitlines() if line.startswith("warning:")]


def test_every_pair_s_residual_is_reported(bundle_copy, capsys):
    """The table and the JSON name each CSV data row with its residual; the two gross outliers' residuals are
    their displacement (35, 20 px and 25, 30 px: 40 and 39 px), the inliers' about the 0.3 px of noise."""
    pairs = _pairs(load_scene(bundle_copy))
    record, _ = _calibrate_json(bundle_copy, pairs, capsys)
    rows = {p["row"]: p for p in record["pairs"]}
    assert sorted(rows) == list(range(30))
    assert [k for k, p in rows.items() if not p["inlier"]] == OUTLIER_ROWS
    np.testing.assert_allclose([rows[k]["residual_px"] for k in OUTLIER_ROWS], [40.3, 39.1], atol=1.0)
    inl = [p["residual_px"] for p in rows.values() if p["inlier"]]
    assert 0.1 < np.sqrt(np.mean(np.square(inl))) < 0.6
    assert all(p["snapped_px"] is None for p in rows.values())                       # as picked (no --snap)
    snapped, _ = _calibrate_json(bundle_copy, pairs, capsys, "--snap")
    assert any(p["snapped_px"] is not None for p in snapped["pairs"])                  # some land on a corner
    assert main(["calibrate", str(bundle_copy), "--points", str(bundle_copy / "pairs.csv")]) == 0
    table = [line.split() for line in capsys.readouterr().out.splitlines() if line.strip().split(" ")[0].isdigit()]
    assert [int(t[0]) for t in table] == list(range(30))
    assert [t[0] for t in table if t[-1] == "outlier"] == ["3", "11"]
    np.testing.assert_allclose([float(t[1]) for t in table], pairs.uv[:, 0], atol=0.006)


def test_an_object_far_from_the_pairs_is_known_less_well(bundle_copy, capsys):
    """Eight pairs on the frame's left: the statue, on its right, is extrapolated to (measured: 0.71 px
    against 0.23 px from eight spread over the frame); points among the pairs are known better than it."""
    scene = load_scene(bundle_copy)
    spread, _ = _calibrate_json(bundle_copy, _surface_pairs(scene, SPREAD_PX), capsys)
    bunched_pairs = _surface_pairs(scene, BUNCHED_PX)
    bunched, _ = _calibrate_json(bundle_copy, bunched_pairs, capsys)
    print(f"the statue's sd: {spread['objects_sd_px'][0]:.2f} px from spread pairs, "
          f"{bunched['objects_sd_px'][0]:.2f} px from bunched ones")
    assert bunched["objects_sd_px"][0] > 2.5 * spread["objects_sd_px"][0]
    assert bunched["objects_sd_px"][0] > 0.5 > spread["objects_sd_px"][0]
    assert set(bunched["corners_sd_px"]) == {"top-left", "top-right", "bottom-left", "bottom-right", "centre"}
    assert bunched["corners_sd_px"]["bottom-right"] > 2 * bunched["corners_sd_px"]["top-left"]

    calib = calibrate(scene.camera.camera, bunched_pairs)
    among = reprojection_sd(calib, bunched_pairs.xyz)
    far = reprojection_sd(calib, [scene.objects[0].position, [8.0, 14.0, 0.0]])   # the statue; the ground before
    assert among.shape == (8,) and among.dtype == np.float64
    assert far.min() > among.max()
    behind = scene.camera.camera.position - 5.0 * scene.camera.camera.rotation[:, 2]
    assert np.isnan(reprojection_sd(calib, [behind])[0])


def test_the_coverage_warnings_fire_on_bunched_pairs_only(bundle_copy, capsys):
    """Spread pairs (their hull 44 % of the frame, 7.6..47 m deep) warn only of a second statue placed
    89 m deep; bunched ones (14 %) of their hull too. Warnings are no error."""
    toml = bundle_copy / "scene.toml"
    toml.write_text(toml.read_text().replace("[truth]", "[[objects]]\nmesh = \"statue.ply\"\n"
                                             "position = [-50.0, -50.0, 0.0]\n\n[truth]"))
    scene = load_scene(bundle_copy)
    _, spread = _calibrate_json(bundle_copy, _surface_pairs(scene, SPREAD_PX), capsys)
    assert len(spread) == 1
    assert "the statue's base (objects[1], statue.ply) is 88" in spread[0] and "add pairs near it" in spread[0]
    _, bunched = _calibrate_json(bundle_copy, _surface_pairs(scene, BUNCHED_PX), capsys)
    hull = [w for w in bunched if "convex hull covers" in w]
    assert len(hull) == 1 and "add pairs over the frame" in hull[0]
    assert main(["calibrate", str(bundle_copy), "--points", str(bundle_copy / "pairs.csv")]) == 0
    assert "the statue's base (objects[0], statue.ply) is known to +- " in capsys.readouterr().out


# ---------------------------------------------------------------- --suggest, snapping


def _rough_copy(tmp_path, site):
    """A copy of a fixture whose camera stands 0.3 m off its frames' true one (its look_at kept): a rough pose."""
    dst = tmp_path / site
    shutil.copytree(f"{REPO}/examples/{site}", dst, ignore=shutil.ignore_patterns(".sunlit", "truth*"))
    toml = dst / "scene.toml"
    true = load_scene(f"{REPO}/examples/{site}").camera.camera
    text = toml.read_text().replace("\n[truth]\nfile = \"truth.json\"\n", "\n")
    moved = [round(x + 0.3 / np.sqrt(3), 4) for x in true.position]
    toml.write_text(text.replace(f"position = [{', '.join(str(float(x)) for x in true.position)}]",
                                 f"position = [{', '.join(str(x) for x in moved)}]", 1))
    assert np.allclose(load_scene(dst).camera.camera.position, moved)
    return dst, true


@pytest.mark.parametrize("site", ["courtyard", "plaza"])
def test_suggest_writes_corners_of_the_frame_that_calibrate(site, tmp_path, capsys):
    """From a rough pose: the suggested model corners, projected with the true pose, are corners of frame 0 (a
    strong Shi-Tomasi response there, where random pixels mostly have none, and cornerSubPix moves them
    little); filled in with their true pixels and 0.5 px of noise, the file calibrates (within 7 cm, where
    the rough pose was 30 cm off)."""
    bundle, true = _rough_copy(tmp_path, site)
    assert main(["calibrate", str(bundle), "--suggest"]) == 0
    assert "then: sunlit calibrate" in capsys.readouterr().out
    out = bundle / ".sunlit" / "calibrate"
    png = cv2.imread(str(out / "suggest.png"))
    assert png.shape[1] >= 1280 and png.shape[0] > png.shape[1] * 240 / 320      # enlarged, in a border
    with open(out / "suggest.csv", newline="") as f:
        rows = list(csvlib.DictReader(f))
    assert list(rows[0]) == ["id", "x", "y", "z", "u_guess", "v_guess", "u", "v"]
    assert len(rows) >= 10 and all(r["u"] == "" and r["v"] == "" for r in rows)
    xyz = np.array([[float(r[c]) for c in "xyz"] for r in rows])
    u, v, _ = project(true, xyz)
    uv = np.stack([u, v], axis=1)
    guess = np.array([[float(r["u_guess"]), float(r["v_guess"])] for r in rows])
    assert 0.5 < np.median(np.hypot(*(guess - uv).T)) < 15          # the rough pose's guesses: a few pixels off

    gray = cv2.cvtColor(read_ldr_codes(bundle / "frames" / "0000.png"), cv2.COLOR_RGB2GRAY)
    response = cv2.cornerMinEigenVal(gray, 3, ksize=3)
    strong = np.percentile(response, 90)

    def cornered(pixels):
        """The fraction of ``pixels`` with a strong corner response within a pixel."""
        return np.mean([response[int(y) - 1:int(y) + 2, int(x) - 1:int(x) + 2].max() > strong for x, y in pixels])

    random = np.random.default_rng(4).uniform([8, 8], [true.width - 8, true.height - 8], (200, 2))
    moved = cv2.cornerSubPix(gray, np.float32(uv - 0.5).reshape(-1, 1, 2).copy(), (3, 3), (-1, -1),
                             (3, 40, 1e-3)).reshape(-1, 2) + 0.5
    print(f"{site}: {cornered(uv):.0%} of the corners on a strong response ({cornered(random):.0%} of random "
          f"pixels), cornerSubPix moves them {np.median(np.hypot(*(moved - uv).T)):.2f} px (median)")
    assert cornered(uv) >= 0.8 > 0.5 > cornered(random)
    assert np.median(np.hypot(*(moved - uv).T)) < 0.6

    noisy = uv + np.random.default_rng(5).normal(0.0, 0.5, uv.shape)
    with open(out / "suggest.csv", "w", newline="") as f:
        w = csvlib.writer(f)
        w.writerow(list(rows[0]))
        w.writerows([[r[c] for c in ("id", "x", "y", "z", "u_guess", "v_guess")] + [f"{a:.2f}", f"{b:.2f}"]
                     for r, (a, b) in zip(rows, noisy)])
    capsys.readouterr()
    assert main(["calibrate", str(bundle), "--points", str(out / "suggest.csv"), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    off = np.linalg.norm(np.subtract(got["position"], true.position))
    print(f"{site}: {len(rows)} corners, position {off:.3f} m off, RMS {got['rms_px']:.2f} px")
    assert off < 0.1 and got["rms_px"] < 1.0 and not got["outliers"]


def test_the_suggestion_drawing_and_the_corners(tmp_path, capsys):
    """The drawing's grid: a labelled line every 20 px (at the enlarged scale); the corners are distinct,
    spread (no two within 8 px) and inside the image."""
    bundle, _ = _rough_copy(tmp_path, "plaza")
    assert main(["calibrate", str(bundle), "--suggest", "--out", str(tmp_path / "out")]) == 0
    assert "model corners" in capsys.readouterr().out
    png = cv2.imread(str(tmp_path / "out" / "suggest.png"))
    scale = (png.shape[1] - 80) // 320
    assert scale * 320 + 80 == png.shape[1] and scale >= 4
    scene = load_scene(bundle)
    xyz, uv = suggest_corners(scene.camera.camera, scene.mesh, RayCaster(scene.mesh.vertices, scene.mesh.faces))
    gaps = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9
    assert gaps.min() >= 8 and len(np.unique(xyz, axis=0)) == len(xyz)
    assert np.all((uv >= 4) & (uv <= [316, 236]))
    assert SUGGEST_GRID_PX == 20


def _box(lo, hi, split=1):
    """A closed axis-aligned box, each face split into ``split`` x ``split`` quads, its faces' vertices their own."""
    verts, faces = [], []
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    t = np.linspace(0.0, 1.0, split + 1)
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        for side in (lo[axis], hi[axis]):
            base = len(verts)
            for i in t:
                for j in t:
                    p = np.empty(3)
                    p[axis], p[a], p[b] = side, lo[a] + i * (hi[a] - lo[a]), lo[b] + j * (hi[b] - lo[b])
                    verts.append(p)
            n = split + 1
            for i in range(split):
                for j in range(split):
                    q = base + i * n + j
                    faces += [[q, q + n, q + n + 1], [q, q + n + 1, q + 1]]
    return Mesh(np.array(verts), np.array(faces, np.int64))


def test_model_corners_are_a_box_s_eight_not_its_walls_or_edges():
    """A box split into 3x3 quads a face has 56 distinct points: 8 corners, 24 partway along an edge, 24 in
    a face's middle; an open box (no bottom) on the ground keeps its 4 feet (two faces' crease ending)."""
    box = _box([0, 0, 0], [2, 3, 1], split=3)
    got = model_corners(box)
    assert len(np.unique(np.round(box.vertices, 6), axis=0)) == 56
    np.testing.assert_array_equal(np.unique(got, axis=0), np.array([[x, y, z] for x in (0, 2) for y in (0, 3)
                                                                    for z in (0, 1)], float))
    normals = box.face_normals()
    open_box = Mesh(box.vertices, box.faces[normals[:, 2] > -0.5])
    assert len(model_corners(open_box)) == 8
    flat = Mesh(box.vertices, box.faces[normals[:, 2] > 0.5])      # the lid alone: a flat grid
    assert len(model_corners(flat)) == 0


def _corner_image(corner, contrast=0.5, n=41, supersample=16):
    """An ideal right-angled corner at continuous pixel ``corner`` (SPEC §3), area-sampled: code values
    0.3 outside, 0.3 + contrast in the quadrant right of and below it."""
    y, x = (np.mgrid[0:n * supersample, 0:n * supersample] + 0.5) / supersample
    inside = (x > corner[0]) & (y > corner[1])
    grey = (0.3 + contrast * inside).reshape(n, supersample, n, supersample).mean(axis=(1, 3))
    return np.repeat(grey[..., None], 3, axis=2).astype(np.float32)


def test_snapping_an_ideal_corner_and_what_is_no_corner():
    """Picks 1 px off an ideal corner come back to it (cornerSubPix's bias on a corner of this kind: ~0.2 px);
    a flat patch, a straight edge and a faint corner (contrast 0.05, under 0.1) are left as picked."""
    corner = np.array([20.3, 19.7])
    ring = corner + np.stack([np.cos(a := np.linspace(0, 2 * np.pi, 8, endpoint=False)), np.sin(a)], axis=1)
    got, moved = snap_pixels(_corner_image(corner), ring)
    assert not np.isnan(moved).any()
    assert np.hypot(*(got - corner).T).max() < 0.3
    np.testing.assert_allclose(moved, np.hypot(*(got - ring).T))
    flat = np.full((41, 41, 3), 0.4, np.float32)
    edge = flat.copy()
    edge[:, 20:] = 0.9
    for image in (flat, edge, _corner_image(corner, contrast=0.05)):
        got, moved = snap_pixels(image, ring)
        assert np.isnan(moved).all() and np.array_equal(got, ring)


def test_snapping_brings_picks_1_px_off_back_to_the_plaza_s_corners():
    """The plaza's frame 0: at the model corners where the frame has a corner of its own (OpenCV's
    goodFeaturesToTrack and cornerSubPix find one within 0.3 px of the true projection), picks 1 px off
    in eight directions snap back to within 0.3 px. Elsewhere a snap is kept only on a clear corner."""
    scene = load_scene(f"{REPO}/examples/plaza")
    cam = scene.camera.camera
    xyz, _ = suggest_corners(cam, scene.mesh, RayCaster(scene.mesh.vertices, scene.mesh.faces))
    u, v, _ = project(cam, xyz)
    truth = np.stack([u, v], axis=1)
    codes = read_ldr_codes(scene.frames.frames[0].file)
    gray = cv2.cvtColor(codes, cv2.COLOR_RGB2GRAY)
    found = cv2.goodFeaturesToTrack(gray, 1000, 0.02, 2, blockSize=3)
    found = cv2.cornerSubPix(gray, found, (3, 3), (-1, -1), (3, 40, 1e-3)).reshape(-1, 2) + 0.5
    real = truth[np.min(np.linalg.norm(truth[:, None] - found[None], axis=2), axis=1) < 0.3]
    assert len(real) >= 2
    a = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    picks = (real[:, None] + np.stack([np.cos(a), np.sin(a)], axis=1)[None]).reshape(-1, 2)
    got, moved = snap_pixels(codes, picks)
    errors = np.hypot(*(got - np.repeat(real, 8, axis=0)).T)
    print(f"{len(real)} real corners: {np.mean(~np.isnan(moved)):.0%} of the picks snapped, "
          f"to within {errors[~np.isnan(moved)].max():.2f} px")
    assert np.mean(~np.isnan(moved)) >= 0.9 and errors[~np.isnan(moved)].max() < 0.3


def test_read_pairs_skips_rows_left_without_a_pixel(tmp_path, courtyard):
    """suggest.csv as the user fills it: rows without u or v are skipped (their rows keep their numbers),
    other columns ignored; too few filled is the usual error, saying how many were skipped."""
    cam = load_scene(courtyard).camera.camera
    p = _pairs(load_scene(courtyard), outliers=False)
    lines = ["id,x,y,z,u_guess,v_guess,u,v"]
    for k, (q, w) in enumerate(zip(p.uv, p.xyz)):
        u, v = (f"{q[0]:.3f}", f"{q[1]:.3f}") if k % 3 else ("", "") if k % 2 else ("", f"{q[1]:.3f}")
        lines.append(f"{k},{w[0]},{w[1]},{w[2]},{q[0]:.1f},{q[1]:.1f},{u},{v}")
    (tmp_path / "s.csv").write_text("\n".join(lines) + "\n")
    got = read_pairs(tmp_path / "s.csv", cam)
    np.testing.assert_array_equal(got.rows, [k for k in range(30) if k % 3])
    np.testing.assert_allclose(got.uv, p.uv[got.rows], atol=1e-3)
    (tmp_path / "few.csv").write_text("\n".join(lines[:8]) + "\n")
    with pytest.raises(InputError, match=r"4 pair\(s\) \(3 row\(s\) with u or v empty skipped\): at least 6"):
        read_pairs(tmp_path / "few.csv", cam)


def test_suggest_without_a_pose_and_bad_flags_are_exit_2(tmp_path, capsys):
    bundle, _ = _rough_copy(tmp_path, "courtyard")
    toml = bundle / "scene.toml"
    toml.write_text("\n".join(line for line in toml.read_text().splitlines() if not line.startswith("position = [10")))
    assert main(["calibrate", str(bundle), "--suggest"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene.toml: camera.position: missing required key" in err[0] and "rough" in err[0]
    with pytest.raises(SystemExit) as exit_:
        main(["calibrate", str(bundle), "--suggest", "--points", "p.csv"])
    assert exit_.value.code == 2
