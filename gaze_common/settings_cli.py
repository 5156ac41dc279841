"""A setting declared once: its dataclass field carries its flag, help, default, range and choices.

A field with a command-line option is declared as `field(default=..., metadata=flag("What it does.",
range=Range(0)))`; a field without one that must still be checked as `metadata=bounded(Range(...))`.
Its choices are its type: a field typed with a `StrEnum` (or `StrEnum | None`) accepts that enum's
members. From those fields

- `options` derives a command's typer parameters (type, choices, `--x/--no-x` pairs, the help, the
  default typer shows, or, for `gaze-train fit`, None for "not given" with the default quoted in the
  help), and `command` sets them as the command's signature;
- `build` / `apply` turn the values typer parsed into the dataclass, or onto one (flags given only);
- `check` refuses a value out of its field's range or choices in one line naming the flag (or the field),
  whoever built the dataclass: a flag, a JSON file, lerobot's draccus.

So a new setting is one field, and `tests/gaze_common/test_settings_cli.py` walks every command's options
against its dataclasses. Typer's own options, derived here, rather than draccus or pydantic: the flags,
their help and `--help`'s choice lists stay what users type (docs/design-notes.md, "Settings and the
command line").
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

FLAG = "gaze_flag"  # dataclass field metadata: its command-line option
RANGE = "gaze_range"  # dataclass field metadata: the numbers it accepts

INT_LIMIT = 2**63  # every integer setting is below int64's limit, what torch and numpy hold
SEED_LIMIT = 2**32  # numpy's legacy seeding (accelerate's set_seed) takes seeds below 2**32


@dataclass(frozen=True)
class Range:
    """The numbers a field accepts: finite, `low <= value` (`low < value` when `above`), `value < high`
    when `high` is given (`<=` when `up_to`), and a whole number when `integer`. NaN fails every
    comparison, so it is refused by the finiteness test before any of them. `note` ends the refusal,
    e.g. "0 = no temporal window"."""

    low: float
    above: bool = False
    high: float | None = None
    integer: bool = False
    up_to: bool = False
    note: str = ""

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        bound = f"{'>' if self.above else '>='} {self.low:g}"
        if self.high is not None:
            high = self.high if isinstance(self.high, int) else f"{self.high:g}"
            bound += f" and {'<=' if self.up_to else '<'} {high}"
        return f"{kind} {bound}" + (f" ({self.note})" if self.note else "")

    def accepts(self, value: object) -> bool:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if self.integer and not isinstance(value, int):
            return False
        if isinstance(value, float) and not math.isfinite(value):  # an int is finite (and may not fit
            return False  # a float: math.isfinite(10**400) overflows)
        if isinstance(value, int) and abs(value) >= INT_LIMIT:
            return False
        if value < self.low or (self.above and value == self.low):
            return False
        return self.high is None or value < self.high or (self.up_to and value == self.high)


def integer(low: int, high: int | None = None, note: str = "", up_to: bool = False) -> Range:
    """An integer `low <= value < high` (`<= high` when `up_to`)."""
    return Range(low, high=high, integer=True, note=note, up_to=up_to)


@dataclass(frozen=True)
class Flag:
    """How a dataclass field appears on the command line."""

    help: str
    name: str = ""  # the option, e.g. "--lambda" (default: the field's name with dashes)
    off: str = ""  # a bool's negative option, e.g. "--no-foveate" or "--train-vlm"
    path: bool = False  # a path on the command line, stored as a string
    show_default: bool = True  # quote the default in the help
    short: str = ""  # a one-letter alias, e.g. "-o"
    argument: bool = False  # a positional argument, not an option
    hidden: bool = False
    comma: bool = False  # a list stored, "a,b,c" on the command line
    metavar: str = ""  # a positional argument's name in --help (default: the field's, upper case)

    def option(self, field_name: str) -> str:
        return self.name or "--" + field_name.removesuffix("_").replace("_", "-")


def flag(
    help: str,
    name: str = "",
    *,
    off: str = "",
    path: bool = False,
    show_default: bool = True,
    range: Range | None = None,
    short: str = "",
    argument: bool = False,
    hidden: bool = False,
    comma: bool = False,
    metavar: str = "",
) -> dict[str, Any]:
    """The `metadata` of a dataclass field that has a command-line flag (and, with `range`, bounds)."""
    spec = Flag(help, name, off, path, show_default, short, argument, hidden, comma, metavar)
    return {FLAG: spec} | bounded(range)


def bounded(range: Range | None) -> dict[str, Any]:
    """The `metadata` of a field without a flag whose numbers are checked."""
    return {} if range is None else {RANGE: range}


def flag_of(f: dataclasses.Field[Any]) -> Flag | None:
    spec: Flag | None = f.metadata.get(FLAG)
    return spec


def flagged(kind: type[Any]) -> list[tuple[dataclasses.Field[Any], Flag]]:
    """The fields of dataclass `kind` that have a flag, in order, with their flag."""
    return [(f, spec) for f in dataclasses.fields(kind) if (spec := flag_of(f)) is not None]


# --- the command line ------------------------------------------------------------------------------


def options(
    kind: type[Any], defaults: Any = None, prefix: str = "", given_only: bool = False
) -> list[inspect.Parameter]:
    """The typer parameters of the flagged fields of dataclass `kind`, named `prefix` + the field's name.

    Each defaults to the field's value in `defaults` (an instance; else the field's own default; none:
    required), which typer shows as `[default: X]`. With `given_only` each defaults to None (not given,
    so a config file's value stands) and the help ends in the default instead: "(16)."."""
    hints = _hints(kind)
    params = []
    for f, spec in flagged(kind):
        option = spec.option(f.name)
        default = _default(f, defaults)
        value_type: Any = Path if spec.path else str if spec.comma else _without_none(hints[f.name])
        text = spec.help
        if given_only:
            if spec.show_default:
                text = f"{text.removesuffix('.')} ({_default_text(spec, option, default)})."
            shown: Any = None
        else:
            shown = _cli_value(spec, default)
        if shown is None or given_only:
            value_type = value_type | None
        off = spec.off or ("--no-" + option.removeprefix("--") if value_type is bool else "")
        decls = [f"{option}/{off}"] if off else [option]
        if spec.short:
            decls.append(spec.short)
        show = spec.show_default and not given_only
        if spec.argument:
            named = {"metavar": spec.metavar} if spec.metavar else {}
            info = _typer("Argument", help=text, show_default=show, hidden=spec.hidden, **named)
        else:
            info = _typer("Option", *decls, help=text, show_default=show, hidden=spec.hidden)
        params.append(
            inspect.Parameter(
                prefix + f.name,
                inspect.Parameter.KEYWORD_ONLY,
                default=shown,
                annotation=Annotated[value_type, info],
            )
        )
    return params


def command[F: Callable[..., Any]](fn: F, *sections: list[inspect.Parameter], at: str | None = None) -> F:
    """Give typer `fn`'s own parameters (all but its `**values`) with the derived `sections` inserted
    after parameter `at` (default: at the end), as the command's signature. A derived parameter named
    like one of `fn`'s own takes its place (so `fn` may keep named parameters, declared by a section)."""
    own = [
        p.replace(kind=p.KEYWORD_ONLY) if p.kind is not p.VAR_KEYWORD else p
        for p in inspect.signature(fn, eval_str=True).parameters.values()
    ]
    own = [p for p in own if p.kind is not p.VAR_KEYWORD]
    derived = [p for section in sections for p in section]
    named = {p.name: p for p in derived}
    own = [named.get(p.name, p) for p in own]
    derived = [p for p in derived if p not in own]
    for p in own:  # typer reads the annotations (get_type_hints) before the signature's
        if p.name in named and p.name in fn.__annotations__:
            fn.__annotations__[p.name] = p.annotation
    where = len(own) if at is None else [p.name for p in own].index(at) + 1
    fn.__signature__ = inspect.Signature([*own[:where], *derived, *own[where:]])  # type: ignore[attr-defined]
    return fn


def values_for(kind: type[Any], values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The flagged fields of `kind` that typer parsed into `values` (parameter name -> value, as
    `options` named them), converted to the field's form (a path to a string, "a,b" to a list)."""
    out = {}
    for f, spec in flagged(kind):
        if prefix + f.name in values:
            out[f.name] = _stored(spec, values[prefix + f.name])
    return out


def build[T](kind: type[T], values: dict[str, Any], prefix: str = "", **extra: Any) -> T:
    """Dataclass `kind` from the values typer parsed (and `extra` fields that have no flag)."""
    return kind(**values_for(kind, values, prefix), **extra)


def apply(target: Any, values: dict[str, Any], prefix: str = "") -> None:
    """Set each flagged field of `target` whose flag was given (not None) in `values`."""
    for name, value in values_for(type(target), values, prefix).items():
        if value is not None:
            setattr(target, name, value)


# --- checks ----------------------------------------------------------------------------------------


def choose[E: StrEnum](kind: type[E], value: Any, name: str, error: type[Exception]) -> E:
    """`value` (a JSON string, or already a member) as a member of `kind`; anything else (another
    string, or a number from a hand-written JSON file) is a one-line `error` naming `name` and the choices."""
    try:
        return kind(value)
    except ValueError:
        allowed = ", ".join(member.value for member in kind)
        raise error(f"{name}={value!r}: expected one of {allowed}") from None


def choose_all(obj: Any, error: type[Exception], prefix: str = "", kind: type[Any] | None = None) -> None:
    """Every `StrEnum` field of dataclass `obj` (only those of dataclass `kind`, e.g. a mixin's, when
    given) as a member (JSON and draccus give strings; None stays where the type allows it), a wrong
    value one line naming `prefix` + the field."""
    for f, choices, optional in _choice_fields(kind or type(obj)):
        value = getattr(obj, f.name)
        if value is None and optional:
            continue
        object.__setattr__(obj, f.name, choose(choices, value, prefix + f.name, error))


def check(
    obj: Any,
    error: type[Exception],
    prefix: str = "",
    unflagged: str = "{} (config field)",
    kind: type[Any] | None = None,
) -> None:
    """Refuse a value of dataclass `obj` (of its fields of dataclass `kind`, when given) out of its
    field's range or choices, in one line naming the flag, else `unflagged` with `prefix` + the field."""
    choose_all(obj, error, prefix, kind)
    for f in dataclasses.fields(kind or obj):
        allowed: Range | None = f.metadata.get(RANGE)
        value = getattr(obj, f.name)
        if allowed is None or (value is None and f.default is None) or allowed.accepts(value):
            continue
        spec = flag_of(f)
        where = (
            spec.option(f.name)
            if spec is not None and not spec.argument
            else unflagged.format(prefix + f.name.removesuffix("_"))
        )
        shown = repr(value)
        if len(shown) > 40:  # a number of hundreds of digits
            shown = f"{shown[:12]}... ({len(shown)} characters)"
        huge = allowed.high is None and isinstance(value, int) and abs(value) >= INT_LIMIT
        raise error(f"{where} {shown}: must be {allowed.describe()}{' below 2**63' if huge else ''}")


# --- helpers ---------------------------------------------------------------------------------------


def _hints(kind: type[Any]) -> dict[str, Any]:
    return typing.get_type_hints(kind)


def _choice_fields(kind: type[Any]) -> list[tuple[dataclasses.Field[Any], type[StrEnum], bool]]:
    found = []
    for f in dataclasses.fields(kind):
        hint = _hints(kind)[f.name]
        bare = _without_none(hint)
        if isinstance(bare, type) and issubclass(bare, StrEnum):
            found.append((f, bare, bare is not hint))
    return found


def _without_none(hint: Any) -> Any:
    """`str | None` -> `str` (the option adds its own None: not given)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _default(f: dataclasses.Field[Any], defaults: Any) -> Any:
    if defaults is not None:
        return getattr(defaults, f.name)
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return inspect.Parameter.empty  # required


def _cli_value(spec: Flag, default: Any) -> Any:
    """A stored default as typer shows and parses it."""
    if spec.comma and isinstance(default, list):
        return ",".join(default) or None
    if spec.path and isinstance(default, str):
        return Path(default) if default else None
    return default


def _stored(spec: Flag, value: Any) -> Any:
    """A parsed value as the field stores it."""
    if value is None:
        return None
    if spec.comma:
        return [item for item in str(value).split(",") if item] or None
    if spec.path:
        return str(value)
    return value


def _default_text(spec: Flag, option: str, default: Any) -> str:
    if isinstance(default, bool) and spec.off:
        if spec.off == "--no-" + option.removeprefix("--"):
            return "on" if default else "off"
        return option if default else spec.off  # a pair of names: the default's
    return str(default)


def _typer(what: str, *decls: str, **kwargs: Any) -> Any:
    import typer

    return getattr(typer, what)(*decls, **kwargs)


@dataclass
class Progress:
    """The `--progress/--no-progress` of every long command."""

    progress: bool = dataclasses.field(default=True, metadata=flag("Show a progress bar."))
