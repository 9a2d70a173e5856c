"""The viewer's Calibrate panel (issue #12): clicks to pixels and model points, the pairs and their CSV,
the solve, the residuals drawn; the panel driven in process on a real viser server; its folder in the
page (headless chromium). Reference camera: the courtyard's own (SPEC §3's pixel convention)."""

import socket
import tomllib

import numpy as np
import pytest

from sunlit.calibrate import Pairs, read_pairs
from sunlit.conventions import pixel_rays, project
from sunlit.geometry import RayCaster
from sunlit.scene import load_scene
from sunlit.viewer.calibrate_panel import (INLIER_COLOUR, OUTLIER_COLOUR, PAIR_COLOUR, CalibratePanel, PairBook, Pick,
                                           draw_pairs, frustum_plane, model_point, pairs_view, pick, ray_to_pixel,
                                           save_pairs, solve)


@pytest.fixture(scope="module")
def scene(courtyard):
    return load_scene(courtyard)


@pytest.fixture(scope="module")
def caster(scene):
    return RayCaster(scene.mesh.vertices, scene.mesh.faces)


def _plane(cam, scale=2.0):
    """The frustum the viewer draws for ``cam`` (scene3d.Scene3D's arguments)."""
    return frustum_plane(cam.position, cam.rotation, fov=2.0 * np.arctan(cam.height / 2.0 / cam.fy),
                         aspect=cam.width / cam.height, scale=scale)


def _on_plane(cam, plane, uv):
    """The point of the frustum's image plane that shows pixel ``uv`` (through the camera's own rays)."""
    d = pixel_rays(cam, uv[..., 0], uv[..., 1])
    return cam.position + d * (plane.depth / (d @ cam.rotation[:, 2]))[..., None]


def _visible(scene, caster, eye, n=12, seed=3):
    """n model vertices the camera frames and ``eye`` sees unhidden, within 30 m (the far ground grid's
    vertices bunch at the horizon)."""
    cam = scene.camera.camera
    v = np.unique(scene.mesh.vertices, axis=0)
    u, w, depth = project(cam, v)
    v = v[(depth > 0) & (u > 8) & (u < cam.width - 8) & (w > 8) & (w < cam.height - 8)]
    d = v - eye
    dist = np.linalg.norm(d, axis=1)
    hits = caster.cast(np.repeat(eye[None], len(v), 0), d / dist[:, None])
    v = v[(np.abs(hits.distance - dist) < 0.01 * dist + 0.01) & (dist < 30.0)]
    return v[np.random.default_rng(seed).choice(len(v), size=min(n, len(v)), replace=False)]


# ---------------------------------------------------------------- clicks -> pixels


def test_frustum_plane_is_viser_clients_geometry():
    """Reference: viser's CameraFrustumVariants.tsx: x = tan(fov/2) aspect, y = tan(fov/2), z = 1, divided by
    cbrt(x y z / 3), times scale; the image spans 2 aspect y by 2 y. fov 90 deg, aspect 1: every extent cbrt(3)."""
    p = frustum_plane(np.zeros(3), np.eye(3), fov=np.pi / 2, aspect=1.0, scale=1.0)
    assert p.depth == pytest.approx(3 ** (1 / 3)) and p.half_height == pytest.approx(3 ** (1 / 3))
    assert p.half_width == pytest.approx(p.half_height)
    wide = frustum_plane(np.zeros(3), np.eye(3), fov=np.pi / 2, aspect=2.0, scale=0.5)
    assert wide.half_width == pytest.approx(2.0 * wide.half_height)
    assert wide.depth / wide.half_height == pytest.approx(1.0)          # tan(45 deg) = 1 whatever the scale


def test_a_ray_through_the_frame_round_trips_with_camera_project(scene, rng):
    """From any eye, a ray through the point of the image plane that shows pixel (u, v) gives back (u, v),
    which is also what camera.project gives for that point."""
    cam = scene.camera.camera
    plane = _plane(cam)
    uv = rng.uniform([0.0, 0.0], [cam.width, cam.height], (50, 2))
    on_plane = _on_plane(cam, plane, uv)
    pu, pv, _ = project(cam, on_plane)
    np.testing.assert_allclose(np.stack([pu, pv], axis=1), uv, atol=1e-6)
    eyes = cam.position + rng.normal(0.0, 3.0, (50, 3)) - 6.0 * cam.rotation[:, 2]   # behind and about the camera
    for eye, want, point in zip(eyes, uv, on_plane):
        d = (point - eye) / np.linalg.norm(point - eye)
        got = ray_to_pixel(plane, eye, d, cam.width, cam.height)
        assert got is not None
        np.testing.assert_allclose(got[0], want, atol=1e-6)
        assert got[1] == pytest.approx(np.linalg.norm(point - eye))


def test_pixel_convention_origin_top_left_centres_at_half(scene):
    """SPEC §3, built from the camera's axes alone: the top-left pixel's centre is (0.5, 0.5), u runs
    along the camera's right, v along its down."""
    cam = scene.camera.camera
    plane = _plane(cam, scale=1.0)
    r = cam.rotation

    def ray(u, v):
        d = r @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        return ray_to_pixel(plane, cam.position, d / np.linalg.norm(d), cam.width, cam.height)[0]

    np.testing.assert_allclose(ray(0.5, 0.5), [0.5, 0.5], atol=1e-9)
    np.testing.assert_allclose(ray(cam.width - 0.5, 0.5), [cam.width - 0.5, 0.5], atol=1e-9)
    np.testing.assert_allclose(ray(0.5, cam.height - 0.5), [0.5, cam.height - 0.5], atol=1e-9)


def test_rays_that_miss_the_frame_give_none(scene):
    cam = scene.camera.camera
    plane = _plane(cam)
    forward, right = cam.rotation[:, 2], cam.rotation[:, 0]
    assert ray_to_pixel(plane, cam.position, -forward, cam.width, cam.height) is None          # behind
    assert ray_to_pixel(plane, cam.position - forward, right, cam.width, cam.height) is None   # parallel
    outside = forward + 2.0 * right                                                             # beyond the edge
    assert ray_to_pixel(plane, cam.position, outside / np.linalg.norm(outside), cam.width, cam.height) is None


def test_pick_takes_the_nearer_of_frame_and_model(scene, caster):
    cam = scene.camera.camera
    plane = _plane(cam)
    target = _visible(scene, caster, cam.position, n=1)[0]
    # from the camera every ray into the scene crosses the frustum's image first: a pixel
    got = pick(plane, caster, cam.position, target - cam.position, cam.width, cam.height)
    u, v, _ = project(cam, target)
    assert got.kind == "pixel" and np.allclose(got.value, [u, v], atol=1e-6)
    # from in front of the frame, the model point itself
    eye = cam.position + 2.0 * plane.depth * cam.rotation[:, 2]
    seen = _visible(scene, caster, eye, n=1)[0]
    got = pick(plane, caster, eye, 3.0 * (seen - eye), cam.width, cam.height)     # direction need not be unit
    assert got.kind == "point" and np.allclose(got.value, seen, atol=0.02)
    assert model_point(caster, eye, np.array([0.0, 0.0, 1.0])) is None                 # the sky
    assert pick(plane, caster, eye, np.array([0.0, 0.0, 1.0]), cam.width, cam.height) is None


# ---------------------------------------------------------------- the pairs


def test_pair_book_pairs_halves_in_either_order_undo_and_clear():
    book = PairBook()
    assert not book.add(Pick("pixel", np.array([1.0, 2.0])))
    assert not book.add(Pick("pixel", np.array([3.0, 4.0])))          # replaces the pending pixel
    assert book.add(Pick("point", np.array([5.0, 6.0, 7.0])))
    assert not book.add(Pick("point", np.array([8.0, 9.0, 10.0])))    # a model point first, then its pixel
    assert book.add(Pick("pixel", np.array([11.0, 12.0])))
    uv, xyz = book.arrays()
    np.testing.assert_array_equal(uv, [[3.0, 4.0], [11.0, 12.0]])
    np.testing.assert_array_equal(xyz, [[5.0, 6.0, 7.0], [8.0, 9.0, 10.0]])
    book.add(Pick("pixel", np.array([0.0, 0.0])))
    book.undo()                                                       # the pending half goes first
    assert len(book) == 2 and book.pending_uv is None
    book.undo()
    assert len(book) == 1
    book.clear()
    assert len(book) == 0 and book.arrays()[0].shape == (0, 2)
    with pytest.raises(ValueError, match="unknown pick kind"):
        book.add(Pick("corner", np.zeros(2)))


def _book(scene, caster, noise_px=0.3, n=12, outlier=None):
    cam = scene.camera.camera
    xyz = _visible(scene, caster, cam.position, n=n)
    u, v, _ = project(cam, xyz)
    uv = np.stack([u, v], axis=1) + np.random.default_rng(7).normal(0.0, noise_px, (len(xyz), 2))
    if outlier is not None:
        uv[outlier] += [30.0, -25.0]
    return PairBook(list(uv), list(xyz))


def test_pairs_csv_is_what_sunlit_calibrate_reads(scene, caster, tmp_path):
    book = _book(scene, caster)
    path = tmp_path / "points.csv"
    save_pairs(path, book)
    got = read_pairs(path, scene.camera.camera)
    uv, xyz = book.arrays()
    np.testing.assert_allclose(got.uv, uv, atol=1e-6)
    np.testing.assert_allclose(got.xyz, xyz, atol=1e-6)
    assert path.read_text().splitlines()[0] == "u,v,x,y,z"


# ---------------------------------------------------------------- the solve


def test_solve_recovers_the_courtyard_camera_from_clicked_pairs(scene, caster):
    cam = scene.camera.camera
    book = _book(scene, caster, outlier=4)
    calib, text = solve(cam, book.pairs())
    assert calib is not None, text
    assert np.linalg.norm(calib.camera.position - cam.position) < 0.1
    view = np.degrees(np.arccos(np.clip(calib.camera.rotation[:, 2] @ cam.rotation[:, 2], -1, 1)))
    assert view < 0.3
    assert calib.outliers == [4] and calib.rms_px < 1.0
    assert "RMS" in text and "#5" in text and "position" in text and "fov" in text
    frame = np.full((480, 640, 3), 90, np.uint8)
    picture, listing, inliers = pairs_view(frame, book, calib, (cam.width, cam.height))
    assert list(np.flatnonzero(~inliers)) == [4] and "**outlier**" in listing.splitlines()[4]
    assert np.any(np.all(picture == OUTLIER_COLOUR, axis=2)) and np.any(np.all(picture == INLIER_COLOUR, axis=2))
    _, before, none = pairs_view(frame, book, None, (cam.width, cam.height))
    assert none is None and "outlier" not in before and before.count("\n") == len(book) - 1
    fitted, _ = solve(cam, book.pairs(), fit_fov=True)
    assert fitted is not None and abs(fitted.fov_deg - 62.0) < 1.0


def test_solve_with_too_few_or_degenerate_pairs_gives_a_message(scene, caster):
    cam = scene.camera.camera
    book = _book(scene, caster, n=5)
    calib, text = solve(cam, book.pairs())
    assert calib is None and "5 pair(s): at least 6 are needed" in text
    line = np.linspace([0.0, 0.0, 0.0], [5.0, 5.0, 0.0], 8)                          # the world points on a line
    calib, text = solve(cam, Pairs(np.linspace([20.0, 30.0], [300.0, 200.0], 8), line, np.arange(8)))
    assert calib is None and "one line" in text
    xyz = _visible(scene, caster, cam.position, n=8)
    rng = np.random.default_rng(0)
    calib, text = solve(cam, Pairs(rng.uniform([0, 0], [cam.width, cam.height], (8, 2)), xyz, np.arange(8)))
    assert calib is None and text                                                    # nonsense pairs: a reason


# ---------------------------------------------------------------- the drawing


def test_draw_pairs_marks_clicked_and_reprojected_pixels_outliers_in_red():
    grey = np.full((240, 320, 3), 100, np.uint8)
    uv = np.array([[50.5, 60.5], [200.5, 150.5]])
    again = np.array([[80.5, 60.5], [200.5, 190.5]])

    def near(img, x, y, colour, r=1):
        patch = img[y - r:y + r + 1, x - r:x + r + 1].reshape(-1, 3).astype(int)
        return np.min(np.abs(patch - np.array(colour)).sum(axis=1)) < 60

    out = draw_pairs(grey, uv, camera_size=(320, 240), reprojected_uv=again, inliers=np.array([True, False]))
    assert out.shape == grey.shape and out.dtype == np.uint8 and np.all(grey == 100)   # a copy
    assert near(out, 80, 60, INLIER_COLOUR) and near(out, 65, 60, INLIER_COLOUR)       # the dot, the line
    assert near(out, 50 - 4, 60, INLIER_COLOUR)                                         # the clicked pixel's ring
    assert near(out, 200, 190, OUTLIER_COLOUR) and near(out, 200, 170, OUTLIER_COLOUR)
    assert not near(out, 200, 170, INLIER_COLOUR)
    changed = np.any(out != grey, axis=2)
    assert not changed[100:140, 100:160].any() and not changed[220:, :20].any()        # nowhere else
    big = draw_pairs(np.full((480, 640, 3), 100, np.uint8), uv[:1], camera_size=(320, 240))
    # twice the size: pixel (50.5, 60.5) is the picture's (101, 121), pixel centre (100, 120) to OpenCV; the ring's
    # radius is in the picture's pixels
    assert near(big, 100 - 4, 120, PAIR_COLOUR) and not near(big, 50 - 4, 60, PAIR_COLOUR, r=2)
    assert not np.any(big[200:, 300:] != 100)


# ---------------------------------------------------------------- the panel on a real viser server


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def panel_server(scene, caster, bundle_copy):
    """A viser server with the viewer's frustum and a Calibrate panel (no runner: nothing is prepared)."""
    import viser
    from viser import transforms as tf

    cam = scene.camera.camera
    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    frustum = server.scene.add_camera_frustum("/scene/camera", fov=2.0 * np.arctan(cam.height / 2.0 / cam.fy),
                                              aspect=cam.width / cam.height, scale=2.0,
                                              wxyz=tf.SO3.from_matrix(cam.rotation).wxyz, position=cam.position)
    on_frustum = []
    panel = CalibratePanel(server, cam, caster, frustum, bundle_copy / "scene.toml", show_on_frustum=on_frustum.append)
    try:
        yield server, panel, on_frustum
    finally:
        server.stop()


def test_panel_picks_solves_saves_and_writes_the_pose(scene, caster, panel_server, tmp_path):
    server, panel, on_frustum = panel_server
    cam = scene.camera.camera
    panel.solve_pairs()
    assert "cannot solve" in panel.message.content and "0 pair(s)" in panel.message.content
    assert panel.write_button.disabled and not panel.write()
    panel.picking.value = True
    plane = panel.plane()
    eye_pixel = cam.position - 4.0 * cam.rotation[:, 2] + np.array([0.0, 0.0, 2.0])
    eye_model = cam.position + 2.0 * plane.depth * cam.rotation[:, 2]
    xyz = _visible(scene, caster, eye_model, n=10)
    for point in xyz:
        u, v, _ = project(cam, point)
        on_plane = _on_plane(cam, plane, np.array([u, v]))
        assert panel.click(eye_pixel, on_plane - eye_pixel).kind == "pixel"
        assert panel.click(eye_model, point - eye_model).kind == "point"
    assert len(panel.book) == 10 and "#10" in panel.pairs_list.content
    assert on_frustum and on_frustum[-1].shape == (480, 640, 3)          # the pairs on the frustum while picking
    calib = panel.solve_pairs()
    assert calib is not None, panel.message.content
    assert np.linalg.norm(calib.camera.position - cam.position) < 0.1
    assert "RMS" in panel.message.content and not panel.write_button.disabled
    picture = panel.picture.image
    assert np.any(np.all(picture == INLIER_COLOUR, axis=2))
    saved = panel.save(tmp_path / "clicked.csv")
    assert saved is not None and len(read_pairs(saved, cam).uv) == 10
    assert panel.write()
    text = panel.scene_file.read_text()
    assert text.startswith("# Rendered by tools/render_fixture.py")                      # comments kept
    written = tomllib.loads(text)["camera"]
    np.testing.assert_allclose(written["position"], cam.position, atol=0.1)
    panel.edit("undo last")
    assert len(panel.book) == 9 and panel.calib is None and panel.write_button.disabled
    panel.edit("clear")
    assert len(panel.book) == 0 and panel.pairs_list.content == "no pairs yet"
    panel.picking.value = False
    shown = np.zeros((240, 320, 3), np.uint8)
    panel.show_frame(None, shown)
    assert on_frustum[-1] is shown                                          # not picking: the viewer's picture


def test_panel_shows_a_miss_and_an_error_as_messages(scene, panel_server, monkeypatch):
    _, panel, _ = panel_server
    cam = scene.camera.camera
    assert panel.click(cam.position + np.array([0, 0, 50.0]), np.array([0.0, 0.0, 1.0])) is None
    assert "neither the frame" in panel.message.content

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr("sunlit.viewer.calibrate_panel.solve", broken)
    panel._guarded(lambda _: panel.solve_pairs())(None)                     # as the solve button calls it
    assert "internal error" in panel.message.content and "boom" in panel.message.content


def test_calibrate_folder_and_clicks_in_chromium(scene, panel_server, tmp_path):
    """The panel in the page (headless chromium): the folder opens, "solve" with no pairs answers; with
    "pick pairs" on, real clicks on the canvas (the page's camera behind the frustum, looking along the
    camera's axis) pick the frame's centre pixel, a pixel up and left of it, and a model point below the frame."""
    import time
    from pathlib import Path

    from sunlit.viewer import CHROMIUM, CHROMIUM_FLAGS

    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian's chromium is needed (apt-get install chromium; `make test` does it)")
    from playwright.sync_api import sync_playwright

    server, panel, _ = panel_server
    cam = scene.camera.camera
    forward = cam.rotation[:, 2]

    def waits_for(check, what, timeout=30.0):
        end = time.time() + timeout
        while not check():
            assert time.time() < end, what
            time.sleep(0.1)

    with sync_playwright() as pw:
        browser = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_FLAGS),
            viewport={"width": 1400, "height": 1000})
        try:
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{server.get_port()}/")
            page.get_by_text("Calibrate", exact=True).click(timeout=60_000)
            for text in ("pick pairs", "fit field of view", "save pairs CSV", "write to scene.toml"):
                page.wait_for_selector(f"text={text}", timeout=30_000)
            page.get_by_role("button", name="solve", exact=True).click()
            page.wait_for_function("() => document.body.innerText.includes('0 pair(s)')", timeout=30_000)
            assert "0 pair(s)" in panel.message.content

            page.get_by_label("pick pairs").check()
            waits_for(lambda: panel.picking.value, "the page did not turn picking on")
            waits_for(lambda: server.get_clients(), "no client connected")
            for client in server.get_clients().values():
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = cam.position - 3.0 * forward
                client.camera.look_at = cam.position + 10.0 * forward
            time.sleep(2.0)                                             # the camera reaches the page
            box = page.locator("canvas").first.bounding_box()

            def click(fx, fy):
                page.mouse.click(box["x"] + fx * box["width"], box["y"] + fy * box["height"])

            click(0.5, 0.5)
            waits_for(lambda: panel.book.pending_uv is not None, "a click on the frame picked no pixel")
            np.testing.assert_allclose(panel.book.pending_uv, [cam.cx, cam.cy], atol=1.5)
            click(0.45, 0.45)
            waits_for(lambda: panel.book.pending_uv[0] < cam.cx - 5, "the second click did not move the pixel")
            assert panel.book.pending_uv[1] < cam.cy - 5                 # up and left: u and v both smaller
            click(0.5, 0.97)
            waits_for(lambda: len(panel.book) == 1, "a click below the frame picked no model point")
            assert abs(panel.book.xyz[0][2]) < 0.05                      # the ground (z = 0)
        finally:
            browser.close()


@pytest.mark.slow
def test_viewer_hands_the_frame_on_show_to_the_panel(courtyard, cache):
    """The whole viewer (prepared fixture): the panel draws on the frame on show, and the frustum shows
    the pairs while picking, the composite again after."""
    from sunlit.viewer import Viewer

    viewer = Viewer(load_scene(courtyard), port=_free_port(), cache_dir=cache, progress=False)
    try:
        assert viewer.frame_shown.wait(120), "the viewer showed no frame in 120 s"
        panel = viewer.calibration
        assert panel.picture.image.shape == (480, 640, 3) and panel.picture.image.std() > 10   # the frame, not black
        cam = viewer.scene.camera.camera
        picked = panel.click(cam.position, cam.rotation[:, 2])        # along the axis: the frame's centre
        assert picked.kind == "pixel" and np.allclose(picked.value, [cam.cx, cam.cy], atol=1e-6)
        panel.picking.value = True
        assert viewer.view3d.frustum.image is panel.picture.image
        panel.picking.value = False
        assert viewer.view3d.frustum.image is viewer.controls.composite_image.image
    finally:
        viewer.close()
