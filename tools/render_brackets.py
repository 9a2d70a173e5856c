"""Bracketed 8-bit shots of an HDR panorama, as a phone or a camera on a hand would take them.

The input is a linear HDR image (the courtyard's ``envmap.exr``, itself from
Mitsuba); the brackets are what a camera with a known, non-sRGB response
would have written at each exposure, so ``sunlit hdr`` can be checked
against the radiance it started from. Per bracket, in this order:

1. **exposure**: the radiance times ``t_k = t0 * 2^ev_k``; ``t0`` puts the
   sky's median at ``sky_level`` (linear, before the response), so the
   brackets are "around the sky";
2. **hand shake**: the image moved by a random translation, uniform in
   ``+-shake_px`` on each axis (sub-pixel, bilinear; the panorama wraps
   across its seam, its top and bottom rows are replicated); the middle
   bracket is not moved (``sunlit hdr`` writes its panorama in the middle
   shot's frame, so the result lines up with the input);
3. **sensor**: clipped at 1, Gaussian noise of ``noise`` (linear, relative
   to full scale), then the response ``camera`` (below) and 8-bit quantisation;
4. **JPEG** at ``jpeg_quality`` (Pillow, 4:2:0), with EXIF ``ExposureTime``
   (seconds) so ``sunlit hdr`` finds the exposures itself.

Responses (``--camera``):

- ``filmic``: ``y = (1 + c) x^p / (1 + c x^p)``, ``p = 0.42``, ``c = 0.6``, a
  gamma-like toe and a soft shoulder, as phones' tone curves have;
- ``gamma``: ``y = x^(1/1.8)``;
- ``srgb``: the sRGB curve.

``truth.json`` records the exposures, the shifts, the response and which
pixels of the input are clipped in every bracket.

    python tools/render_brackets.py examples/courtyard/envmap.exr /tmp/brackets
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from sunlit.io.images import ToneCurve, read_hdr  # noqa: E402


def response(name: str, x: np.ndarray) -> np.ndarray:
    """Code values in [0, 1] of linear values in [0, 1] through the named camera response."""
    x = np.clip(x, 0.0, 1.0)
    if name == "filmic":
        p, c = 0.42, 0.6
        xp = x ** p
        return (1.0 + c) * xp / (1.0 + c * xp)
    if name in ("gamma", "srgb"):                  # the curves as sunlit defines them (io.images.ToneCurve)
        return ToneCurve("gamma", 1.8).encode(x) if name == "gamma" else ToneCurve("srgb").encode(x)
    raise ValueError(f"unknown camera response {name!r}")


def shift(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` moved by (dx, dy) pixels: bilinear, wrapping across the seam, top and bottom replicated."""
    h, w = img.shape[:2]
    x = (np.arange(w) - dx) % w
    y = np.clip(np.arange(h) - dy, 0, h - 1)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    fx = (x - x0)[None, :, None]
    fy = (y - y0)[:, None, None]
    x1 = (x0 + 1) % w
    y1 = np.minimum(y0 + 1, h - 1)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bottom = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def sky_median(radiance: np.ndarray) -> float:
    """The median luminance of the panorama's upper half (its sky, near enough)."""
    lum = radiance[: radiance.shape[0] // 2] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    return float(np.median(lum))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("panorama", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--ev", default="-4,-2,0,2,4", help="exposure steps in stops (default -4,-2,0,2,4)")
    ap.add_argument("--sky-level", type=float, default=0.18, help="the sky's median at EV 0, linear")
    ap.add_argument("--camera", default="filmic", choices=("filmic", "gamma", "srgb"))
    ap.add_argument("--shake-px", type=float, default=3.0)
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--format", default="jpg", choices=("jpg", "png"))
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    from PIL import Image

    radiance = read_hdr(a.panorama)
    evs = [float(e) for e in a.ev.split(",")]
    t0 = a.sky_level / sky_median(radiance)
    rng = np.random.default_rng(a.seed)
    a.out.mkdir(parents=True, exist_ok=True)
    shots = []
    for k, ev in enumerate(evs):
        t = t0 * 2.0 ** ev
        dx, dy = (0.0, 0.0) if k == len(evs) // 2 else tuple(float(v) for v in rng.uniform(-a.shake_px, a.shake_px, 2))
        lin = np.clip(shift(radiance, dx, dy) * t, 0.0, 1.0)
        lin = np.clip(lin + rng.normal(0.0, a.noise, lin.shape), 0.0, 1.0)
        codes = np.round(response(a.camera, lin) * 255.0).astype(np.uint8)
        name = f"bracket_{k}.{a.format}"
        im = Image.fromarray(codes)
        exif = Image.Exif()
        exif[0x0110] = f"render_brackets {a.camera}"   # Model (Pillow writes no EXIF whose first IFD is empty)
        exif.get_ifd(0x8769)[0x829A] = t           # Exif IFD: ExposureTime, seconds
        if a.format == "jpg":
            im.save(a.out / name, quality=a.jpeg_quality, subsampling=2, exif=exif)
        else:
            im.save(a.out / name, exif=exif)
        shots.append({"file": name, "ev": ev, "exposure_s": t, "shift_px": [dx, dy]})
    clipped = (radiance * (t0 * 2.0 ** min(evs))).max(axis=-1) >= 1.0
    np.save(a.out / "clipped_truth.npy", clipped)
    (a.out / "truth.json").write_text(json.dumps({
        "panorama": str(a.panorama), "camera": a.camera, "shots": shots, "noise": a.noise,
        "jpeg_quality": a.jpeg_quality if a.format == "jpg" else None, "sky_level": a.sky_level,
        "clipped_in_every_bracket": int(clipped.sum())}, indent=1) + "\n")
    print(f"{len(shots)} brackets in {a.out} (t0 = {t0:.4g} s, {int(clipped.sum())} pixels clipped in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
