"""Frame registration (sunlit.stabilize): sub-pixel shifts through gain changes, noise and JPEG."""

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


def _shifted(img, dx, dy):
    import cv2

    m = np.array([[1.0, 0.0, dx], [0.0, 1.0, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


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


def test_to_reference_and_back_keep_the_frame_where_nothing_changed(rng):
    ref = _texture(rng)
    frame = _shifted(ref, 1.25, 0.5)
    st = Stabilizer(ref)
    reg = st.register(frame)
    aligned = st.to_reference(frame, reg)                   # whole pixels: a quarter pixel off here
    inner = (slice(10, -10), slice(10, -10))
    whole = np.abs(aligned[inner] - ref[inner]).mean()
    box = (slice(60, 160), slice(100, 220))
    st.refine(aligned, frame, reg, box)                     # exact inside the box
    exact = np.abs(aligned[box] - ref[box]).mean()
    assert exact < 0.01 and exact < whole
    assert np.array_equal(aligned[:50], st.to_reference(frame, reg)[:50])
    aligned = st.to_reference(frame, reg)
    st.refine(aligned, frame, reg, (slice(0, 240), slice(0, 320)))
    # a composite that changes nothing gives the frame back exactly; a changed patch moves with the scene
    assert st.to_frame(frame, aligned, aligned, reg) is frame
    comp = aligned.copy()
    comp[100:120, 150:170] = 1.0
    out = st.to_frame(frame, comp, aligned, reg)
    assert np.array_equal(out[:50], frame[:50])
    rows, cols = np.nonzero(out[..., 0] > 0.99)
    assert abs(cols.mean() - (159.5 + 1.25)) < 0.3 and abs(rows.mean() - (109.5 + 0.5)) < 0.3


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
