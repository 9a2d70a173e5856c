"""Image files: linear HDR (EXR, Radiance .hdr) and LDR with transfer functions.

HDR images are float32 linear RGB, shape (H, W, 3). LDR images are decoded to
linear float32 by their transfer function and encoded back the same way.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import OpenEXR
from numpy.typing import NDArray
from PIL import Image

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

from .atomic import atomic_path  # noqa: E402

HDR_SUFFIXES = (".exr", ".hdr", ".pic")
LDR_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def read_hdr(path: str | Path) -> NDArray[np.float32]:
    """Read a linear HDR image (OpenEXR or Radiance RGBE).

    Returns
    -------
    (H, W, 3) float32
        Linear RGB. A one-channel EXR (``Y``) is repeated into three channels.

    Raises
    ------
    ValueError
        When the file cannot be decoded or its suffix is not an HDR format.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".exr":
        return _read_exr(path)
    if suffix in (".hdr", ".pic"):
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"cannot decode Radiance HDR image {path}")
        return np.ascontiguousarray(img[..., ::-1], dtype=np.float32)
    raise ValueError(f"{path}: not an HDR image (expected {', '.join(HDR_SUFFIXES)})")


@contextlib.contextmanager
def _native_output(into: list[str]) -> Iterator[None]:
    """Hold what a C library writes to the process's stdout and stderr (fds 1, 2) and put its lines in
    ``into``: OpenEXR prints a line per damaged chunk, and a warning, before it raises."""
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:                          # a closed stdout or stderr: nothing to hold back
        yield
        return
    with tempfile.TemporaryFile() as held:
        os.dup2(held.fileno(), 1)
        os.dup2(held.fileno(), 2)
        try:
            yield
        finally:
            for fd, old in zip((1, 2), saved):
                os.dup2(old, fd)
                os.close(old)
            held.seek(0)
            into.extend(line for line in held.read().decode("utf-8", "replace").splitlines() if line.strip())


def _read_exr(path: Path) -> NDArray[np.float32]:
    said: list[str] = []
    try:
        with _native_output(said), OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = exr.parts[0].channels
            names = {name.split(".")[-1]: ch.pixels for name, ch in channels.items()}
    except Exception as exc:  # OpenEXR raises bare RuntimeError/OSError (or worse) after its own messages
        errors = [line for line in said if "EXR_ERR" in line] or said
        why = errors[-1].split(": ", 1)[-1] if errors else str(exc)
        raise ValueError(f"cannot decode the OpenEXR image (truncated or damaged? {why})") from None
    for line in said:                      # a file that decoded: its warnings, if any, go on as they were
        print(line, file=sys.stderr)
    if all(k in names for k in "RGB"):
        rgb = [names[k] for k in "RGB"]
    elif "Y" in names:
        rgb = [names["Y"]] * 3
    else:
        raise ValueError(f"{path}: EXR has channels {sorted(names)}, expected R,G,B or Y")
    return np.stack(rgb, axis=-1).astype(np.float32)


def read_exr_channels(path: str | Path) -> dict[str, NDArray[np.float32]]:
    """Every channel of an EXR by name, float32 (H, W). A multi-part file's channels are named
    ``PART.CHANNEL`` unless they already start with their part's name (as Blender's multilayer render
    writes them: ``ViewLayer.Combined.R`` in the part ``ViewLayer.Combined``)."""
    out: dict[str, NDArray[np.float32]] = {}
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        many = len(exr.parts) > 1
        for part in exr.parts:
            prefix = f"{part.name()}." if many else ""
            for n, c in part.channels.items():
                out[n if n.startswith(prefix) else prefix + n] = np.asarray(c.pixels, dtype=np.float32)
    return out


def write_exr(path: str | Path, image: NDArray, *, channels: str | list[str] | None = None,
              half: bool = False) -> None:
    """Write a float image as EXR, atomically.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float
        Written as float32 (or half with ``half=True``), ZIP compressed.
    channels : str or list of str, optional
        Channel names, one per character of a string or one per item of a list; default ``"Y"`` for one
        channel and ``"RGB"`` for three.
    """
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    names = channels or ("Y" if img.shape[-1] == 1 else "RGB"[: img.shape[-1]])
    dtype = np.float16 if half else np.float32
    data = {n: np.ascontiguousarray(img[..., i], dtype=dtype) for i, n in enumerate(names)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, data) as exr:
            exr.write(str(tmp))


# ---------------------------------------------------------------- transfer functions


@dataclass(frozen=True)
class ToneCurve:
    """A camera's tone curve (its LDR transfer function): code value in [0, 1] <-> linear.

    ``kind`` is ``"srgb"``, ``"linear"``, ``"gamma"`` (with ``gamma``) or
    ``"curve"`` (a camera response curve: ``curve[i]`` is the linear value of
    code value ``i / (len(curve) - 1)``, monotonically increasing).
    """

    kind: str
    gamma: float = 1.0
    curve: tuple[float, ...] = ()

    def decode(self, code: NDArray) -> NDArray[np.float32]:
        """Linear values from code values in [0, 1]."""
        c = np.asarray(code, dtype=np.float32)
        if self.kind == "srgb":
            return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)
        if self.kind == "linear":
            return c
        if self.kind == "gamma":
            return np.power(np.clip(c, 0.0, None), self.gamma).astype(np.float32)
        grid = np.linspace(0.0, 1.0, len(self.curve))
        return np.interp(c, grid, np.asarray(self.curve)).astype(np.float32)

    def encode(self, linear: NDArray) -> NDArray[np.float32]:
        """Code values in [0, 1] from linear values (clipped)."""
        x = np.clip(np.asarray(linear, dtype=np.float32), 0.0, None)
        if self.kind == "srgb":
            x = np.minimum(x, 1.0)
            out = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
        elif self.kind == "linear":
            out = x
        elif self.kind == "gamma":
            out = np.power(x, 1.0 / self.gamma)
        else:
            grid = np.linspace(0.0, 1.0, len(self.curve))
            out = np.interp(x, np.asarray(self.curve), grid)
        return np.clip(out, 0.0, 1.0).astype(np.float32)


LEVEL_TABLE_STEPS = 65536   # sqrt(linear) steps of encode_levels' table
LEVEL_TABLE_MISS = 0.002    # a curve whose table misses the exact level more often than this is not tabled


@functools.lru_cache(maxsize=8)
def _level_table(curve: ToneCurve) -> NDArray[np.uint8] | None:
    """The 8-bit level of ``(i / LEVEL_TABLE_STEPS)**2`` linear, for every ``i``: the square root spaces
    the steps about evenly in code value for a gamma near 2. Checked once against the exact levels at
    points between the steps, spread evenly and spread over nine decades of darks: None (no table) for
    a curve too steep in the darks for it (a gamma of 4 misses 8 % of dark values), whose levels are
    then computed exactly."""
    u = np.arange(LEVEL_TABLE_STEPS + 1, dtype=np.float64) / LEVEL_TABLE_STEPS
    table = to_levels(curve.encode((u * u).astype(np.float32)))
    probe = (np.arange(4 * LEVEL_TABLE_STEPS) + 0.37) / (4 * LEVEL_TABLE_STEPS)
    for x in ((probe * probe).astype(np.float32), np.power(10.0, -9.0 * probe).astype(np.float32)):  # even, dark
        exact = to_levels(curve.encode(x)).astype(np.int16)
        tabled = table[np.minimum((np.sqrt(x) * LEVEL_TABLE_STEPS + 0.5).astype(np.int64), LEVEL_TABLE_STEPS)]
        diff = np.abs(tabled.astype(np.int16) - exact)
        if diff.max() > 1 or (diff > 0).mean() > LEVEL_TABLE_MISS:
            return None
    return table


def encode_levels(curve: ToneCurve, linear: NDArray) -> NDArray[np.uint8]:
    """8-bit levels of linear values through ``curve``: ``to_levels(curve.encode(linear))``, by a table
    where the curve allows (:func:`_level_table`: sRGB, gammas up to about 2.4), in a few contiguous
    passes with no power per value. Off by one level only where the exact value lies very near a
    rounding boundary (0.08 % of values for sRGB); negative and NaN values give 0."""
    table = _level_table(curve)
    if table is None:
        return to_levels(curve.encode(np.nan_to_num(np.asarray(linear, np.float32), nan=0.0)))
    with np.errstate(invalid="ignore"):
        idx = np.sqrt(np.asarray(linear, np.float32))
        idx *= np.float32(LEVEL_TABLE_STEPS)
        idx += np.float32(0.5)
        np.minimum(idx, np.float32(LEVEL_TABLE_STEPS), out=idx)      # NaN stays NaN: level 0
        return np.take(table, idx.astype(np.int32), mode="clip")


def parse_tone_curve(spec: str, base: Path | None = None) -> ToneCurve:
    """Parse ``srgb``, ``linear``, ``gamma:<g>`` or a response-curve file name.

    A curve file is text with one linear value per line (or CSV whose last
    column is the linear value), one line per code value, increasing.

    Raises
    ------
    ValueError
        On an unknown spec, a bad gamma, or a curve that is not increasing.
    """
    s = spec.strip()
    if s == "srgb":
        return ToneCurve("srgb")
    if s == "linear":
        return ToneCurve("linear")
    if s.startswith("gamma:"):
        try:
            g = float(s.split(":", 1)[1])
        except ValueError as exc:
            raise ValueError(f"bad gamma in {spec!r}") from exc
        if not np.isfinite(g) or g <= 0:
            raise ValueError(f"gamma must be positive, got {spec!r}")
        return ToneCurve("gamma", gamma=g)
    path = (base / s) if base is not None else Path(s)
    if not path.is_file():
        raise ValueError(f"expected 'srgb', 'linear', 'gamma:<g>' or a response curve file, got {spec!r}")
    values = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values.append(float(line.replace(";", ",").split(",")[-1]))
        except ValueError:
            continue  # header line
    curve = np.asarray(values)
    if len(curve) < 2 or np.any(np.diff(curve) <= 0):
        raise ValueError(f"response curve {path} must hold at least 2 strictly increasing values")
    return ToneCurve("curve", curve=tuple(curve.tolist()))


def read_ldr_codes(path: str | Path) -> NDArray[np.float32]:
    """Code values of an 8- or 16-bit image as float32 in [0, 1], (H, W, 3) RGB."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode image {path}")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    elif img.shape[-1] == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1], dtype=np.float32) / np.float32(scale)


def read_mask(path: str | Path) -> NDArray[np.bool_]:
    """A binary mask image: True where the pixel is white (> half scale)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"cannot decode mask image {path}")
    if img.ndim == 3:
        img = img[..., :3].max(axis=-1)
    half = 32767 if img.dtype == np.uint16 else 127
    return img > half


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file, read from its header."""
    with Image.open(path) as im:
        return im.size


def to_levels(codes: NDArray) -> NDArray[np.uint8]:
    """8-bit levels of code values in [0, 1] (rounded, clipped); uint8 as it is."""
    img = np.asarray(codes)
    if img.dtype == np.uint8:
        return img
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


def write_png(path: str | Path, image: NDArray) -> None:
    """Write an 8-bit RGB (or grey) PNG atomically.

    Parameters
    ----------
    image : (H, W, 3) or (H, W) uint8, or float in [0, 1] (rounded).
    """
    import cv2

    img = to_levels(image)
    if img.ndim == 3:
        img = img[..., ::-1]
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img)):
            raise OSError(f"cannot write {path}")
