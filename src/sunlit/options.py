"""The options schema: one dataclass per options section of ``scene.toml``, its fields saying all about a key.

Each field of :class:`EstimationOptions` (``[estimation]``) and
:class:`PrepareOptions` (``[prepare]``) carries an :class:`Option` in its
metadata: bounds, choices, unit, help, the CLI flag if it has one, and the
viewer knob(s) that show it. Everything else is made from that:

- the ``scene.toml`` parser of the section (:func:`parse_section`),
- the ``sunlit estimate|run|eval`` flags (:func:`add_cli_flags`, :func:`apply_cli_flags`),
- the viewer's knobs (:func:`knobs`),
- the README's tables (:func:`markdown_table`; ``python -m sunlit.options``
  rewrites them between ``<!-- options:SECTION -->`` and ``<!-- /options -->``,
  ``--check`` exits 1 when they are stale),

and ``tests/test_options.py`` checks that they agree.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import Field, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, TypeVar

from .validate import InputError, expect_number, expect_string, expect_vector, reject_unknown

MODEL_CHOICES = ("gi", "thesis")            # sunlit.lighting.LightModel's models
FILTER_CHOICES = ("off", "ema", "kalman")   # sunlit.estimate.TemporalFilter's kinds
WIDGETS = ("slider", "number", "dropdown")

T = TypeVar("T")


@dataclass(frozen=True)
class Knob:
    """How the viewer shows an option (or one part of a pair option).

    ``widget``: ``slider``, ``number`` or ``dropdown``. ``lo``/``hi``: the
    widget's range where it is narrower than the option's bounds (a slider
    needs both ends, inside an open bound). ``label``/``hint``: the name and
    tooltip of one part of a pair (``saturation_low``); else the key and its help.
    """

    widget: str
    step: float | None = None
    lo: float | None = None
    hi: float | None = None
    label: str | None = None
    hint: str | None = None


@dataclass(frozen=True)
class Option:
    """What a ``scene.toml`` key is: the metadata of one schema field.

    ``kind``: ``int``, ``float``, ``choice``, ``bool`` or ``pair`` (``[low, high]``,
    each inside the bounds, low < high). ``lo``/``hi``: bounds, inclusive unless
    ``lo_open``/``hi_open``. ``flag``: the CLI flag that overrides it, if any.
    ``knobs``: the viewer's widget, two for a pair, none when the viewer does not show it.
    """

    help: str
    kind: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    unit: str = ""
    flag: str | None = None
    metavar: str | None = None
    knobs: tuple[Knob, ...] = ()
    note: str = ""

    def interval(self) -> str:
        """The bounds as words: ``in [0, 1)``, ``>= 4``, ``> 0``; empty when unbounded."""
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            return f"in {'(' if self.lo_open else '['}{lo:g}, {hi:g}{')' if self.hi_open else ']'}"
        if lo is not None:
            return f"{'>' if self.lo_open else '>='} {lo:g}"
        if hi is not None:
            return f"{'<' if self.hi_open else '<='} {hi:g}"
        return ""

    def inside(self, x: float) -> bool:
        """Whether the number ``x`` is within the bounds."""
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def _number(self, value: Any, file: str | Path | None, key: str) -> float:
        expect_number(value, file, key, integer=self.kind == "int")
        if not self.inside(value):
            raise InputError(file, key, f"expected a value {self.interval()}, got {value!r}")
        return int(value) if self.kind == "int" else float(value)

    def check(self, value: Any, file: str | Path | None, key: str) -> Any:
        """``value`` (as read from TOML, a flag or a widget) as the field's type, or :class:`InputError`."""
        if self.kind == "choice":
            return expect_string(value, file, key, choices=self.choices)
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise InputError(file, key, f"expected true or false, got {value!r}")
            return value
        if self.kind == "pair":
            expect_vector(value, file, key, length=2)
            low, high = (self._number(v, file, f"{key}[{i}]") for i, v in enumerate(value))
            if not low < high:
                raise InputError(file, key, f"expected [low, high] with low < high, got {list(value)!r}")
            return (low, high)
        return self._number(value, file, key)


def option(default: Any, help: str, *, knob: Knob | tuple[Knob, ...] | None = None, kind: str | None = None,
           **meta: Any) -> Any:
    """A schema field: ``default`` and an :class:`Option` (``kind`` inferred from the default or the choices)."""
    if kind is None:
        kind = ("choice" if meta.get("choices") else "bool" if isinstance(default, bool)
                else "int" if isinstance(default, int) else "pair" if isinstance(default, tuple) else "float")
    knobs = () if knob is None else knob if isinstance(knob, tuple) else (knob,)
    return field(default=default, metadata={"option": Option(help=help, kind=kind, knobs=knobs, **meta)})


def schema(cls: type) -> list[tuple[Field, Option]]:
    """The fields of a schema dataclass with their :class:`Option`, in declaration order."""
    return [(f, f.metadata["option"]) for f in fields(cls)]


def defaults(cls: type) -> dict[str, Any]:
    """Key -> default of a schema dataclass."""
    return {f.name: f.default for f in fields(cls)}


def keys(cls: type) -> set[str]:
    """The keys a section accepts."""
    return {f.name for f in fields(cls)}


# ---------------------------------------------------------------- the sections


@dataclass(frozen=True)
class PrepareOptions:
    """``[prepare]``: the offline stage's sampling."""

    sky_rays: int = option(128, "cosine-weighted rays per point", lo=4, hi=65536)
    node_spacing_m: float | None = option(None, "surface-node size near the viewpoints "
                                          "(default: median view depth / 60)", kind="float", lo=0.0,
                                          lo_open=True, unit="m")
    bounces: int = option(3, "inter-reflections in the inverse-GI albedo and the transfer", lo=0, hi=20)
    seed: int = option(0, "random seed of the ray sampling", lo=0)
    max_nodes: int = option(150_000, "cap on the number of surface nodes", lo=100)


@dataclass(frozen=True)
class EstimationOptions:
    """``[estimation]``: the online stage's knobs (SPEC §4, §6; thesis ch. 9.4) and sunlit's additions."""

    model: str = option("gi", "light model: gi (sky + interreflections) or thesis (sky visibility only)",
                        choices=MODEL_CHOICES, flag="--model", knob=Knob("dropdown"))
    test_samples: int = option(200, "samples that test the last estimate each frame", lo=1,
                               knob=Knob("number", step=10))
    derivation_samples: int = option(2000, "samples solved for when the test fails", lo=2,
                                     knob=Knob("number", step=100))
    deviation: float = option(0.05, "largest mean relative deviation of the test samples before a new estimate",
                              lo=0.0, knob=Knob("slider", step=0.005, hi=0.5))
    difference_deviation: float = option(0.10, "Delta: largest chromaticity difference of a sample's P/rho "
                                         "from the prediction", lo=0.0, knob=Knob("slider", step=0.01, hi=0.5))
    penumbra_px: int = option(3, "kappa: samples are kept this many pixels away from shadow edges", lo=0,
                              unit="px", knob=Knob("slider", step=1, hi=12))
    accept_min: int = option(20, "fewest usable samples per class (lit, shadow) to trust that class", lo=1,
                             knob=Knob("number", step=1))
    saturation: tuple[float, float] = option(
        (0.02, 0.98), "delta: usable range [low, high] of the encoded code value (code / 255)", lo=0.0, hi=1.0,
        knob=(Knob("slider", step=0.01, hi=0.5, label="saturation_low",
                   hint="delta: code values below this are not used"),
              Knob("slider", step=0.01, lo=0.5, label="saturation_high",
                   hint="delta: code values above this are not used")))
    filter: str = option("off", "temporal filter on log Pa and log Pd/Pa", choices=FILTER_CHOICES,
                         flag="--filter", knob=Knob("dropdown"))
    filter_strength: float = option(0.5, "filter strength (0 = none): ema m = s m + (1 - s) x; kalman "
                                    "process-to-measurement noise ((1 - s) / s)^2", lo=0.0, hi=1.0, hi_open=True,
                                    flag="--filter-strength", metavar="S", knob=Knob("slider", step=0.01, hi=0.99))
    sun_tolerance_deg: float = option(0.1, "sun movement that refreshes the sun visibility and the light terms",
                                      lo=0.0, unit="degrees", knob=Knob("number", step=0.05))
    region_deviation: float = option(0.06, "image regions whose median residual departs from the fit by more "
                                     "than this (and 3 robust scales) are left out; 0 disables", lo=0.0,
                                     note="sunlit's addition", knob=Knob("slider", step=0.01, hi=0.5))
    poor_fit: float = option(0.08, "a frame whose fit leaves a larger robust relative residual is flagged "
                             "poor-fit", lo=0.0, lo_open=True, note="sunlit's addition",
                             knob=Knob("slider", step=0.01, lo=0.01, hi=1.0))


@dataclass(frozen=True)
class CompositeOptions:
    """``[composite]``: how the objects are put into the frames."""

    grain: bool = option(False, "add the plate's own noise, measured per frame, to the objects' pixels (a CG "
                         "object is noiseless; a camera's pixels are not)", flag="--grain",
                         note="sunlit's addition")


SECTIONS: dict[str, type] = {"prepare": PrepareOptions, "estimation": EstimationOptions,
                             "composite": CompositeOptions}


# ---------------------------------------------------------------- scene.toml


def parse_section(cls: type[T], table: dict[str, Any], file: str | Path | None, section: str) -> T:
    """The ``[section]`` table as a ``cls``: an unknown key or a bad value is an :class:`InputError`."""
    reject_unknown(table, keys(cls), file, section)
    return cls(**{f.name: opt.check(table[f.name], file, f"{section}.{f.name}")
                  for f, opt in schema(cls) if f.name in table})


# ---------------------------------------------------------------- command line


def add_cli_flags(parser: argparse.ArgumentParser, cls: type = EstimationOptions,
                  section: str = "estimation") -> None:
    """Add a flag for every option that has one; its value (default None: the scene's) overrides the option."""
    for f, opt in schema(cls):
        if opt.flag is None:
            continue
        default = f"(default: [{section}] {f.name}, {toml_literal(f.default)})"
        if opt.kind == "choice":
            parser.add_argument(opt.flag, dest=f.name, choices=opt.choices, help=f"{opt.help} {default}")
        elif opt.kind == "bool":
            parser.add_argument(opt.flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                                help=f"{opt.help} {default}")
        else:
            interval = f", a value {opt.interval()}" if opt.interval() else ""
            parser.add_argument(opt.flag, dest=f.name, type=int if opt.kind == "int" else float,
                                metavar=opt.metavar or f.name.upper(), help=f"{opt.help}{interval} {default}")


def apply_cli_flags(options: T, args: argparse.Namespace) -> T:
    """``options`` with the flags given on the command line, checked as the scene file's values are."""
    changes = {f.name: opt.check(getattr(args, f.name), None, opt.flag) for f, opt in schema(type(options))
               if opt.flag is not None and getattr(args, f.name, None) is not None}
    return replace(options, **changes) if changes else options


# ---------------------------------------------------------------- the viewer


@dataclass(frozen=True)
class KnobSpec:
    """One viewer widget: its label (the key, or ``key_low``/``key_high``), the option and part it sets."""

    label: str
    name: str
    part: int | None
    widget: str
    kind: str
    lo: float | None
    hi: float | None
    step: float | None
    choices: tuple[str, ...]
    hint: str


def knobs(cls: type = EstimationOptions) -> list[KnobSpec]:
    """The widgets of the options the viewer shows, in declaration order."""
    out = []
    for f, opt in schema(cls):
        for i, k in enumerate(opt.knobs):
            part = i if opt.kind == "pair" else None
            out.append(KnobSpec(label=k.label or f.name, name=f.name, part=part, widget=k.widget, kind=opt.kind,
                                lo=opt.lo if k.lo is None else k.lo, hi=opt.hi if k.hi is None else k.hi,
                                step=k.step, choices=opt.choices, hint=k.hint or opt.help))
    return out


def knob_value(options: Any, knob: KnobSpec) -> Any:
    """The value a widget shows for ``options``."""
    value = getattr(options, knob.name)
    return float(value[knob.part]) if knob.part is not None else value


def from_knobs(options: T, values: dict[str, Any]) -> T:
    """``options`` with the widgets' values (label -> value), checked as the scene file's are."""
    specs = {k.label: k for k in knobs(type(options))}
    raw: dict[str, Any] = {}
    for label, value in values.items():
        k = specs[label]
        if k.kind == "int":
            value = int(value)
        elif k.kind in ("float", "pair"):
            value = float(value)
        if k.part is None:
            raw[k.name] = value
        else:
            raw.setdefault(k.name, [None, None])[k.part] = value
    by_name = {f.name: opt for f, opt in schema(type(options))}
    return replace(options, **{name: by_name[name].check(value, None, name) for name, value in raw.items()})


# ---------------------------------------------------------------- the README


def toml_literal(value: Any) -> str:
    """``value`` as written in ``scene.toml`` (``auto`` for None: computed when not given)."""
    if value is None:
        return "auto"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _allowed(opt: Option) -> str:
    if opt.kind == "choice":
        return ", ".join(f'`"{c}"`' for c in opt.choices)
    if opt.kind == "bool":
        return "`true`, `false`"
    text = opt.interval()
    kind = {"int": "integer", "float": "number"}.get(opt.kind)
    if opt.kind == "pair":
        return f"each {text}, low < high" if text else "low < high"
    return f"{kind} {text}".strip()


def markdown_table(cls: type) -> str:
    """The README's table of a schema section: key, default, allowed values, unit, CLI flag, meaning."""
    rows = ["| key | default | allowed | unit | flag | meaning |", "|---|---|---|---|---|---|"]
    for f, opt in schema(cls):
        meaning = opt.help + (f" ({opt.note})" if opt.note else "")
        cells = [f"`{f.name}`", f"`{toml_literal(f.default)}`", _allowed(opt), opt.unit,
                 f"`{opt.flag}`" if opt.flag else "", meaning]
        rows.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(rows)


REGION = re.compile(r"(<!-- options:(\w+) -->\n)(.*?)(<!-- /options -->)", re.S)
README = Path(__file__).resolve().parents[2] / "README.md"


def render_readme(text: str) -> str:
    """``text`` with every ``<!-- options:SECTION -->`` ... ``<!-- /options -->`` region made from the schema."""
    def table(m: re.Match) -> str:
        if m.group(2) not in SECTIONS:
            raise ValueError(f"README names an unknown options section {m.group(2)!r}")
        return f"{m.group(1)}{markdown_table(SECTIONS[m.group(2)])}\n{m.group(4)}"

    return REGION.sub(table, text)


def main(argv: list[str] | None = None) -> int:
    """``python -m sunlit.options [--check] [README]``: rewrite (or check) the README's options tables."""
    p = argparse.ArgumentParser(prog="python -m sunlit.options", description=__doc__.splitlines()[0])
    p.add_argument("readme", nargs="?", default=str(README), help="the file to rewrite (default: the repo's README)")
    p.add_argument("--check", action="store_true", help="exit 1 when the tables are stale, writing nothing")
    args = p.parse_args(argv)
    path = Path(args.readme)
    text = path.read_text()
    new = render_readme(text)
    if new == text:
        print(f"{path}: options tables are current")
        return 0
    if args.check:
        print(f"{path}: options tables are stale (run python -m sunlit.options)", file=sys.stderr)
        return 1
    path.write_text(new)
    print(f"{path}: options tables rewritten")
    return 0


if __name__ == "__main__":
    sys.exit(main())
