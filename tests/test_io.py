import numpy as np
import pytest

from sunlit.io.images import (ToneCurve, parse_tone_curve, read_exr_channels, read_hdr, read_ldr_codes, read_mask,
                              write_exr, write_png)
from sunlit.io.meshes import load_mesh


def test_exr_round_trip_and_channel_names(tmp_path, rng):
    rgb = rng.uniform(0, 50, (6, 12, 3)).astype(np.float32)
    rgb[0, 0] = np.nan
    write_exr(tmp_path / "a.exr", rgb)
    back = read_hdr(tmp_path / "a.exr")
    assert back.dtype == np.float32 and back.shape == (6, 12, 3)
    np.testing.assert_array_equal(back[1:], rgb[1:])
    assert np.isnan(back[0, 0]).all()
    write_exr(tmp_path / "y.exr", rgb[..., 0])
    assert set(read_exr_channels(tmp_path / "y.exr")) == {"Y"}
    assert set(read_exr_channels(tmp_path / "a.exr")) == {"R", "G", "B"}


def test_radiance_hdr_is_read_as_linear_rgb(tmp_path):
    import cv2

    img = np.zeros((4, 8, 3), np.float32)
    img[..., 0] = 3.0   # red, in our RGB order
    img[..., 2] = 0.25
    cv2.imwrite(str(tmp_path / "a.hdr"), img[..., ::-1])
    back = read_hdr(tmp_path / "a.hdr")
    np.testing.assert_allclose(back, img, rtol=0.01)


def test_read_hdr_rejects_other_formats(tmp_path):
    with pytest.raises(ValueError, match="not an HDR image"):
        read_hdr(tmp_path / "a.png")


@pytest.mark.parametrize("spec", ["srgb", "linear", "gamma:2.2"])
def test_transfer_round_trip(spec):
    t = parse_tone_curve(spec)
    codes = np.linspace(0, 1, 256, dtype=np.float32)
    np.testing.assert_allclose(t.encode(t.decode(codes)), codes, atol=2e-6)


def test_srgb_reference_values():
    # IEC 61966-2-1: code 0.5 -> 0.214041; the linear segment below 0.04045
    t = ToneCurve("srgb")
    assert float(t.decode(np.float32(0.5))) == pytest.approx(0.214041, abs=1e-5)
    assert float(t.decode(np.float32(0.02))) == pytest.approx(0.02 / 12.92)


def test_response_curve_file(tmp_path):
    (tmp_path / "curve.csv").write_text("code,linear\n" + "\n".join(f"{i},{(i / 255) ** 2:.8f}" for i in range(256)))
    t = parse_tone_curve("curve.csv", tmp_path)
    assert t.kind == "curve"
    assert float(t.decode(np.float32(0.5))) == pytest.approx(0.25, abs=1e-3)
    (tmp_path / "bad.csv").write_text("0.5\n0.2\n")
    with pytest.raises(ValueError, match="increasing"):
        parse_tone_curve("bad.csv", tmp_path)
    with pytest.raises(ValueError, match="expected 'srgb'"):
        parse_tone_curve("nonsense")


def test_png_codes_and_masks(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[..., 0] = 255
    img[1, 2] = [10, 20, 30]
    write_png(tmp_path / "a.png", img)
    codes = read_ldr_codes(tmp_path / "a.png")
    assert codes.dtype == np.float32
    np.testing.assert_allclose(codes[1, 2], np.array([10, 20, 30]) / 255.0)
    assert codes[0, 0, 0] == 1.0 and codes[0, 0, 1] == 0.0
    mask = np.zeros((4, 5), np.float32)
    mask[2:] = 1.0
    write_png(tmp_path / "m.png", mask)
    np.testing.assert_array_equal(read_mask(tmp_path / "m.png"), mask > 0.5)


def test_gltf_is_converted_from_y_up_as_blender_does(tmp_path):
    import trimesh

    tm = trimesh.Trimesh([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], [[0, 1, 2]], process=False)
    tm.export(tmp_path / "t.glb")
    tm.export(tmp_path / "t.ply")
    glb = load_mesh(tmp_path / "t.glb")
    ply = load_mesh(tmp_path / "t.ply")
    np.testing.assert_allclose(glb.vertices[0], [1.0, -3.0, 2.0])   # (x, y, z) -> (x, -z, y)
    np.testing.assert_allclose(ply.vertices[0], [1.0, 2.0, 3.0])    # PLY as stored


def test_obj_kd_is_linear_albedo(tmp_path):
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 0.5 0.25 0.1\n")
    (tmp_path / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl red\nf 1 2 3\n")
    mesh = load_mesh(tmp_path / "m.obj")
    assert mesh.faces.shape == (1, 3)
    np.testing.assert_allclose(mesh.face_albedo[0], [0.5, 0.25, 0.1], atol=1 / 255)


def test_empty_and_unreadable_meshes(tmp_path):
    (tmp_path / "e.obj").write_text("v 0 0 0\n")
    with pytest.raises(ValueError, match="no triangles"):
        load_mesh(tmp_path / "e.obj")
    (tmp_path / "x.ply").write_text("not a ply")
    with pytest.raises(ValueError):
        load_mesh(tmp_path / "x.ply")


def test_video_writer_tags_bt709_and_round_trips(tmp_path):
    import av

    from sunlit.io.video import VideoWriter, iter_video_codes, probe_video

    img = np.zeros((32, 48, 3), np.float32)
    img[:, :24] = [0.8, 0.2, 0.1]
    img[:, 24:] = [0.1, 0.5, 0.9]
    with VideoWriter(tmp_path / "v.mp4", 7.0) as w:
        for _ in range(3):
            w.write(img)
    info = probe_video(tmp_path / "v.mp4")
    assert (info.width, info.height, info.frame_count) == (48, 32, 3)
    assert info.fps == pytest.approx(7.0)
    with av.open(str(tmp_path / "v.mp4")) as c:
        frame = next(c.decode(c.streams.video[0]))
        assert int(frame.colorspace) == 1 and int(frame.color_range) == 1   # BT.709, limited, tagged
    first = next(iter_video_codes(tmp_path / "v.mp4"))
    np.testing.assert_allclose(first[16, 8], [0.8, 0.2, 0.1], atol=3 / 255)
    np.testing.assert_allclose(first[16, 40], [0.1, 0.5, 0.9], atol=3 / 255)


def test_a_video_stopped_before_its_first_frame_writes_no_file(tmp_path):
    """Ctrl-C before the first frame used to leave a 0-byte composite.mp4; an earlier video stays."""
    from sunlit.io.video import VideoWriter, probe_video

    path = tmp_path / "composite.mp4"
    with pytest.raises(KeyboardInterrupt):
        with VideoWriter(path, 8.0):
            raise KeyboardInterrupt
    assert not path.exists() and not list(tmp_path.iterdir())
    with VideoWriter(path, 8.0) as w:
        w.write(np.zeros((16, 16, 3), np.float32))
    with VideoWriter(path, 8.0):
        pass
    assert probe_video(path).frame_count == 1


def test_a_video_whose_closing_fails_leaves_no_broken_file(tmp_path, monkeypatch):
    """Disk full (or the encoder failing) while the MP4 is finished: an earlier good video stays."""
    from sunlit.io.video import VideoWriter, probe_video

    path = tmp_path / "composite.mp4"
    with VideoWriter(path, 8.0) as w:
        w.write(np.zeros((16, 16, 3), np.float32))
    writer = VideoWriter(path, 8.0)
    with pytest.raises(OSError):
        with writer:
            writer.write(np.ones((16, 16, 3), np.float32))
            real = writer._container

            class Full:
                def __getattr__(self, name):
                    return getattr(real, name)

                def close(self):
                    real.close()
                    raise OSError(28, "No space left on device")

            writer._container = Full()
    assert probe_video(path).frame_count == 1 and len(list(tmp_path.iterdir())) == 1


def test_levels_from_linear_by_a_table_match_the_exact_encode():
    # io.images.encode_levels: the compositor's 8-bit output straight from linear light
    from sunlit.io.images import ToneCurve, _level_table, encode_levels, to_levels

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.random(200_000) ** 3 * 1.3, 10 ** rng.uniform(-12, -3, 200_000)]).astype(np.float32)
    for curve in (ToneCurve("srgb"), ToneCurve("gamma", 2.2), ToneCurve("linear")):
        assert _level_table(curve) is not None
        got, exact = encode_levels(curve, x).astype(int), to_levels(curve.encode(x)).astype(int)
        assert np.abs(got - exact).max() <= 1 and (got != exact).mean() < 0.002, curve
    steep = ToneCurve("gamma", 4.0)                  # too steep in the darks for the table: exact instead
    assert _level_table(steep) is None
    np.testing.assert_array_equal(encode_levels(steep, x), to_levels(steep.encode(x)))
    edge = np.array([-1.0, np.nan, 0.0, 1.0, 7.0, np.inf, 1e30], np.float32)
    assert encode_levels(ToneCurve("srgb"), edge).tolist() == [0, 0, 0, 255, 255, 255, 255]
