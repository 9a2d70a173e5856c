"""The boundary validator: every ``expect_*`` takes good values and raises one
:class:`InputError` naming the file and the key, with the offending value in the message."""

from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
import pytest

from sunlit.validate import (InputError, expect_file, expect_finite_image, expect_number, expect_string,
                             expect_vector, reject_unknown)

FILE = "scene.toml"


@contextmanager
def _raises(key: str, *fragments: str):
    """An :class:`InputError` whose file and key are ``FILE`` and ``key``, its message holding every fragment."""
    with pytest.raises(InputError) as info:
        yield info
    err = info.value
    assert err.file == FILE and err.key == key
    text = str(err)
    assert text.startswith(f"{FILE}: {key}: "), text
    for f in fragments:
        assert f in text, (f, text)


# ---------------------------------------------------------------- InputError


def test_input_error_names_file_and_key_and_is_a_value_error():
    err = InputError("a/scene.toml", "camera.width", "expected a positive int, got -3")
    assert isinstance(err, ValueError)
    assert str(err) == "a/scene.toml: camera.width: expected a positive int, got -3"
    assert (err.file, err.key, err.message) == ("a/scene.toml", "camera.width", "expected a positive int, got -3")


def test_input_error_leaves_out_what_it_does_not_know():
    from pathlib import Path

    assert str(InputError(None, "truth", "missing")) == "truth: missing"
    assert str(InputError(Path("x.toml"), None, "bad")) == "x.toml: bad"
    assert str(InputError(None, None, "bad")) == "bad"
    assert InputError(Path("x.toml"), None, "bad").file == "x.toml"        # a Path is kept as its string


# ---------------------------------------------------------------- expect_number


@pytest.mark.parametrize("value", [0, 3, -2.5, 1e300])
def test_expect_number_returns_finite_numbers_unchanged(value):
    out = expect_number(value, FILE, "k")
    assert out == value and type(out) is type(value)


@pytest.mark.parametrize("value, fragment", [
    ("3", "expected a number, got '3' (str)"),
    (None, "expected a number, got None (NoneType)"),
    (True, "expected a number, got True (bool)"),          # a bool is an int to Python, not to a scene file
    ([1.0], "expected a number, got [1.0] (list)"),
    (math.nan, "expected a finite number, got nan"),
    (math.inf, "expected a finite number, got inf"),
    (-math.inf, "expected a finite number, got -inf"),
])
def test_expect_number_rejects_what_is_no_finite_number(value, fragment):
    with _raises("site.latitude", fragment):
        expect_number(value, FILE, "site.latitude")


def test_expect_number_bounds_are_inclusive():
    assert expect_number(-90, FILE, "k", lo=-90, hi=90) == -90
    assert expect_number(90.0, FILE, "k", lo=-90, hi=90) == 90.0
    with _raises("site.latitude", "expected a value >= -90", "got -90.5"):
        expect_number(-90.5, FILE, "site.latitude", lo=-90, hi=90)
    with _raises("site.latitude", "expected a value <= 90", "got 91"):
        expect_number(91, FILE, "site.latitude", lo=-90, hi=90)


def test_expect_number_integer_and_positive():
    assert expect_number(4, FILE, "k", integer=True, positive=True) == 4
    with _raises("camera.width", "expected an int, got 4.0"):
        expect_number(4.0, FILE, "camera.width", integer=True)
    with _raises("camera.width", "expected an int, got '4' (str)"):
        expect_number("4", FILE, "camera.width", integer=True)
    with _raises("camera.width", "expected a positive number, got 0"):
        expect_number(0, FILE, "camera.width", positive=True)
    with _raises("camera.width", "expected a positive number, got -1.5"):
        expect_number(-1.5, FILE, "camera.width", positive=True)


# ---------------------------------------------------------------- expect_string


def test_expect_string_accepts_strings_and_its_choices():
    assert expect_string("gi", FILE, "k") == "gi"
    assert expect_string("", FILE, "k") == ""
    assert expect_string("thesis", FILE, "k", choices=("gi", "thesis")) == "thesis"


def test_expect_string_rejects_other_types_and_other_choices():
    with _raises("estimation.model", "expected a string, got 3 (int)"):
        expect_string(3, FILE, "estimation.model")
    with _raises("estimation.model", "expected one of 'gi', 'thesis', got 'GI'"):
        expect_string("GI", FILE, "estimation.model", choices=("gi", "thesis"))


# ---------------------------------------------------------------- expect_vector


def test_expect_vector_gives_float64_of_the_length():
    v = expect_vector([1, 2.5, -3], FILE, "k")
    assert v.dtype == np.float64 and v.shape == (3,)
    np.testing.assert_array_equal(v, [1.0, 2.5, -3.0])
    w = expect_vector((0.1, 0.2), FILE, "k", length=2, lo=0.0, hi=1.0)
    assert w.shape == (2,)
    np.testing.assert_array_equal(w, [0.1, 0.2])


@pytest.mark.parametrize("value", [[1, 2], [1, 2, 3, 4], "123", 5, None, np.zeros(3)])
def test_expect_vector_rejects_the_wrong_length_or_a_non_list(value):
    with _raises("envmap.position", "expected a list of 3 numbers", f"got {value!r}"):
        expect_vector(value, FILE, "envmap.position")


def test_expect_vector_names_the_bad_element():
    with _raises("envmap.position[1]", "expected a number, got 'x' (str)"):
        expect_vector([0, "x", 1], FILE, "envmap.position")
    with _raises("envmap.position[2]", "expected a finite number, got nan"):
        expect_vector([0, 1, math.nan], FILE, "envmap.position")
    with _raises("albedo[0]", "expected a value <= 1.0, got 1.5"):
        expect_vector([1.5, 0.2, 0.2], FILE, "albedo", lo=0.0, hi=1.0)


# ---------------------------------------------------------------- expect_file


def test_expect_file_resolves_relative_to_the_base(tmp_path):
    (tmp_path / "maps").mkdir()
    f = tmp_path / "maps" / "mask.png"
    f.write_bytes(b"x")
    got = expect_file(tmp_path, "maps/mask.png", FILE, "envmap.diffuse_mask")
    assert got == f.resolve() and got.is_absolute()


def test_expect_file_rejects_a_missing_file_a_folder_and_a_non_string(tmp_path):
    (tmp_path / "folder").mkdir()
    with _raises("envmap.image", "file not found: 'nope.exr'", str((tmp_path / "nope.exr").resolve())):
        expect_file(tmp_path, "nope.exr", FILE, "envmap.image")
    with _raises("envmap.image", "file not found: 'folder'"):
        expect_file(tmp_path, "folder", FILE, "envmap.image")
    with _raises("envmap.image", "expected a string, got 7 (int)"):
        expect_file(tmp_path, 7, FILE, "envmap.image")


# ---------------------------------------------------------------- expect_finite_image


def test_expect_finite_image_returns_a_finite_image_itself():
    img = np.ones((4, 8, 3), np.float32)
    assert expect_finite_image(img, FILE, "envmap.image") is img


def test_expect_finite_image_counts_bad_values_and_gives_the_first():
    img = np.ones((4, 8, 3), np.float32)
    img[1, 5, 2] = np.nan
    img[2, 3, 0] = np.inf
    img[2, 3, 1] = -np.inf
    # three values in two pixels; the first in row-major order is row 1, column 5
    with _raises("envmap.image", "image holds 3 NaN/Inf values", "(first at row 1, column 5)"):
        expect_finite_image(img, FILE, "envmap.image")
    gray = np.zeros((3, 3), np.float32)
    gray[2, 0] = np.nan
    with _raises("frames[0]", "image holds 1 NaN/Inf values", "(first at row 2, column 0)"):
        expect_finite_image(gray, FILE, "frames[0]")


# ---------------------------------------------------------------- reject_unknown


def test_reject_unknown_accepts_known_keys():
    assert reject_unknown({"a": 1, "b": 2}, {"a", "b", "c"}, FILE, "site") is None
    assert reject_unknown({}, set(), FILE, "site") is None


def test_reject_unknown_names_the_section_key_and_lists_the_allowed_ones():
    with _raises("site.lattitude", "unknown key (allowed: elevation_m, latitude, longitude)"):
        reject_unknown({"latitude": 1, "lattitude": 2}, {"latitude", "longitude", "elevation_m"}, FILE, "site")
    with _raises("sitee", "unknown key (allowed: site)"):
        reject_unknown({"sitee": {}}, {"site"}, FILE, "")
