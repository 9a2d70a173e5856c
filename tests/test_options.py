"""The options schema (sunlit.options) and everything made from it agree: the scene-file parser,
the CLI flags, the viewer's knobs and the README's tables; bad values are exit-code-2 errors."""

import argparse
import socket
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np
import pytest

from sunlit import options as schema_mod
from sunlit.cli import build_parser, main
from sunlit.options import (FILTER_CHOICES, MODEL_CHOICES, SECTIONS, EstimationOptions, PrepareOptions,
                            apply_cli_flags, defaults, from_knobs, knob_value, knobs, markdown_table, parse_section,
                            render_readme, schema)
from sunlit.scene import load_scene
from sunlit.validate import InputError

REPO = Path(__file__).resolve().parents[1]
TOML = Path("scene.toml")

# the contracts: the flags' names and the courtyard's options as parsed before the schema existed
FLAGS = {"--model": "model", "--filter": "filter", "--filter-strength": "filter_strength"}
COURTYARD_ESTIMATION = dict(model="gi", test_samples=200, derivation_samples=2000, deviation=0.05,
                            difference_deviation=0.1, penumbra_px=3, accept_min=20, saturation=(0.02, 0.98),
                            filter="off", filter_strength=0.5, sun_tolerance_deg=0.1, region_deviation=0.06,
                            poor_fit=0.08)
COURTYARD_PREPARE = dict(sky_rays=128, node_spacing_m=None, bounces=3, seed=0, max_nodes=150_000)


def test_scene_reexports_the_schema_classes():
    import sunlit.scene

    assert sunlit.scene.EstimationOptions is EstimationOptions
    assert sunlit.scene.PrepareOptions is PrepareOptions
    assert sunlit.scene.SECTIONS["estimation"] == {f.name for f in fields(EstimationOptions)}
    assert sunlit.scene.SECTIONS["prepare"] == {f.name for f in fields(PrepareOptions)}


@pytest.mark.parametrize("cls", list(SECTIONS.values()))
def test_parser_defaults_are_the_schema_defaults(cls):
    parsed = parse_section(cls, {}, TOML, "x")
    assert asdict(parsed) == defaults(cls) == asdict(cls())


def test_courtyard_parses_as_before(courtyard):
    scene = load_scene(courtyard)
    assert asdict(scene.estimation) == COURTYARD_ESTIMATION
    assert asdict(scene.prepare) == COURTYARD_PREPARE
    assert replace(scene.estimation, model="thesis").model == "thesis"


def test_valid_values_parse_to_their_types():
    opts = parse_section(EstimationOptions, {"model": "thesis", "filter": "ema", "filter_strength": 0.9,
                                             "saturation": [0.1, 0.9], "test_samples": 5, "deviation": 0,
                                             "poor_fit": 1.5, "penumbra_px": 0}, TOML, "estimation")
    assert opts.saturation == (0.1, 0.9) and isinstance(opts.saturation, tuple)
    assert opts.deviation == 0.0 and type(opts.deviation) is float
    assert type(opts.test_samples) is int and opts.filter == "ema" and opts.model == "thesis"
    prep = parse_section(PrepareOptions, {"sky_rays": 16, "node_spacing_m": 1}, TOML, "prepare")
    assert prep.sky_rays == 16 and prep.node_spacing_m == 1.0 and type(prep.node_spacing_m) is float


def _bad_values(cls):
    """(key, bad value) for every option: out of each bound, the wrong type, not a choice."""
    for f, opt in schema(cls):
        if opt.kind == "choice":
            yield f.name, "nope"
            yield f.name, 3
        elif opt.kind == "bool":
            yield f.name, "true"
            yield f.name, 1
        elif opt.kind == "pair":
            yield f.name, [0.5, 0.5]
            yield f.name, [opt.lo - 0.1, 0.5]
            yield f.name, [0.5, opt.hi + 0.1]
            yield f.name, [0.5]
        else:
            yield f.name, "1"
            yield f.name, True
            if opt.lo is not None:
                yield f.name, opt.lo if opt.lo_open else opt.lo - 1
            if opt.hi is not None:
                yield f.name, opt.hi if opt.hi_open else opt.hi + 1
            if opt.kind == "int":
                yield f.name, 2.5


@pytest.mark.parametrize("section,key,value", [(s, k, v) for s, cls in SECTIONS.items() for k, v in _bad_values(cls)])
def test_bad_values_are_errors_naming_file_key_and_value(section, key, value):
    with pytest.raises(InputError) as info:
        parse_section(SECTIONS[section], {key: value}, TOML, section)
    text = str(info.value)
    assert text.startswith(f"scene.toml: {section}.{key}")
    parts = value if isinstance(value, list) else []
    assert repr(value) in text or any(repr(v) in text for v in parts), text


def test_unknown_key_is_an_error():
    with pytest.raises(InputError, match=r"scene.toml: estimation.strength: unknown key \(allowed: accept_min"):
        parse_section(EstimationOptions, {"strength": 1}, TOML, "estimation")


def test_filter_strength_bound_is_what_the_filter_honours():
    """[0, 1): at 1 the ema never moves off the first frame and kalman's process noise is 0."""
    from sunlit.estimate import TemporalFilter

    opt = dict(schema(EstimationOptions))
    strength = next(o for f, o in opt.items() if f.name == "filter_strength")
    assert (strength.lo, strength.hi, strength.lo_open, strength.hi_open) == (0.0, 1.0, False, True)
    for kind in ("ema", "kalman"):
        f = TemporalFilter(kind, 0.999)
        f(np.ones(3), np.ones(3))
        pa, _ = f(np.full(3, 2.0), np.ones(3))
        assert np.all(pa > 1.0)               # the top of the range still follows the light


def test_model_and_filter_choices_are_the_ones_the_code_takes():
    from sunlit import lighting
    from sunlit.estimate import TemporalFilter

    assert tuple(lighting.MODELS) == MODEL_CHOICES
    for kind in FILTER_CHOICES:
        TemporalFilter(kind, 0.5)
    with pytest.raises(ValueError):
        TemporalFilter("median", 0.5)


# ---------------------------------------------------------------- command line


def _subparser(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_schema_flags_are_the_contract():
    assert {opt.flag: f.name for f, opt in schema(EstimationOptions) if opt.flag} == FLAGS


@pytest.mark.parametrize("command", ["estimate", "run", "eval"])
def test_every_schema_flag_is_in_the_parser(command):
    p = _subparser(command)
    actions = {s: a for a in p._actions for s in a.option_strings}
    helptext = p.format_help()
    for f, opt in schema(EstimationOptions):
        if opt.flag is None:
            continue
        a = actions[opt.flag]
        assert a.dest == f.name and a.default is None        # None: the scene file's value
        assert tuple(a.choices or ()) == opt.choices
        assert f"[estimation] {f.name}" in a.help and schema_mod.toml_literal(f.default) in a.help
        assert opt.flag in helptext
    args = p.parse_args(["scene", "--out", "o", "--model", "thesis", "--filter", "ema", "--filter-strength", "0.7"])
    opts = apply_cli_flags(EstimationOptions(), args)
    assert (opts.model, opts.filter, opts.filter_strength) == ("thesis", "ema", 0.7)
    assert apply_cli_flags(EstimationOptions(), p.parse_args(["scene", "--out", "o"])) == EstimationOptions()


@pytest.mark.parametrize("value", ["1", "1.5", "-0.1"])
def test_bad_flag_value_is_exit_code_2(courtyard, tmp_path, capsys, value):
    assert main(["estimate", str(courtyard), "--out", str(tmp_path), "--filter-strength", value, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--filter-strength" in err[0] and "[0, 1)" in err[0] and str(float(value)) in err[0]
    assert not any(tmp_path.iterdir())


def test_bad_scene_value_is_exit_code_2(bundle_copy, tmp_path, capsys):
    text = (bundle_copy / "scene.toml").read_text()
    (bundle_copy / "scene.toml").write_text(text + "\n[estimation]\nfilter_strength = 1.0\n")
    assert main(["estimate", str(bundle_copy), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "scene.toml" in err[0] and "estimation.filter_strength" in err[0] and "1.0" in err[0]


# ---------------------------------------------------------------- the viewer


def test_knob_specs_are_the_schema_fields_marked_as_knobs():
    specs = knobs(EstimationOptions)
    marked = [f.name for f, opt in schema(EstimationOptions) for _ in opt.knobs]
    assert [k.name for k in specs] == marked
    assert len({k.label for k in specs}) == len(specs)
    by_name = {f.name: opt for f, opt in schema(EstimationOptions)}
    for k in specs:
        opt = by_name[k.name]
        assert k.widget in schema_mod.WIDGETS and k.choices == opt.choices
        if k.widget == "slider":
            assert k.lo is not None and k.hi is not None and k.lo < k.hi and k.step
        for end in (k.lo, k.hi):
            if end is not None:
                assert opt.inside(end), (k.label, end)           # a widget never offers a value the file rejects
        if k.widget == "number":
            assert (k.lo, k.hi) == (opt.lo, opt.hi)
        assert opt.inside(knob_value(EstimationOptions(), k)) or k.widget == "dropdown"


def test_knob_values_round_trip_and_are_checked():
    base = EstimationOptions()
    values = {k.label: knob_value(base, k) for k in knobs(EstimationOptions)}
    assert from_knobs(base, values) == base
    assert from_knobs(base, {**values, "derivation_samples": 600.0}).derivation_samples == 600
    with pytest.raises(InputError, match=r"saturation: expected \[low, high\] with low < high"):
        from_knobs(base, {**values, "saturation_low": 0.5, "saturation_high": 0.5})
    with pytest.raises(InputError, match="test_samples"):
        from_knobs(base, {**values, "test_samples": 0})


def test_viewer_builds_its_knobs_from_the_schema(courtyard):
    """The page's [estimation] widgets, on a real viser server: one per schema knob, same range and step."""
    import viser

    from sunlit.viewer.controls import Actions, Controls

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    scene = load_scene(courtyard)
    server = viser.ViserServer(host="127.0.0.1", port=port, verbose=False)
    try:
        noop = Actions(post=lambda *_: None, set_playing=lambda _: None, visibility=lambda: None,
                       reset_placement=lambda: None)
        controls = Controls(server.gui, scene, noop, sweep_text="", placement="", files="")
        specs = knobs(EstimationOptions)
        assert list(controls.knobs) == [k.label for k in specs]
        for k in specs:
            h = controls.knobs[k.label]
            assert h.value == knob_value(scene.estimation, k) and h.hint == k.hint
            if k.widget == "dropdown":
                assert tuple(h.options) == k.choices
            else:
                assert (h.min, h.max, h.step) == (k.lo, k.hi, k.step)
        assert controls.options(scene.estimation) == scene.estimation
    finally:
        server.stop()


# ---------------------------------------------------------------- the README


def test_readme_tables_are_the_generated_ones():
    text = (REPO / "README.md").read_text()
    for section, cls in SECTIONS.items():
        region = f"<!-- options:{section} -->\n{markdown_table(cls)}\n<!-- /options -->"
        assert region in text, f"README's [{section}] table is stale: run python -m sunlit.options"
    assert render_readme(text) == text
    assert schema_mod.main(["--check", str(REPO / "README.md")]) == 0


def test_regenerating_rewrites_a_stale_table(tmp_path):
    stale = tmp_path / "README.md"
    stale.write_text("intro\n<!-- options:estimation -->\n| old |\n<!-- /options -->\nrest\n")
    assert schema_mod.main(["--check", str(stale)]) == 1
    assert schema_mod.main([str(stale)]) == 0
    assert stale.read_text() == f"intro\n<!-- options:estimation -->\n{markdown_table(EstimationOptions)}\n" \
                                "<!-- /options -->\nrest\n"
    for f in fields(EstimationOptions):
        assert f"| `{f.name}` |" in stale.read_text()
