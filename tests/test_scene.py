"""Scene bundle loading and every bad input of SPEC §4 / issue #2: exit code 2,
one line naming the file and the key, no traceback, before any work starts."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.io.images import read_hdr, write_exr
from sunlit.scene import load_scene
from sunlit.validate import InputError


def edit_toml(bundle: Path, old: str, new: str) -> None:
    p = bundle / "scene.toml"
    text = p.read_text()
    assert old in text, f"fixture scene.toml lacks {old!r}"
    p.write_text(text.replace(old, new, 1))


def run_prepare(bundle: Path):
    return subprocess.run([sys.executable, "-m", "sunlit", "prepare", str(bundle), "--quiet"],
                          capture_output=True, text=True, timeout=300)


def test_loads_the_courtyard(courtyard):
    scene = load_scene(courtyard)
    assert scene.site.timezone == "Europe/Copenhagen"
    assert scene.envmap.radiance.shape == (256, 512, 3) and scene.envmap.radiance.dtype == np.float32
    assert scene.camera.camera.width == 320 and len(scene.frames.frames) == 36
    assert scene.frames.frames[0].time.utcoffset().total_seconds() == 7200
    assert [f.index for f in scene.frames.frames] == list(range(36))
    assert scene.envmap.diffuse_mask.dtype == bool and not scene.envmap.diffuse_mask.all()
    assert len(scene.mesh.faces) > 0
    # load_scene accepts the .toml path too
    assert load_scene(courtyard / "scene.toml").root == scene.root


def _write_video(path: Path, n: int, w: int = 320, h: int = 240) -> None:
    from sunlit.io.video import VideoWriter

    with VideoWriter(path, 5.0) as out:
        for _ in range(n):
            out.write(np.full((h, w, 3), 0.5, np.float32))


def _nan_envmap(b: Path) -> None:
    img = read_hdr(b / "envmap.exr")
    img[10, 20, 1] = np.nan
    write_exr(b / "envmap.exr", img)


def _latin1_comment(b: Path) -> None:
    p = b / "scene.toml"
    p.write_bytes(p.read_bytes().replace(b"# Rendered", "# Gård, rendered".encode("latin-1"), 1))


def _truncated_envmap(b: Path) -> None:
    p = b / "envmap.exr"
    p.write_bytes(p.read_bytes()[:20000])


def _empty_mesh(b: Path) -> None:
    (b / "empty.obj").write_text("# no faces\nv 0 0 0\nv 1 0 0\n")
    edit_toml(b, 'mesh = "geometry.ply"', 'mesh = "empty.obj"')


def _naive_time(b: Path) -> None:
    edit_toml(b, 'timezone = "Europe/Copenhagen"\n', "")
    edit_toml(b, 'captured_at = "2005-05-27T16:30:00+02:00"', 'captured_at = "2005-05-27T16:30:00"')


def _missing_image_in_csv(b: Path) -> None:
    text = (b / "frames.csv").read_text().replace("frames/0001.png", "frames/0099.png")
    (b / "frames.csv").write_text(text)


def _wrong_size_frame(b: Path) -> None:
    from sunlit.io.images import write_png

    write_png(b / "frames" / "0001.png", np.zeros((240, 330, 3), np.uint8))


def _video_count(b: Path) -> None:
    _write_video(b / "clip.mp4", 3)
    edit_toml(b, 'images = "frames/*.png"\ntimestamps = "frames.csv"',
              'video = "clip.mp4"\nstart = "2005-05-27T13:00:00+02:00"\ninterval_s = 20.0\ncount = 10')


CASES = {
    # name: (how to break the bundle, file named, key named)
    "missing file": (lambda b: edit_toml(b, 'mesh = "geometry.ply"', 'mesh = "nowhere.ply"'),
                     "scene.toml", "geometry.mesh"),
    "unknown key": (lambda b: edit_toml(b, "fov_deg = 62.0", "fov_deg = 62.0\nfocal = 3.0"),
                    "scene.toml", "camera.focal"),
    "wrong type": (lambda b: edit_toml(b, "width = 320", 'width = "320"'), "scene.toml", "camera.width"),
    "naive time without timezone": (_naive_time, "scene.toml", "envmap.captured_at"),
    "NaN in the HDR map": (_nan_envmap, "envmap.exr", "envmap.image"),
    "image size differs from camera": (_wrong_size_frame, "0001.png", "frames.images"),
    "empty mesh": (_empty_mesh, "empty.obj", "geometry.mesh"),
    "latitude out of range": (lambda b: edit_toml(b, "latitude = 57.0488", "latitude = 97.0"),
                              "scene.toml", "site.latitude"),
    "timestamps CSV names a missing image": (_missing_image_in_csv, "frames.csv", "frames.timestamps"),
    "count larger than the video": (_video_count, "scene.toml", "frames.count"),
    "estimation option out of range": (
        lambda b: edit_toml(b, "[truth]", "[estimation]\nfilter_strength = 1.0\n\n[truth]"),
        "scene.toml", "estimation.filter_strength"),
    "unknown prepare option": (lambda b: edit_toml(b, "[truth]", "[prepare]\nrays = 16\n\n[truth]"),
                               "scene.toml", "prepare.rays"),
    "unknown tone curve": (lambda b: edit_toml(b, 'transfer = "srgb"', 'transfer = "log-c"'),
                           "scene.toml", "camera.transfer"),
    # the first hour of a new user (issue #12): each was a traceback or several lines
    "a Latin-1 byte in scene.toml": (_latin1_comment, "scene.toml", "not UTF-8"),
    "a truncated EXR": (_truncated_envmap, "envmap.exr", "envmap.image"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_a_clear_error(case, bundle_copy):
    breaker, file_named, key_named = CASES[case]
    breaker(bundle_copy)
    with pytest.raises(InputError) as info:
        load_scene(bundle_copy)
    assert key_named in str(info.value) and file_named in str(info.value)
    result = run_prepare(bundle_copy)
    assert result.returncode == 2, result.stderr
    lines = [ln for ln in result.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert file_named in lines[0] and key_named in lines[0], lines[0]
    # nothing was computed or written
    assert not (bundle_copy / ".sunlit").exists()


def test_inf_in_the_hdr_map_and_a_non_2_to_1_panorama(bundle_copy):
    img = read_hdr(bundle_copy / "envmap.exr")
    img[0, 0, 0] = np.inf
    write_exr(bundle_copy / "envmap.exr", img)
    with pytest.raises(InputError, match=r"envmap\.exr: envmap\.image: .*NaN/Inf"):
        load_scene(bundle_copy)
    write_exr(bundle_copy / "envmap.exr", np.ones((10, 30, 3), np.float32))
    with pytest.raises(InputError, match="2:1"):
        load_scene(bundle_copy)


def test_fov_and_intrinsics_together_are_an_error(bundle_copy):
    edit_toml(bundle_copy, "fov_deg = 62.0", "fov_deg = 62.0\nfx = 300.0\nfy = 300.0\ncx = 160.0\ncy = 120.0")
    with pytest.raises(InputError, match="camera.fov_deg: give fov_deg or fx"):
        load_scene(bundle_copy)


def test_a_video_bundle_loads_with_times_from_start_and_interval(bundle_copy):
    _video_count(bundle_copy)
    edit_toml(bundle_copy, "count = 10", "count = 2")
    scene = load_scene(bundle_copy)
    assert len(scene.frames.frames) == 2 and scene.frames.video.name == "clip.mp4"
    assert (scene.frames.frames[1].time - scene.frames.frames[0].time).total_seconds() == 20.0


def test_one_rotation_angle_is_an_error_that_says_the_convention(bundle_copy):
    """``rotation_deg = 20`` most likely means a turn about the vertical: the message says how to write it."""
    edit_toml(bundle_copy, "rotation_deg = [0.0, 0.0, 20.0]", "rotation_deg = 20")
    with pytest.raises(InputError, match=r"objects\[0\]\.rotation_deg: .*x, then y, then z.*got 20: a turn about "
                       r"the vertical is \[0, 0, 20\] \(a positive angle turns the object counter-clockwise seen "
                       r"from above"):
        load_scene(bundle_copy)


def test_unknown_section_and_missing_section(bundle_copy):
    text = (bundle_copy / "scene.toml").read_text()
    (bundle_copy / "scene.toml").write_text(text + "\n[lighting]\nx = 1\n")
    with pytest.raises(InputError, match="lighting: unknown key"):
        load_scene(bundle_copy)
    (bundle_copy / "scene.toml").write_text(re.sub(r"\[camera\].*?\n\n", "", text, flags=re.S))
    with pytest.raises(InputError, match="camera: missing required section"):
        load_scene(bundle_copy)


def test_the_scene_templates_load(courtyard, tmp_path):
    """examples/templates: the stills template as it is, the video one beside a clip of the right size;
    every commented-out key, uncommented, is a key sunlit accepts."""
    import re

    templates = courtyard.parent / "templates"
    stills = load_scene(templates / "stills.toml")
    assert len(stills.frames.frames) == 36 and stills.objects[0].scale == 1.0
    text = (templates / "video.toml").read_text().replace('"../courtyard/', f'"{courtyard}/')
    (tmp_path / "video.toml").write_text(text)
    _write_video(tmp_path / "clip.mp4", 3)
    video = load_scene(tmp_path / "video.toml")
    assert len(video.frames.frames) == 3 and video.frames.video.name == "clip.mp4"
    # the optional keys shown commented out are real keys: uncommented, the file still loads
    lines = (templates / "stills.toml").read_text().replace('"../courtyard/', f'"{courtyard}/').splitlines()
    keys = re.compile(r"^# ([a-z_0-9]+) = ")
    out = []
    for line in lines:
        m = keys.match(line)
        if m and m.group(1) not in ("fx", "fy", "cx", "cy", "count", "file", "sun_irradiance"):
            line = line[2:]
        out.append(line)
    (tmp_path / "all.toml").write_text("\n".join(out).replace("# [probes]", "[probes]").replace("# [prepare]", "[prepare]")
                                      .replace("# [estimation]", "[estimation]"))
    everything = load_scene(tmp_path / "all.toml")
    assert everything.camera.camera.distortion[0] == 0.0 and everything.probes["spacing_m"] == 1.0
