"""Turn a path-traced fixture bundle into what a real camera would have given.

The courtyard's frames are clean renders from exactly the pose in its
``scene.toml``. A real camera's are not. This tool copies a bundle and, per
frame, in this order:

1. **auto exposure and white balance**: the linear light times a per-frame
   gain, ``2^e`` with ``e`` uniform in ``+-exposure_stops``, and per-channel
   red and blue gains uniform in ``1 +- white_balance`` (green 1);
2. **wind shake**: a sub-pixel translation of the whole image, uniform in a
   disc of ``shake_px``, and a roll about its centre uniform in
   ``+-shake_roll_deg`` (bilinear, edges replicated);
3. **sensor noise**: Gaussian, ``noise_levels`` 8-bit levels, in code values;
4. **JPEG** at ``jpeg_quality`` with 4:2:0 chroma subsampling (Pillow).

The bundle's camera pose is then turned by ``pose_deg`` about a random axis
(the survey's error): the frames stay where the true camera saw them.

The ground truth follows: ``truth.json`` frames get ``direct`` and
``ambient`` times each frame's per-channel gain (camera units), and a
``degrade`` record per frame (gain, shift); ``camera_pose_true`` keeps the
pose the frames were rendered from. The truth composites get the same gain,
shift and noise realisation as their plain frame, and the decoded JPEG of the
plain frame where the object changes nothing: what a perfect compositor
would output from this input.

    python tools/degrade_fixture.py examples/courtyard /tmp/harsh --preset harsh

Presets (``--preset``; any setting can be overridden by its own flag):

| preset | jpeg_quality | noise_levels | white_balance | exposure_stops | shake_px | shake_roll_deg | pose_deg |
|---|---|---|---|---|---|---|---|
| mild  | 75 | 1.5 | 0.05 | 0.2 | 0.6 | 0 | 0.15 |
| harsh | 50 | 3.0 | 0.10 | 0.3 | 2.0 | 0 | 0.5 |
| shake | 95 | 0   | 0    | 0   | 2.0 | 0.3 | 0 |
| still | 95 | 0   | 0    | 0   | 0   | 0 | 0 |

``shake`` against ``still`` is what the shake alone costs (the same JPEG on both).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np

PRESETS = {
    "mild": dict(jpeg_quality=75, noise_levels=1.5, white_balance=0.05, exposure_stops=0.2, shake_px=0.6,
                 pose_deg=0.15),
    "harsh": dict(jpeg_quality=50, noise_levels=3.0, white_balance=0.10, exposure_stops=0.3, shake_px=2.0,
                  pose_deg=0.5),
    "shake": dict(jpeg_quality=95, noise_levels=0.0, white_balance=0.0, exposure_stops=0.0, shake_px=2.0,
                  shake_roll_deg=0.3, pose_deg=0.0),
    "still": dict(jpeg_quality=95, noise_levels=0.0, white_balance=0.0, exposure_stops=0.0, shake_px=0.0,
                  pose_deg=0.0),
}
for _preset in PRESETS.values():
    _preset.setdefault("shake_roll_deg", 0.0)


def _srgb_decode(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _srgb_encode(x):
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _read(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0


def _shift(image: np.ndarray, dx: float, dy: float, roll_deg: float = 0.0) -> np.ndarray:
    """The image content moved by (dx, dy) pixels and turned by ``roll_deg`` about its centre (clockwise
    on screen; bilinear, edges replicated)."""
    import cv2

    h, w = image.shape[:2]
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    rot = np.array([[c, -s], [s, c]])
    m = np.column_stack([rot, centre + [dx, dy] - rot @ centre])
    return cv2.warpAffine(image.astype(np.float32), m, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


def _jpeg(codes: np.ndarray, quality: int) -> tuple[bytes, np.ndarray]:
    """JPEG bytes (4:2:0) of 8-bit codes, and their decoded codes in [0, 1]."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(codes).save(buf, format="JPEG", quality=int(quality), subsampling=2)
    data = buf.getvalue()
    return data, np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.float64) / 255.0


def rotate_pose(position, look_at, up, angle_deg: float, rng) -> tuple[list[float], list[float]]:
    """``look_at`` and ``up`` turned by ``angle_deg`` about a random axis through ``position``."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    p, t, u = (np.asarray(v, dtype=np.float64) for v in (position, look_at, up))
    return (p + rot @ (t - p)).tolist(), (rot @ u).tolist()


def _set_camera_key(toml: str, key: str, value: str) -> str:
    head, sep, rest = toml.partition("[camera]\n")
    body, nxt, tail = rest.partition("\n[")
    body = re.sub(rf"^{key} = .*$", f"{key} = {value}", body, flags=re.M)
    return head + sep + body + nxt + tail


def degrade(src: Path, out: Path, settings: dict, seed: int = 0) -> dict:
    """Write the degraded copy of ``src`` to ``out``; returns what was done."""
    import tomllib

    from PIL import Image

    rng = np.random.default_rng(seed)
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(src, out, ignore=shutil.ignore_patterns(".sunlit", ".mitsuba"))
    truth_path = out / "truth.json"
    truth = json.loads(truth_path.read_text())
    scene = tomllib.loads((out / "scene.toml").read_text())
    rows = list(csv.DictReader((out / scene["frames"]["timestamps"]).open()))
    composites = truth.get("composites", [])
    new_rows, records = [], []
    for i, row in enumerate(rows):
        plain = _read(out / row["file"])
        stops = rng.uniform(-1, 1) * settings["exposure_stops"]
        wb = np.array([1.0 + rng.uniform(-1, 1) * settings["white_balance"], 1.0,
                       1.0 + rng.uniform(-1, 1) * settings["white_balance"]])
        gain = 2.0 ** stops * wb
        r, a = settings["shake_px"] * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
        dx, dy = r * np.cos(a), r * np.sin(a)
        # drawn only when asked for: the presets without a roll keep their noise realisations
        roll = rng.uniform(-1, 1) * settings["shake_roll_deg"] if settings["shake_roll_deg"] else 0.0
        noise = rng.normal(0.0, settings["noise_levels"] / 255.0, plain.shape)

        def camera(codes):                                   # steps 1-3, in 8-bit codes
            lin = _shift(_srgb_decode(codes) * gain, dx, dy, roll)
            return np.clip(np.rint((_srgb_encode(lin) + noise) * 255.0), 0, 255)

        plain_codes = camera(plain)
        data, decoded = _jpeg(plain_codes.astype(np.uint8), settings["jpeg_quality"])
        name = str(Path(row["file"]).with_suffix(".jpg"))
        (out / row["file"]).unlink()
        (out / name).write_bytes(data)
        new_rows.append({**row, "file": name})
        if i < len(composites):
            obj_codes = camera(_read(out / composites[i]))
            truth_codes = np.clip(np.rint(decoded * 255.0 + (obj_codes - plain_codes)), 0, 255).astype(np.uint8)
            Image.fromarray(truth_codes).save(out / composites[i])
        f = truth["frames"][i]
        f["file"] = name
        for key in ("direct", "ambient"):
            f[key] = (np.asarray(f[key]) * gain).tolist()
        f["degrade"] = {"gain": gain.tolist(), "exposure_stops": stops, "shift_px": [dx, dy], "roll_deg": roll}
        records.append(f["degrade"])
    with (out / scene["frames"]["timestamps"]).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(new_rows)
    toml = (out / "scene.toml").read_text()
    cam = scene["camera"]
    look_at, up = rotate_pose(cam["position"], cam["look_at"], cam.get("up", [0, 0, 1]), settings["pose_deg"], rng)
    toml = _set_camera_key(toml, "look_at", json.dumps([round(x, 6) for x in look_at]))
    toml = _set_camera_key(toml, "up", json.dumps([round(x, 6) for x in up]))
    toml = toml.replace('images = "frames/*.png"', 'images = "frames/*.jpg"')
    (out / "scene.toml").write_text(toml)
    truth["camera_pose_true"] = {"position": cam["position"], "look_at": cam["look_at"], "up": cam.get("up", [0, 0, 1])}
    truth["degrade"] = {"settings": settings, "seed": seed, "source": str(src)}
    truth_path.write_text(json.dumps(truth, indent=1) + "\n")
    return truth["degrade"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle", type=Path, help="a fixture bundle (frames as PNG stills with truth.json)")
    ap.add_argument("out", type=Path, help="degraded bundle folder to (re)create")
    ap.add_argument("--preset", choices=sorted(PRESETS), default="mild")
    ap.add_argument("--seed", type=int, default=0)
    for key, value in PRESETS["mild"].items():
        ap.add_argument(f"--{key.replace('_', '-')}", type=type(value), default=None)
    args = ap.parse_args(argv)
    settings = dict(PRESETS[args.preset])
    settings.update({k: getattr(args, k) for k in settings if getattr(args, k) is not None})
    done = degrade(args.bundle, args.out, settings, args.seed)
    print(f"degraded copy written to {args.out}: {json.dumps(done['settings'])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
