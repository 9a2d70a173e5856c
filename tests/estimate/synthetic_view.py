"""A synthetic camera view for the estimator's parts: ground seen from above, the left third in a
cast shadow, its sky weight and n.l varying smoothly across the image, a known sky and sun. Reference values come from the construction (the
thesis model of SPEC §2 evaluated by hand here), not from sunlit's light model."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from sunlit.conventions import sun_vector
from sunlit.io.images import ToneCurve
from sunlit.lighting import LightTerms, SunState

H, W = 48, 72
PA = np.array([0.30, 0.34, 0.42])     # sky irradiance on open ground (camera units)
PD = np.array([2.4, 2.3, 2.0])        # sun irradiance on a surface facing it
SHADOW_COLS = W // 3                  # columns 0 .. SHADOW_COLS-1 lie in the shadow


def _view(rng):
    position = np.zeros((H, W, 3), np.float32)
    position[..., 0], position[..., 1] = np.meshgrid(np.arange(W) * 0.1, np.arange(H) * 0.1)
    normal = np.zeros((H, W, 3), np.float32)
    normal[..., 2] = 1.0
    depth = np.full((H, W), 10.0, np.float32)
    albedo = rng.uniform(0.25, 0.6, (H, W, 3)).astype(np.float32)
    return SimpleNamespace(position=position, normal=normal, depth=depth, albedo=albedo,
                           surface=np.isfinite(depth))


def _terms(sun_dir):
    visibility = np.ones((H, W), np.float32)
    visibility[:, :SHADOW_COLS] = 0.0
    s = visibility.ravel()
    ndl = max(float(sun_dir[2]), 0.0)
    rows, cols = np.mgrid[0:H, 0:W]
    # the sky weight falls towards a wall beyond the top rows (1 on open ground), and n.l varies
    # across the columns as on gently rolling ground: both classes then carry both unknowns
    sky = (0.6 + 0.4 * rows / (H - 1)).ravel()
    tilt = (0.8 + 0.2 * cols / (W - 1)).ravel()
    table = np.zeros((H * W, 12), np.float32)
    table[:, 0:3] = sky[:, None]                  # w per unit Pa
    table[:, 3:6] = (s * ndl * tilt)[:, None]     # s * n.l per unit Pd
    return LightTerms(table[:, 0:3], table[:, 3:6], s, np.asarray(sun_dir, float), None, None, table)


def make_synthetic(rng):
    """``view`` (ViewMaps-like), ``sun`` (a SunState), ``frame(pa, pd)`` -> 8-bit sRGB codes, ``tone``."""
    view = _view(rng)
    sun_dir = sun_vector(180.0, 40.0)
    sun = SunState(sun_dir, np.zeros((1, 3)), {"camera": _terms(sun_dir)})
    tone = ToneCurve("srgb")

    def frame(pa=PA, pd=PD):
        t = sun.camera
        irr = t.ambient.reshape(H, W, 3) * pa + t.direct.reshape(H, W, 3) * pd
        linear = view.albedo / np.pi * irr
        return (np.rint(tone.encode(linear) * 255.0) / 255.0).astype(np.float32)

    return SimpleNamespace(view=view, sun=sun, frame=frame, tone=tone, pa=PA, pd=PD)
