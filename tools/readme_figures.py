"""The README's pictures of issue #18 (a user's own site), made from the committed plaza fixture.

    python tools/readme_figures.py panorama docs/panorama_checks.png
    python tools/readme_figures.py refinement docs/refinement.png

``panorama``: the plaza's panorama as given and broken the ways exports break it (mirrored, upside
down, re-shaped, turned with its heading unset, taken 3 m from ``[envmap] position``), each with the
model's skyline from ``[envmap] position`` at the stated heading drawn over it in red, and what
``prepare``'s panorama check says (a few seconds).

``refinement``: a user's calibration of the plaza (the true pose turned by 0.3 deg and moved by
0.15 m, as ``tests/test_pose.py`` makes it), composited without and with ``[camera] refine_pose``
beside the path-traced truth, around the statue, with each frame's PSNR over the changed region
(two ``sunlit eval`` runs, about two minutes).
"""

from __future__ import annotations

import argparse
import copy
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PLAZA = REPO / "examples" / "plaza"
RED = (230, 40, 40)


def _label(image: np.ndarray, lines: list[str]) -> np.ndarray:
    """``image`` (uint8 RGB) with a white band of text lines under it."""
    import cv2

    band = np.full((16 * len(lines) + 6, image.shape[1], 3), 255, np.uint8)
    for k, line in enumerate(lines):
        cv2.putText(band, line, (4, 16 * k + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([image, band], axis=0)


def _tone(radiance: np.ndarray) -> np.ndarray:
    """An HDR image as sRGB uint8, exposed on its median."""
    scaled = radiance / (4.0 * float(np.median(radiance)) + 1e-9)
    srgb = np.where(scaled <= 0.0031308, 12.92 * scaled, 1.055 * np.clip(scaled, 0, None) ** (1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255).astype(np.uint8)


def _pad(images: list[np.ndarray]) -> list[np.ndarray]:
    width = max(i.shape[1] for i in images)
    return [np.pad(i, ((0, 0), (0, width - i.shape[1]), (0, 0)), constant_values=255) for i in images]


def panorama_figure(out: Path) -> None:
    """What each panorama check catches, on the plaza."""
    from PIL import Image

    from sunlit.geometry import RayCaster
    from sunlit.prepare.panorama_check import WORKING_HEIGHT, _at_most, check_panorama, model_skyline
    from sunlit.scene import load_scene
    from sunlit.validate import InputError

    scene = load_scene(PLAZA)
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces)
    radiance = _at_most(scene.envmap.radiance, WORKING_HEIGHT)
    h, w = radiance.shape[:2]
    half = radiance[::2, ::2]
    cases = [
        ("as given", radiance, {}),
        ("mirrored left-right", radiance[:, ::-1], {}),
        ("upside down", radiance[::-1], {}),
        ("re-shaped: two half-size copies", np.concatenate([np.concatenate([half, half], axis=1)] * 2, axis=0), {}),
        ("turned 90 deg, heading_deg left out", np.roll(radiance, w // 4, axis=1), {"unset": True}),
        ("taken 3 m east of [envmap] position", None, {"east_m": 3.0}),
    ]
    tiles = []
    for name, image, how in cases:
        env = scene.envmap
        raw = copy.deepcopy(scene.raw)
        position = env.position
        if "east_m" in how:                     # the panorama as it is, the stated position moved
            image, position = radiance, env.position + np.array([-how["east_m"], 0.0, 0.0])
            raw["envmap"]["position"] = position.tolist()
        heading = env.heading_deg
        if how.get("unset"):
            raw["envmap"].pop("heading_deg", None)
            heading = 0.0
        case = replace(scene, envmap=replace(env, radiance=image, position=position, heading_deg=heading), raw=raw)
        try:
            record = check_panorama(case, caster)
            verdict = [f"prepares: skyline score {record['skyline_score']:.2f} (0.5 is no fit)", ""]
        except InputError as err:
            verdict = [f"exit 2 naming {err.key}", _short(err.message)]
        sky = model_skyline(caster, position, h)
        k = int(round(heading / 360.0 * w)) % w
        sky = np.roll(sky, -k, axis=1)
        edge = np.zeros(sky.shape, bool)
        edge[1:] |= sky[1:] != sky[:-1]
        edge[:, 1:] |= sky[:, 1:] != sky[:, :-1]
        picture = _tone(image[:h, :w] if image.shape[0] >= h else np.resize(image, (h, w, 3)))
        picture[edge] = RED
        tiles.append(_label(picture, [name] + verdict))
    tiles = _pad(tiles)
    gap = np.full((tiles[0].shape[0], 8, 3), 255, np.uint8)
    rows = [np.concatenate([tiles[k], gap, tiles[k + 1]], axis=1) for k in range(0, len(tiles), 2)]
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    print(f"written {out}")


def _short(text: str, width: int = 78) -> str:
    """The first clause of an error's message, cut to ``width`` characters."""
    body = text.split(" (score")[0].split("; ")[0].split(": the model")[0].replace("the panorama's skyline ", "")
    return body if len(body) <= width else body[:width - 3] + "..."


def refinement_figure(out: Path, frames: tuple[int, ...] = (8, 20, 32)) -> None:
    """A user's calibration of the plaza composited without and with refine_pose, beside the truth."""
    from PIL import Image
    from scipy.spatial.transform import Rotation

    from sunlit.evaluate import run_eval
    from sunlit.scene import load_scene

    sys.path.insert(0, str(REPO / "tools"))
    from degrade_fixture import _set_camera_key

    with tempfile.TemporaryDirectory(prefix="sunlit-figure-") as tmp:
        bundle = Path(tmp) / "plaza"
        shutil.copytree(PLAZA, bundle, ignore=shutil.ignore_patterns(".sunlit"))
        true = load_scene(bundle).camera.camera
        rng = np.random.default_rng(5)                      # tests/test_pose.py's calibration
        axis, step = rng.normal(size=3), rng.normal(size=3)
        turn = Rotation.from_rotvec(np.radians(0.3) * axis / np.linalg.norm(axis)).as_matrix()
        rotation = turn @ true.rotation
        position = true.position + 0.15 * step / np.linalg.norm(step)
        toml = (bundle / "scene.toml").read_text()
        toml = _set_camera_key(toml, "position", str([round(float(x), 6) for x in position]))
        toml = _set_camera_key(toml, "look_at", str([round(float(x), 6) for x in position + 10.0 * rotation[:, 2]]))
        toml = _set_camera_key(toml, "up", str([round(float(x), 6) for x in -rotation[:, 1]]))
        runs = {}
        for flag in ("false", "true"):
            text = toml.replace('transfer = "srgb"', f'transfer = "srgb"\nrefine_pose = {flag}')
            (bundle / "scene.toml").write_text(text)
            shutil.rmtree(bundle / ".sunlit", ignore_errors=True)
            result = run_eval(load_scene(bundle), Path(tmp) / f"out_{flag}", progress=False)
            runs[flag] = (Path(tmp) / f"out_{flag}" / "composite", result["composite"])
            print(f"refine_pose = {flag}: median {result['composite']['median']['sunlit']['psnr_region']:.2f} dB")
        columns = []
        for i in frames:
            crops = []
            for flag, title in (("false", "the user's calibration"), ("true", "refine_pose = true")):
                folder, comp = runs[flag]
                psnr = comp["per_frame"][i]["sunlit"]["psnr_region"]
                crops.append(_label(_crop(np.asarray(Image.open(folder / f"{i:04d}.png").convert("RGB"))),
                                    [f"{title}, frame {i}", f"{psnr:.1f} dB (median {comp['median']['sunlit']['psnr_region']:.1f})"]))
            truth = np.asarray(Image.open(bundle / "truth" / "composite" / f"{i:04d}.png").convert("RGB"))
            crops.append(_label(_crop(truth), [f"path-traced truth, frame {i}", ""]))
            columns.append(np.concatenate(crops, axis=0))
        Image.fromarray(np.concatenate(columns, axis=1)).save(out)
    print(f"written {out}")


def _crop(image: np.ndarray, box=(slice(118, 198), slice(96, 176)), scale: int = 3) -> np.ndarray:
    """The statue and its shadow (the plaza's camera), enlarged by whole pixels."""
    part = image[box]
    return np.kron(part, np.ones((scale, scale, 1), np.uint8))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("figure", choices=("panorama", "refinement"))
    ap.add_argument("out", type=Path)
    args = ap.parse_args(argv)
    {"panorama": panorama_figure, "refinement": refinement_figure}[args.figure](args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
