"""`sunlit hdr`: brackets of the courtyard's Mitsuba panorama through a camera response sunlit is not told.

The brackets are made by ``tools/render_brackets.py`` from the path-traced
``envmap.exr`` (exposure, hand shake, sensor noise, a non-sRGB response,
8-bit, JPEG): the truth is the radiance they were made from.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from sunlit.hdr import make_hdr, merge_brackets, read_brackets
from sunlit.io.images import read_hdr
from sunlit.prepare.panorama import replace_sun
from sunlit.validate import InputError

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "render_brackets.py"


def brackets(courtyard: Path, out: Path, *args: str) -> tuple[list[Path], dict]:
    subprocess.run([sys.executable, str(TOOL), str(courtyard / "envmap.exr"), str(out), *args], check=True,
                   capture_output=True)
    truth = json.loads((out / "truth.json").read_text())
    return [out / s["file"] for s in truth["shots"]], truth


def median_error(estimate: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    """The median relative radiance error over ``where`` after the one best scale (the merge has no units)."""
    scale = np.median(truth[where] / estimate[where])
    return float(np.median(np.abs(estimate[where] * scale / truth[where] - 1.0)))


@pytest.fixture(scope="module")
def jpeg_brackets(courtyard, tmp_path_factory):
    """Five JPEG brackets, EV -4..+4 around the sky, a film-like response, hand-held (3 px)."""
    return brackets(courtyard, tmp_path_factory.mktemp("brackets"))


def test_five_jpeg_brackets_give_the_radiance_within_3_percent(jpeg_brackets, courtyard, tmp_path):
    files, truth = jpeg_brackets
    report = make_hdr(tmp_path / "pano.exr", files)
    merged = read_hdr(tmp_path / "pano.exr")
    radiance = read_hdr(courtyard / "envmap.exr")
    err = median_error(merged, radiance, np.broadcast_to(~np.load(files[0].parent / "clipped_truth.npy")[..., None],
                                                         merged.shape))
    assert err <= 0.03, f"median radiance error {100 * err:.2f} %"      # measured 1.58 %
    # each shot moved back by what the hand moved it (the middle one is the reference and did not move)
    for shot, rep in zip(truth["shots"], report["shots"]):
        assert np.allclose(rep["shift_px"], -np.asarray(shot["shift_px"]), atol=0.35), (shot, rep)
    assert report["reference"] == truth["shots"][2]["file"]


def test_the_response_is_not_assumed(jpeg_brackets, courtyard):
    """Merged as if the shots were sRGB, the same brackets are far off: the recovered curve is what fixes them."""
    files, _ = jpeg_brackets
    b = read_brackets(files)
    radiance = read_hdr(courtyard / "envmap.exr")
    srgb = b.codes.astype(np.float64) / 255.0
    srgb = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    naive = srgb[2] / b.exposures[2]                              # the middle shot alone, decoded as sRGB
    ok = (b.codes[2] > 10) & (b.codes[2] < 245)
    merged = merge_brackets(b).radiance
    assert median_error(merged, radiance, ok) < 0.5 * median_error(naive, radiance, ok)


def test_shots_in_any_order_and_exposures_given_or_from_exif(jpeg_brackets, tmp_path):
    files, truth = jpeg_brackets
    a = make_hdr(tmp_path / "a.exr", files)
    times = [s["exposure_s"] for s in truth["shots"]]
    order = [3, 0, 4, 2, 1]
    b = make_hdr(tmp_path / "b.exr", [files[i] for i in order], [times[i] for i in order])
    assert np.array_equal(read_hdr(tmp_path / "a.exr"), read_hdr(tmp_path / "b.exr"))
    assert [s["exposure_s"] for s in a["shots"]] == pytest.approx(sorted(times))
    assert b["reference"] == a["reference"]


def test_the_sun_clipped_in_every_shot_is_flagged_for_prepare(courtyard, tmp_path):
    """Brackets so bright that the panorama's sun clips even in the shortest shot: the merge cannot know its
    radiance, so it must hand prepare pixels that prepare's own clip rule takes as clipped, and no others."""
    files, truth = brackets(courtyard, tmp_path / "bright", "--sky-level", "1.5")
    truth_clipped = np.load(tmp_path / "bright" / "clipped_truth.npy")
    assert truth_clipped.sum() > 100
    report = make_hdr(tmp_path / "pano.exr", files)
    merged = read_hdr(tmp_path / "pano.exr")
    mask = cv2.imread(report["clipped_mask"], cv2.IMREAD_GRAYSCALE) > 0
    assert mask.sum() == report["clipped_pixels"]
    sky = np.zeros(merged.shape[:2], bool)
    sky[: merged.shape[0] // 2] = True
    _, _, clipped = replace_sun(merged, sky, np.array([0.0, 0.0, 1.0]))   # prepare's rule: >= 0.99 of the peak
    assert clipped[mask].all()
    assert (clipped & truth_clipped).sum() >= 0.95 * truth_clipped.sum()
    # nothing flagged that the shortest shot saw well: every flagged pixel within 20 % of its white
    # (measured: 0.85 at least, the sun's glow where JPEG ringing reaches white)
    radiance = read_hdr(courtyard / "envmap.exr")
    seen = (radiance * truth["shots"][0]["exposure_s"]).max(axis=-1)
    assert seen[mask].min() >= 0.8
    err = median_error(merged, radiance, np.broadcast_to(~mask[..., None], merged.shape))
    assert err <= 0.03


def test_a_gamma_camera_on_a_tripod_as_png(courtyard, tmp_path):
    """Four PNG shots two stops apart, EV -3, -1, +1, +3 (the sun clips in all of them), not aligned."""
    files, truth = brackets(courtyard, tmp_path / "png", "--camera", "gamma", "--format", "png", "--shake-px", "0",
                            "--ev=-3,-1,1,3")
    report = make_hdr(tmp_path / "pano.exr", files, align=False)
    merged = read_hdr(tmp_path / "pano.exr")
    assert truth["clipped_in_every_bracket"] > 0 and report["clipped_pixels"] > 0
    unclipped = np.broadcast_to((cv2.imread(report["clipped_mask"], cv2.IMREAD_GRAYSCALE) == 0)[..., None],
                                merged.shape)
    assert median_error(merged, read_hdr(courtyard / "envmap.exr"), unclipped) <= 0.02
    assert all(s["shift_px"] == [0.0, 0.0] for s in report["shots"])


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sunlit", "hdr", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_cli_prints_the_shots_and_writes_json(jpeg_brackets, tmp_path):
    files, _ = jpeg_brackets
    r = _cli(str(tmp_path / "out" / "pano.exr"), *map(str, files), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "from 5 shots" in r.stdout and "bracket_0.jpg" in r.stdout
    r = _cli(str(tmp_path / "pano.exr"), *map(str, files), "--json", cwd=tmp_path)
    record = json.loads(r.stdout)
    assert len(record["shots"]) == 5 and len(record["response"]["log_inverse"]) == 256


@pytest.fixture
def bad_inputs(tmp_path, jpeg_brackets):
    files, _ = jpeg_brackets
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(str(files[1]))[:100, :200])
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.zeros((256, 512, 3), np.uint16))
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(files[1].read_bytes()[:3000])
    noexif = tmp_path / "noexif.png"
    cv2.imwrite(str(noexif), cv2.imread(str(files[1])))
    return {"one": [str(files[0])], "same": [str(files[0]), str(files[0])],
            "size": [str(files[0]), str(small), "--exposures", "1,2"],
            "count": [str(files[0]), str(files[1]), "--exposures", "1,2,3"],
            "exposure": [str(files[0]), str(files[1]), "--exposures", "1,fast"],
            "zero": [str(files[0]), str(files[1]), "--exposures", "1,0"],
            "deep": [str(files[0]), str(deep), "--exposures", "1,2"],
            "cut": [str(files[0]), str(cut)],
            "noexif": [str(files[0]), str(noexif)],
            "missing": [str(files[0]), str(tmp_path / "nope.jpg")],
            "hdr": [str(files[0]), str(REPO / "examples" / "courtyard" / "envmap.exr")]}


NAMED = {"one": "two or more", "same": "same exposure", "size": "same size", "count": "3 exposure times for 2",
         "exposure": "--exposures", "zero": "not positive", "deep": "16-bit", "cut": "truncated",
         "noexif": "ExposureTime", "missing": "no such image", "hdr": "8-bit image"}


@pytest.mark.parametrize("case", sorted(NAMED))
def test_bad_brackets_are_one_line_exit_2(case, bad_inputs, tmp_path):
    r = _cli(str(tmp_path / "o.exr"), *bad_inputs[case], cwd=tmp_path)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2, (case, r.stdout, r.stderr)
    assert len(err) == 1 and NAMED[case] in err[0] and "Traceback" not in r.stderr, (case, r.stderr)
    assert not (tmp_path / "o.exr").exists()


def test_the_output_must_be_an_exr_file(jpeg_brackets, tmp_path):
    files, _ = jpeg_brackets
    with pytest.raises(InputError, match="OpenEXR"):
        make_hdr(tmp_path / "pano.png", files)
    (tmp_path / "dir.exr").mkdir()
    with pytest.raises(InputError, match="folder"):
        make_hdr(tmp_path / "dir.exr", files)
