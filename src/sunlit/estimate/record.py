"""A frame's estimate as a record, and the columns of ``estimates.csv`` / ``.jsonl`` it defines
(SPEC §6): the SPEC's columns first, exactly, then :class:`FrameEstimate`'s column fields in
their order."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..conventions import vector_to_azimuth_elevation
from ..io.atomic import write_text
from ..validate import InputError
from .samples import Samples

SPEC_COLUMNS = ["frame", "time", "sun_azimuth_deg", "sun_elevation_deg", "ambient_r", "ambient_g", "ambient_b",
                "direct_r", "direct_g", "direct_b", "status"]

STATUS_ADVICE = {
    "ok": "",
    "no-lit-samples": "no usable sunlit pixels: Pa was estimated from the shadowed ones and Pd carried "
                      "by the last Pd/Pa ratio; keep some sunlit, diffuse surface in view",
    "no-shadow-samples": "no usable shadowed pixels: Pd was estimated from the sunlit ones and Pa carried "
                         "by the last Pd/Pa ratio; keep some shadowed, diffuse surface in view",
    "too-few-samples": "too few usable pixels in both classes: the last estimate is kept; check the diffuse "
                       "mask, the exposure and [estimation] saturation",
    "sun-below-horizon": "the sun is below the horizon: Pd = 0 and only the sky is estimated",
    "over-exposed": "most pixels are saturated: the last estimate is kept; lower the exposure or widen "
                    "[estimation] saturation",
    "unreadable": "the frame could not be read and was skipped",
    "poor-fit": "the light model explains this frame poorly (its fit leaves a relative residual above "
                "[estimation] poor_fit, or keeps under a quarter of its samples): the shadows it casts may not "
                "fall where the frame's do; check the "
                "frame times (and their UTC offset), [site] latitude/longitude, the camera pose, the geometry, and "
                "the panorama the albedo was measured from ([envmap] image, heading_deg and position: prepare.json's "
                "panorama_check and sun_measurement)",
}

_COLUMN = {"column": True}


def _column(default: Any = None) -> Any:
    return field(default=default, metadata=_COLUMN)


@dataclass
class FrameEstimate:
    """One frame's light and how it was had.

    ``ambient``, ``direct`` and ``status`` are SPEC §6's columns; every field
    made with ``_column`` is one more column, in this order. ``None`` is an
    empty cell (JSON null): a quantity the run did not compute (the
    reconstruction without composites, the shift without stabilisation).

    Attributes
    ----------
    ambient, direct : (3,) float64
        ``Pa``, ``Pd`` in the frame's camera units (NaN before any estimate).
    status : str
        A key of ``STATUS_ADVICE``.
    samples : Samples or None
        Where the samples were (for the viewer; not a column).
    """

    ambient: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    direct: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    status: str = "ok"
    samples_lit: int = _column(0)
    samples_shadow: int = _column(0)
    rejected_saturation: int = _column(0)
    rejected_penumbra: int = _column(0)
    penumbra_pixels: int | None = _column()
    rejected_difference: int = _column(0)
    rejected_region: int = _column(0)
    difference_bypassed: str = _column("")
    rejected_outliers: int = _column(0)
    residual: float = _column(math.nan)
    updated: str = _column("none")
    test_deviation_lit: float = _column(math.nan)
    test_deviation_shadow: float = _column(math.nan)
    sun_update: bool = _column(False)
    exposure_stops: float | None = _column()
    recon_mean_levels: float | None = _column()
    recon_std_levels: float | None = _column()
    shift_x_px: float | None = _column()
    shift_y_px: float | None = _column()
    roll_deg: float | None = _column()
    advice: str = _column("")
    samples: Samples | None = None

    def row(self, frame: Any, sun_dir: NDArray) -> dict[str, Any]:
        """The ``estimates.csv`` row of this estimate of ``frame`` (a ``Frame``: index and time)."""
        az, el = vector_to_azimuth_elevation(sun_dir)
        out = {"frame": frame.index, "time": frame.time.isoformat(), "sun_azimuth_deg": float(az),
               "sun_elevation_deg": float(el)}
        out.update({f"ambient_{ch}": float(v) for ch, v in zip("rgb", self.ambient)})
        out.update({f"direct_{ch}": float(v) for ch, v in zip("rgb", self.direct)})
        out["status"] = self.status
        for name in EXTRA_COLUMNS:
            value = getattr(self, name)
            out[name] = value.item() if isinstance(value, np.generic) else value
        return out


EXTRA_COLUMNS = [f.name for f in fields(FrameEstimate) if f.metadata.get("column")]
COLUMNS = SPEC_COLUMNS + EXTRA_COLUMNS


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def jsonable(row: dict) -> dict:
    """A row with NaN as None (JSON null)."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}


def write_estimates(rows: list[dict], out_dir: Path) -> None:
    """``estimates.csv`` (SPEC §6 columns first, then :data:`EXTRA_COLUMNS`) and ``estimates.jsonl``,
    atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for r in rows:
        writer.writerow([_fmt(r.get(c)) for c in COLUMNS])
    write_text(out_dir / "estimates.csv", buf.getvalue())
    write_text(out_dir / "estimates.jsonl", "".join(json.dumps(jsonable(r)) + "\n" for r in rows))


class LiveRows:
    """``estimates.csv`` and ``.jsonl`` appended a row at a time (a live run: SPEC §15), each line flushed
    as it is written, so that a reader sees every frame done and a killed run keeps them."""

    def __init__(self, out_dir: Path, *, append: bool):
        csv_path = Path(out_dir) / "estimates.csv"
        header = not (append and csv_path.is_file() and csv_path.stat().st_size > 0)
        mode = "a" if append else "w"
        self._jsonl = open(Path(out_dir) / "estimates.jsonl", mode)
        self._csv_file = open(csv_path, mode, newline="")
        self._csv = csv.writer(self._csv_file, lineterminator="\n")
        if header:
            self._csv.writerow(COLUMNS)

    def write(self, row: dict) -> None:
        self._jsonl.write(json.dumps(jsonable(row)) + "\n")
        self._csv.writerow([_fmt(row.get(c)) for c in COLUMNS])
        self._jsonl.flush()
        self._csv_file.flush()

    def __enter__(self) -> "LiveRows":
        return self

    def __exit__(self, *exc) -> None:
        self._jsonl.close()
        self._csv_file.close()


def read_estimates(out_dir: Path) -> list[dict]:
    """Rows of ``estimates.jsonl`` (NaN restored where JSON holds null)."""
    rows = []
    lines = [line for line in (Path(out_dir) / "estimates.jsonl").read_text().splitlines() if line.strip()]
    for n, line in enumerate(lines):
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines) - 1:          # a last line cut short (the run was killed while writing it)
                break
            raise InputError(Path(out_dir) / "estimates.jsonl", f"line {n + 1}", "is not JSON (a damaged file?)") from None
        rows.append({k: (np.nan if v is None and k not in ("advice",) else v) for k, v in r.items()})
    return rows
