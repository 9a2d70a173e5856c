"""Frame registration (sunlit.stabilize): sub-pixel shifts through gain changes, noise and JPEG."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from sunlit.stabilize import Registration, Stabilizer, structure

REPO = Path(__file__).resolve().parents[1]


def _texture(rng, h=240, w=320):
    """A smooth random texture with a few hard edges, code values in [0.1, 0.9]."""
    import cv2

    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    base = (base - base.min()) / (base.max() - base.min())
    base[:, w // 3] += 0.5
    base[h // 2:, :] *= 0.6
    img = np.clip(0.1 + 0.8 * base / base.max(), 0, 1)
    return np.repeat(img[..., None], 3, axis=-1).astype(np.float32)


def _shifted(img, dx, dy, roll_deg=0.0):
    """``img``'s content moved by (dx, dy) and turned by ``roll_deg`` about the centre (clockwise on
    screen), built here with OpenCV's own rotation (a convention apart from the stabiliser's)."""
    import cv2

    h, w = img.shape[:2]
    m = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), -roll_deg, 1.0)
    m[:, 2] += (dx, dy)
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def _corner_error(reg, dx, dy, roll_deg, w=320, h=240):
    """The largest distance, over the image's corners and centre, between where the registration puts
    a reference pixel and where the true motion does."""
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    pts = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], centre], float)
    true = (pts - centre) @ np.array([[c, -s], [s, c]]).T + centre + [dx, dy]
    got = np.column_stack([pts, np.ones(len(pts))]) @ reg.affine().T
    return float(np.max(np.linalg.norm(got - true, axis=1)))


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (1.3, -0.4), (-2.6, 1.75)])
def test_a_known_sub_pixel_shift_is_recovered_through_a_gain_and_noise(rng, dx, dy):
    ref = _texture(rng)
    frame = np.clip(_shifted(ref, dx, dy) * 0.7 + rng.normal(0, 2 / 255, ref.shape), 0, 1).astype(np.float32)
    reg = Stabilizer(ref).register(frame)
    assert isinstance(reg, Registration) and reg.shift.shape == (2,)
    np.testing.assert_allclose(reg.shift, [dx, dy], atol=0.1)
    assert reg.response > 0.1


def test_a_larger_frame_is_registered_at_a_reduced_working_size(rng):
    import cv2

    ref = cv2.resize(_texture(rng), (640, 480), interpolation=cv2.INTER_LINEAR)
    st = Stabilizer(ref)
    assert st.factor == 2 and st.reference.shape == (240, 320)
    np.testing.assert_allclose(st.register(_shifted(ref, 1.5, -1.0)).shift, [1.5, -1.0], atol=0.2)


def test_to_reference_takes_the_nearest_pixels_and_layers_move_with_the_scene(rng):
    ref = _texture(rng)
    frame = _shifted(ref, 1.25, 0.25)
    st = Stabilizer(ref)
    reg = st.register(frame)
    aligned = st.to_reference(frame, reg)                   # whole pixels: a quarter pixel off here
    inner = (slice(10, -10), slice(10, -10))
    assert np.abs(aligned[inner] - ref[inner]).mean() < np.abs(frame[inner] - ref[inner]).mean() / 2
    np.testing.assert_array_equal(aligned[10:-10, 10:-10], frame[10:-10, 11:-9])
    # a layer drawn in the reference view lands where the scene moved, sub-pixel
    box = (slice(60, 160), slice(100, 220))
    layer = np.zeros((100, 120, 1), np.float32)
    layer[40:60, 50:70] = 1.0                               # reference pixels (150..169, 100..119)
    moved = st.from_reference(layer, reg, box)
    rows, cols = np.mgrid[60:160, 100:220]
    centroid = np.array([(moved * cols).sum(), (moved * rows).sum()]) / moved.sum()
    np.testing.assert_allclose(centroid, [159.5 + 1.25, 109.5 + 0.25], atol=0.1)


@pytest.mark.parametrize("dx, dy, roll", [(0.0, 0.0, 0.4), (1.3, -0.4, -0.3), (-2.6, 1.75, 0.6)])
def test_a_known_roll_and_shift_are_recovered_through_a_gain_and_noise(rng, dx, dy, roll):
    """A roll of 0.6 deg moves the corners of a 320x240 frame by 1.5 px: a shift alone leaves that."""
    ref = _texture(rng)
    frame = np.clip(_shifted(ref, dx, dy, roll) * 0.7 + rng.normal(0, 2 / 255, ref.shape), 0, 1).astype(np.float32)
    reg = Stabilizer(ref).register(frame)
    assert abs(reg.roll_deg - roll) < 0.03
    assert _corner_error(reg, dx, dy, roll) < 0.2
    assert _corner_error(Registration(reg.shift, reg.response), dx, dy, roll) > 0.5 * abs(roll) * 2.5


def test_a_tile_that_disagrees_is_left_out(rng):
    """A car over a corner of the frame moves with it in no way: the other tiles fix the motion."""
    ref = _texture(rng)
    frame = _shifted(ref, 1.0, -0.5, 0.3)
    car = _shifted(ref, -5.0, 3.0)                        # the corner's content moved otherwise
    frame[:100, :130] = car[:100, :130]
    reg = Stabilizer(ref).register(frame)
    assert _corner_error(reg, 1.0, -0.5, 0.3) < 0.3


def test_a_rolled_frame_goes_into_the_reference_view_and_its_layers_back(rng):
    ref = _texture(rng)
    frame = _shifted(ref, 0.75, -0.5, 0.5)
    st = Stabilizer(ref)
    reg = st.register(frame)
    inner = (slice(12, -12), slice(12, -12))
    aligned = st.to_reference(frame, reg)                 # nearest pixels: within half a pixel everywhere
    assert np.abs(aligned[inner] - ref[inner]).mean() < np.abs(frame[inner] - ref[inner]).mean() / 2
    box = st.box(None, reg)
    layer = np.zeros((240, 320, 1), np.float32)
    layer[20:40, 20:40] = 1.0                             # a patch near a corner: the roll moves it most
    moved = st.from_reference(layer, reg, box)
    rows, cols = np.mgrid[:240, :320]
    centroid = np.array([(moved * cols).sum(), (moved * rows).sum()]) / moved.sum()
    where = reg.affine() @ np.array([29.5, 29.5, 1.0])      # where the patch's centre is in the frame
    true = _shifted(layer[..., 0], 0.75, -0.5, 0.5)
    true_centroid = np.array([(true * cols).sum(), (true * rows).sum()]) / true.sum()
    assert np.linalg.norm(centroid - where) < 0.05 and np.linalg.norm(centroid - true_centroid) < 0.2


def test_anchored_to_the_model_the_first_frame_is_as_shaken_as_it_is(rng):
    """The model's picture of each frame (here: the view itself, under another gain and blurred, as the
    panorama's albedo is): a first frame 1.2 px and 0.25 deg off it is registered as such, the view
    itself as no motion, and every frame against the view, not the first frame."""
    import cv2

    view = _texture(rng)
    picture = cv2.GaussianBlur(view * 0.6 + 0.2, (0, 0), 0.8)
    motions = rng.uniform(-1, 1, (8, 3)) * [1.5, 1.5, 0.3]
    motions[0] = [1.2, -0.4, 0.25]
    frames = [_shifted(view, dx, dy, r) for dx, dy, r in motions]
    st = Stabilizer(frames[0])
    first = st.anchor_to_model([(f, picture) for f in frames])
    assert _corner_error(first, 1.2, -0.4, 0.25) < 0.15
    assert _corner_error(st.register(view), 0.0, 0.0, 0.0) < 0.15
    assert _corner_error(st.register(frames[5]), *motions[5]) < 0.15


def test_structure_ignores_a_gain(rng):
    img = _texture(rng)
    np.testing.assert_allclose(structure(img * 0.5), structure(img), atol=2e-2)


@pytest.fixture(scope="module")
def harsh(tmp_path_factory, courtyard):
    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    out = tmp_path_factory.mktemp("harsh") / "bundle"
    degrade_fixture.degrade(courtyard, out, degrade_fixture.PRESETS["harsh"], seed=0)
    return out


def test_the_degraded_courtyard_registers_to_its_first_frame(harsh):
    """JPEG 50, 3 levels of noise, white balance and exposure per frame, 2 px shake; a cloud passes,
    a car crosses, the shadows move for two hours: every frame within 0.5 px of its true shake."""
    from sunlit.io.images import read_ldr_codes

    truth = json.loads((harsh / "truth.json").read_text())["frames"]
    frames = [read_ldr_codes(harsh / t["file"]) for t in truth]
    st = Stabilizer(frames[0])
    s0 = np.array(truth[0]["degrade"]["shift_px"])
    err = np.array([np.linalg.norm(st.register(c).shift - (np.array(t["degrade"]["shift_px"]) - s0))
                    for c, t in zip(frames, truth)])
    print(f"registration error over {len(err)} harsh frames: median {np.median(err):.3f} px, max {err.max():.3f} px")
    assert np.median(err) < 0.25 and err.max() < 0.5


def _motion(shift, roll_deg, w, h):
    """The 3x3 matrix of a degrade record's motion (content moved by ``shift``, turned about the centre)."""
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    rot = np.array([[c, -s], [s, c]])
    m = np.eye(3)
    m[:2, :2], m[:2, 2] = rot, centre + np.asarray(shift) - rot @ centre
    return m


def test_the_shaken_plaza_registers_to_its_first_frame_with_its_roll(tmp_path):
    """Another site and camera (examples/plaza), 2 px of shake and +-0.3 deg of roll per frame, the
    shadows moving for two hours: every frame's corners within 0.35 px of where its true motion
    puts them (a shift alone leaves up to 1.0 px there)."""
    from sunlit.io.images import read_ldr_codes

    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    out = tmp_path / "shaken"
    degrade_fixture.degrade(REPO / "examples" / "plaza", out, degrade_fixture.PRESETS["shake"], seed=0)
    truth = json.loads((out / "truth.json").read_text())["frames"]
    frames = [read_ldr_codes(out / t["file"]) for t in truth]
    h, w = frames[0].shape[:2]
    st = Stabilizer(frames[0])
    first = np.linalg.inv(_motion(truth[0]["degrade"]["shift_px"], truth[0]["degrade"]["roll_deg"], w, h))
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    err, shift_only = [], []
    for codes, t in zip(frames, truth):
        true = (_motion(t["degrade"]["shift_px"], t["degrade"]["roll_deg"], w, h) @ first @ corners.T).T[:, :2]
        reg = st.register(codes)
        err.append(np.linalg.norm(corners @ reg.affine().T - true, axis=1).max())
        shift_only.append(np.linalg.norm(corners[:, :2] + reg.shift - true, axis=1).max())
    err = np.array(err)
    print(f"shaken plaza, corners: median {np.median(err):.3f} px, max {err.max():.3f} px "
          f"(the shift alone: max {max(shift_only):.2f} px)")
    assert np.median(err) < 0.2 and err.max() < 0.35


def test_the_shaken_plaza_is_registered_against_its_model_not_its_first_frame(tmp_path):
    """With the prepared site (``make_stabilizer`` with the light), every frame's motion against the
    model's view, i.e. against the surveyed pose the frames were shaken from: within 0.2 px at the
    corners (median). The first frame alone, 0.25 deg off that view, leaves 0.7 px there."""
    from sunlit.io.images import read_ldr_codes
    from sunlit.pipeline import Runner, make_stabilizer
    from sunlit.scene import load_scene

    sys.path.insert(0, str(REPO / "tools"))
    import degrade_fixture

    out = tmp_path / "shaken"
    degrade_fixture.degrade(REPO / "examples" / "plaza", out, degrade_fixture.PRESETS["shake"], seed=0)
    scene = load_scene(out)
    runner = Runner(scene, composite=False, progress=False, cache_dir=tmp_path / "cache")
    st = make_stabilizer(dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, stabilize=True)),
                         runner.prep, runner.light)
    truth = json.loads((out / "truth.json").read_text())["frames"]
    h, w = st.shape
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    err, unanchored = [], []
    first = Stabilizer(read_ldr_codes(out / truth[0]["file"]))
    for t in truth:
        codes = read_ldr_codes(out / t["file"])
        true = (_motion(t["degrade"]["shift_px"], t["degrade"]["roll_deg"], w, h) @ corners.T).T[:, :2]
        err.append(np.linalg.norm(corners @ st.register(codes).affine().T - true, axis=1).max())
        unanchored.append(np.linalg.norm(corners @ first.register(codes).affine().T - true, axis=1).max())
    print(f"shaken plaza against the model: median {np.median(err):.3f} px, max {max(err):.3f} px "
          f"(against the first frame: median {np.median(unanchored):.3f} px)")
    assert np.median(err) < 0.2 and np.median(unanchored) > 0.4
