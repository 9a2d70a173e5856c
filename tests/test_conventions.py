import numpy as np
import pytest

from sunlit.conventions import (camera_rays, direction_to_equirect, equirect_directions, equirect_solid_angle,
                                look_at_rotation, make_camera, project, sun_vector,
                                vector_to_azimuth_elevation)


def test_sun_vector_hand_values():
    # SPEC §3: l = (sin A cos h, cos A cos h, sin h)
    np.testing.assert_allclose(sun_vector(0.0, 0.0), [0, 1, 0], atol=1e-12)     # north, horizon
    np.testing.assert_allclose(sun_vector(90.0, 0.0), [1, 0, 0], atol=1e-12)    # east
    np.testing.assert_allclose(sun_vector(180.0, 30.0), [0, -np.cos(np.radians(30)), 0.5], atol=1e-12)
    np.testing.assert_allclose(sun_vector(123.0, 90.0), [0, 0, 1], atol=1e-12)  # zenith


def test_sun_vector_shape_and_inverse(rng):
    az = rng.uniform(0, 360, (4, 5))
    el = rng.uniform(-80, 80, (4, 5))
    v = sun_vector(az, el)
    assert v.shape == (4, 5, 3) and v.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), 1.0)
    a2, e2 = vector_to_azimuth_elevation(v)
    np.testing.assert_allclose(a2, az, atol=1e-9)
    np.testing.assert_allclose(e2, el, atol=1e-9)


def test_equirect_hand_directions():
    h = 8
    d = equirect_directions(h)
    assert d.shape == (h, 2 * h, 3)
    # the centre column looks north: column W/2 has its centre just east of north
    # (phi = 2*pi*((W/2 + 0.5)/W - 0.5) = pi/W); the seam between W/2-1 and W/2 is north
    mid = 0.5 * (d[h // 2, h - 1] + d[h // 2, h])
    assert abs(mid[0]) < 1e-12 and mid[1] > 0.9
    assert d[h // 2, h, 0] > 0 and d[h // 2, h - 1, 0] < 0      # east to the right
    # three quarters across is east, one quarter is west
    assert np.argmax(d[h // 2, :, 0]) in (3 * h // 2 - 1, 3 * h // 2)
    assert np.argmin(d[h // 2, :, 0]) in (h // 2 - 1, h // 2)
    # top row is near the zenith, bottom row near the nadir
    assert d[0, :, 2].min() > np.cos(np.pi / h)
    assert d[-1, :, 2].max() < -np.cos(np.pi / h)


def test_equirect_heading_rotates_clockwise():
    h = 16
    d = equirect_directions(h, heading_deg=90.0)
    d0 = equirect_directions(h)
    # with heading 90 the centre column looks east: what was 3/4 across is now the centre
    np.testing.assert_allclose(d[:, h], d0[:, 3 * h // 2], atol=1e-12)


def test_direction_to_equirect_round_trip():
    h = 32
    d = equirect_directions(h, heading_deg=17.0)
    r, c = direction_to_equirect(d, h, heading_deg=17.0)
    rows, cols = np.meshgrid(np.arange(h) + 0.5, np.arange(2 * h) + 0.5, indexing="ij")
    np.testing.assert_allclose(r, rows, atol=1e-9)
    np.testing.assert_allclose((c - cols + h) % (2 * h) - h, 0.0, atol=1e-9)


def test_solid_angles_sum_to_sphere():
    assert equirect_solid_angle(64).sum() * 128 == pytest.approx(4 * np.pi)


def test_camera_principal_point_and_axes():
    cam = make_camera(640, 480, [0, 0, 1.5], [0, 10, 1.5], [0, 0, 1], fov_deg=60.0)
    assert cam.fx == pytest.approx(320 / np.tan(np.radians(30)))
    # a point straight ahead lands on the principal point
    u, v, depth = project(cam, [0, 7, 1.5])
    assert (u, v) == (pytest.approx(320.0), pytest.approx(240.0)) and depth == pytest.approx(7.0)
    # east is to the right (u grows), up is towards the top (v shrinks)
    u2, v2, _ = project(cam, [1, 7, 2.0])
    assert u2 > 320 and v2 < 240
    # the horizontal field of view: a point at the right edge
    u3, _, _ = project(cam, [7 * np.tan(np.radians(30)), 7, 1.5])
    assert u3 == pytest.approx(640.0)


def test_camera_rays_project_back_to_pixel_centres():
    cam = make_camera(64, 48, [1, -2, 3], [0, 5, 0.5], [0, 0, 1], fov_deg=70.0)
    rays = camera_rays(cam)
    assert rays.shape == (48, 64, 3)
    u, v, depth = project(cam, cam.position + 3.0 * rays)
    uu, vv = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    np.testing.assert_allclose(u, uu, atol=1e-9)
    np.testing.assert_allclose(v, vv, atol=1e-9)
    assert np.all(depth > 0)


def test_distorted_camera_round_trip():
    cam = make_camera(80, 60, [0, 0, 1], [0, 1, 1], [0, 0, 1], fx=70.0, fy=70.0, cx=40.0, cy=30.0,
                      distortion=(-0.2, 0.05, 0.001, -0.001))
    rays = camera_rays(cam)
    u, v, _ = project(cam, cam.position + rays)
    uu, vv = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    np.testing.assert_allclose(u, uu, atol=1e-4)
    np.testing.assert_allclose(v, vv, atol=1e-4)


def test_look_at_bad_input():
    with pytest.raises(ValueError, match="look_at equals position"):
        look_at_rotation([1, 2, 3], [1, 2, 3], [0, 0, 1])
    with pytest.raises(ValueError, match="parallel"):
        look_at_rotation([0, 0, 0], [0, 0, 5], [0, 0, 1])
