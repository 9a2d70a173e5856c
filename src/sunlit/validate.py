"""Validation at the boundary: one error type, a few checks, used everywhere.

Every problem with user input is raised as :class:`InputError`, which names
the file and the key. The CLI turns it into exit code 2 and one line.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np


class InputError(ValueError):
    """Bad user input: names the file and the key that hold the problem."""

    def __init__(self, file: str | Path | None, key: str | None, message: str):
        self.file = str(file) if file is not None else None
        self.key = key
        self.message = message
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = []
        if self.file:
            where.append(self.file)
        if self.key:
            where.append(self.key)
        prefix = ": ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message


def _type_name(value: Any) -> str:
    return type(value).__name__


def expect_number(value: Any, file: str | Path | None, key: str | None, *, lo: float | None = None,
                  hi: float | None = None, integer: bool = False,
                  positive: bool = False) -> float:
    """Return ``value`` as a finite number, or raise :class:`InputError`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an int" if integer else "a number"
        raise InputError(file, key, f"expected {kind}, got {value!r} ({_type_name(value)})")
    if integer and not isinstance(value, int):
        raise InputError(file, key, f"expected an int, got {value!r}")
    if not math.isfinite(value):
        raise InputError(file, key, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise InputError(file, key, f"expected a positive number, got {value!r}")
    if lo is not None and value < lo:
        raise InputError(file, key, f"expected a value >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise InputError(file, key, f"expected a value <= {hi}, got {value!r}")
    return value


def expect_string(value: Any, file: str | Path | None, key: str | None, *,
                  choices: tuple[str, ...] | None = None) -> str:
    """Return ``value`` as a string (one of ``choices`` if given)."""
    if not isinstance(value, str):
        raise InputError(file, key, f"expected a string, got {value!r} ({_type_name(value)})")
    if choices is not None and value not in choices:
        raise InputError(file, key, f"expected one of {', '.join(map(repr, choices))}, got {value!r}")
    return value


def expect_vector(value: Any, file: str | Path | None, key: str | None, *, length: int = 3, lo: float | None = None,
                  hi: float | None = None) -> np.ndarray:
    """Return ``value`` as a float64 array of ``length`` finite numbers."""
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise InputError(file, key, f"expected a list of {length} numbers, got {value!r}")
    for i, item in enumerate(value):
        expect_number(item, file, f"{key}[{i}]", lo=lo, hi=hi)
    return np.asarray(value, dtype=np.float64)


def expect_file(base: Path, value: Any, file: str | Path | None, key: str | None) -> Path:
    """Resolve ``value`` relative to ``base`` and check the file exists."""
    name = expect_string(value, file, key)
    path = (base / name).resolve()
    if not path.is_file():
        raise InputError(file, key, f"file not found: {name!r} (looked for {path})")
    return path


def expect_finite_image(image: np.ndarray, file: str | Path | None, key: str | None) -> np.ndarray:
    """Raise when an HDR image holds NaN or Inf values."""
    bad = ~np.isfinite(image)
    if bad.any():
        rows, cols = np.nonzero(bad.any(axis=-1) if image.ndim == 3 else bad)
        raise InputError(file, key, f"image holds {int(bad.sum())} NaN/Inf values "
                         f"(first at row {rows[0]}, column {cols[0]})")
    return image


def reject_unknown(table: dict, allowed: set[str], file: str | Path | None, section: str) -> None:
    """Raise for the first key of ``table`` that is not in ``allowed``."""
    for key in table:
        if key not in allowed:
            name = f"{section}.{key}" if section else key
            raise InputError(file, name, f"unknown key (allowed: {', '.join(sorted(allowed))})")
