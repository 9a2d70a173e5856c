"""sunlit init (SPEC §13): a scene.toml from a folder of files. The courtyard's own files, with
the values its scene.toml holds given as flags, must make a bundle that sunlit runs."""

import shutil

import numpy as np
import pytest
from PIL import Image

from sunlit.cli import main
from sunlit.init import exif_time, init_bundle
from sunlit.scene import load_scene
from sunlit.validate import InputError

FILES = ["geometry.ply", "statue.ply", "envmap.exr", "envmap_diffuse.png", "camera_diffuse.png", "frames.csv"]
FLAGS = ["--latitude", "57.0488", "--longitude", "9.9217", "--timezone", "Europe/Copenhagen",
         "--envmap-position", "1.5,6.0,1.6", "--captured-at", "2005-05-27T16:30:00+02:00",
         "--camera-position", "10,17,4.5", "--look-at=-0.5,3,0.8", "--fov-deg", "62"]


@pytest.fixture
def files(courtyard, tmp_path):
    """The courtyard's files without its scene.toml."""
    d = tmp_path / "site"
    d.mkdir()
    for f in FILES:
        shutil.copy(courtyard / f, d / f)
    shutil.copytree(courtyard / "frames", d / "frames")
    return d


def test_init_finds_the_files_and_lists_what_is_missing(files, capsys):
    assert main(["init", str(files)]) == 0
    out = capsys.readouterr().out
    text = (files / "scene.toml").read_text()
    assert 'mesh = "geometry.ply"' in text and '# mesh = "statue.ply"' in text     # the site: the largest extent
    assert 'image = "envmap.exr"' in text and 'images = "frames/*.png"' in text and 'timestamps = "frames.csv"' in text
    assert 'diffuse_mask = "envmap_diffuse.png"' in text and 'diffuse_mask = "camera_diffuse.png"' in text
    for key in ("[site] latitude", "[envmap] position", "[envmap] captured_at", "[camera] position",
                "[camera] look_at", "[camera] fov_deg"):
        assert key in out
    assert main(["init", str(files)]) == 2                      # no overwrite without --force


def test_negative_coordinates_as_a_user_types_them(files):
    """``--envmap-position -1,-6,1.6`` (no ``=``) was argparse's "expected one argument"."""
    assert main(["init", str(files), "--envmap-position", "-1,-6,1.6", "--camera-position", "-10,-17,4.5",
                 "--look-at", "-0.5,3,0.8", "--latitude", "-33.9"]) == 0
    text = (files / "scene.toml").read_text()
    for line in ("position = [-1.0, -6.0, 1.6]", "position = [-10.0, -17.0, 4.5]", "look_at = [-0.5, 3.0, 0.8]",
                 "latitude = -33.9"):
        assert line in text


def test_an_unknown_heading_is_auto_and_marked_todo(files, capsys):
    """Without --heading the key is written ("auto", a TODO) and listed: a missing key would mean north."""
    assert main(["init", str(files), *FLAGS]) == 0
    out = capsys.readouterr().out
    line = next(t for t in (files / "scene.toml").read_text().splitlines() if t.startswith("heading_deg"))
    assert line.startswith('heading_deg = "auto"') and "TODO" in line and "centre column" in line
    assert "[envmap] heading_deg: unknown" in out
    assert load_scene(files).envmap.heading_auto


@pytest.mark.parametrize("flag, written, auto", [("-7.5", "heading_deg = -7.5 ", False),
                                                 ("auto", 'heading_deg = "auto"', True)])
def test_a_given_heading_is_written_and_not_listed(files, capsys, flag, written, auto):
    assert main(["init", str(files), *FLAGS, "--heading", flag]) == 0
    out = capsys.readouterr().out
    line = next(t for t in (files / "scene.toml").read_text().splitlines() if t.startswith("heading_deg"))
    assert line.startswith(written) and "TODO" not in line
    assert "heading_deg" not in out
    envmap = load_scene(files).envmap
    assert envmap.heading_auto == auto and (auto or envmap.heading_deg == -7.5)


def test_a_bad_heading_is_exit_2(files, capsys):
    with pytest.raises(SystemExit) as info:
        main(["init", str(files), "--heading", "north"])
    assert info.value.code == 2 and "expected degrees or auto, got 'north'" in capsys.readouterr().err


def test_init_says_what_is_rough_and_never_complete(files, capsys):
    """Every key given: still not "complete", since the pose and fov were typed in and no object is placed."""
    assert main(["init", str(files), *FLAGS, "--heading", "0"]) == 0
    out = capsys.readouterr().out
    assert "complete" not in out and "still missing" not in out
    rough = out.split("still rough or to do:\n")[1].splitlines()
    assert rough[0] == ("  [camera] position, look_at, fov_deg: as the flags gave them, not fitted to the frames: "
                        f"sunlit calibrate {files} --points PAIRS.csv --fit-fov --write fits them to point pairs")
    assert rough[1].startswith("  [[objects]]: statue.ply written commented out")
    assert rough[2].startswith("nothing missing: sunlit prepare") and len(rough) == 3


def test_no_object_and_an_exif_fov_are_listed(tmp_path, capsys):
    d = tmp_path / "cam"
    d.mkdir()
    for k in range(2):
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = 28                  # FocalLengthIn35mmFilm
        Image.fromarray(np.full((60, 80, 3), 90, np.uint8)).save(d / f"img{k}.jpg", exif=exif)
    assert main(["init", str(d), "--camera-position", "1,2,3"]) == 0
    out = capsys.readouterr().out
    assert "[camera] position: as the flags gave them" in out
    assert "[camera] fov_deg: from the EXIF 35 mm focal length" in out
    assert "[[objects]]: none: add one to composite" in out


@pytest.mark.slow
def test_init_on_the_courtyards_files_makes_a_bundle_sunlit_runs(files, tmp_path, capsys):
    assert main(["init", str(files), *FLAGS]) == 0
    assert "nothing missing" in capsys.readouterr().out
    scene = load_scene(files)
    assert len(scene.frames.frames) == 36 and scene.camera.diffuse_mask is not None
    assert main(["run", str(files), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    assert (tmp_path / "out" / "composite.mp4").stat().st_size > 10_000


def test_frame_times_from_exif(tmp_path):
    """JPEG stills with EXIF DateTimeOriginal and OffsetTimeOriginal and no CSV: init writes frames.csv."""
    d = tmp_path / "cam"
    (d / "shots").mkdir(parents=True)
    for k in range(3):
        exif = Image.Exif()
        ifd = exif.get_ifd(0x8769)
        ifd[36867] = f"2024:06:21 12:0{k}:30"
        ifd[36881] = "+02:00"
        Image.fromarray(np.full((60, 80, 3), 90 + k, np.uint8)).save(d / "shots" / f"img{k}.jpg", exif=exif)
    assert exif_time(d / "shots" / "img1.jpg") == "2024-06-21T12:01:30+02:00"
    found = init_bundle(d)
    csv = (d / "frames.csv").read_text().splitlines()
    assert csv == ["file,time", "shots/img0.jpg,2024-06-21T12:00:30+02:00", "shots/img1.jpg,2024-06-21T12:01:30+02:00",
                   "shots/img2.jpg,2024-06-21T12:02:30+02:00"]
    assert found.values[("camera", "width")] == 80 and found.values[("frames", "images")] == "shots/*.jpg"


def test_init_needs_a_folder(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        init_bundle(tmp_path / "nowhere")


def test_camera_style_names_a_mask_beside_them_and_naive_times(tmp_path):
    """IMG_000k.JPG (upper case: scene.py's glob is case-sensitive) with a mask in the same folder and
    EXIF times without an offset: the glob matches exactly the frames, the time zone is asked for."""
    d = tmp_path / "cam"
    d.mkdir()
    for k in range(3):
        exif = Image.Exif()
        exif.get_ifd(0x8769)[36867] = f"2024:05:01 10:0{k}:00"
        Image.fromarray(np.full((60, 80, 3), 90, np.uint8)).save(d / f"IMG_000{k}.JPG", exif=exif)
    Image.fromarray(np.full((60, 80), 255, np.uint8)).save(d / "camera_mask.png")
    found = init_bundle(d)
    assert found.values[("frames", "images")] == "*.JPG"
    assert found.values[("camera", "diffuse_mask")] == "camera_mask.png"
    assert any(m.startswith("[site] timezone") for m in found.missing)
    assert "# timezone = " in (d / "scene.toml").read_text()


def test_calibrate_fills_in_the_pose_init_left_out(files, courtyard, capsys):
    """init without the camera's pose and fov, then calibrate --fit-fov --write: a bundle that loads,
    with the courtyard's camera."""
    import sys

    sys.path.insert(0, str(courtyard.parents[1] / "tests"))
    from test_calibrate import _pairs, _write_csv

    flags = [f for f in FLAGS[:10]]          # site, panorama: no camera pose, no fov
    assert main(["init", str(files), *flags]) == 0
    true = load_scene(courtyard)
    csv = _write_csv(files / "pairs.csv", _pairs(true))
    assert main(["calibrate", str(files), "--points", str(csv), "--fit-fov", "--write"]) == 0
    out = capsys.readouterr().out
    assert "outliers (CSV data rows, 0-based): 3, 11" in out
    cam = load_scene(files).camera.camera
    np.testing.assert_allclose(cam.position, true.camera.camera.position, atol=0.05)
    assert abs(cam.fx - true.camera.camera.fx) / true.camera.camera.fx < 0.01
    text = (files / "scene.toml").read_text()
    assert "# Written by sunlit init" in text and "\n\n[frames]" in text    # comments and layout kept
