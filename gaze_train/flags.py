"""A `gaze-train fit` setting declared once: its config field carries its flag and its help.

`FitConfig` / `PolicyConfig` fields that have a flag are declared as
`field(default=..., metadata=flag("What it does."))`: the help is the field's documentation, the flag
name defaults to the field's (`batch_size` -> `--batch-size`). From those fields `options` derives the
typer parameters of `gaze-train fit` (type, choices, `--x/--no-x` pairs, help ending in the default),
and `apply` writes the flags a user gave onto a config, leaving the others to the config file or the
saved run. So a new setting is one field; nothing is retyped in `cli.py`.

Why typer options derived from the dataclasses rather than draccus (which lerobot uses): the command
line keeps typer's `--help` (choice lists, `--foveate/--no-foveate`, the flags users already type) and
the `--config FILE` + flags + `--resume` precedence that `FitConfig` and `resume.py` define.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

FLAG = "flag"


@dataclass(frozen=True)
class Flag:
    """How a config field appears on the command line."""

    help: str
    name: str = ""  # the option, e.g. "--lambda" (default: the field's name with dashes)
    off: str = ""  # a bool's negative option, e.g. "--no-foveate" or "--train-vlm"
    path: bool = False  # a path on the command line, stored as a string
    show_default: bool = True  # end the help with "(DEFAULT)"


def flag(
    help: str, name: str = "", off: str = "", path: bool = False, show_default: bool = True
) -> dict[str, Flag]:
    """The `metadata` of a dataclass field that has a command-line flag."""
    return {FLAG: Flag(help, name, off, path, show_default)}


def _default_text(spec: Flag, option: str, default: Any) -> str:
    if isinstance(default, bool) and spec.off:
        if spec.off == "--no-" + option.removeprefix("--"):
            return "on" if default else "off"
        return option if default else spec.off  # a pair of names: the default's
    return str(default)


def options(kind: type[Any], defaults: Any, prefix: str = "") -> list[inspect.Parameter]:
    """The typer parameters of the flagged fields of dataclass `kind`, each defaulting to None (not
    given); `defaults` is an instance whose values the help quotes. Parameter names are `prefix` +
    the field's name."""
    hints = typing.get_type_hints(kind)
    params = []
    for f in dataclasses.fields(kind):
        spec: Flag | None = f.metadata.get(FLAG)
        if spec is None:
            continue
        option = spec.name or "--" + f.name.removesuffix("_").replace("_", "-")
        default = getattr(defaults, f.name)
        text = spec.help
        if spec.show_default:
            text = f"{text.removesuffix('.')} ({_default_text(spec, option, default)})."
        decls = [f"{option}/{spec.off}"] if spec.off else [option]
        value_type = Path if spec.path else _without_none(hints[f.name])
        annotation = Annotated[value_type | None, _typer_option(decls, text)]  # type: ignore[valid-type]
        params.append(
            inspect.Parameter(
                prefix + f.name, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=annotation
            )
        )
    return params


def apply(target: Any, values: dict[str, Any], prefix: str = "") -> None:
    """Set each flagged field of `target` whose flag was given (not None) in `values` (parameter name
    -> value, as `options` named them)."""
    for f in dataclasses.fields(target):
        spec: Flag | None = f.metadata.get(FLAG)
        value = values.get(prefix + f.name)
        if spec is not None and value is not None:
            setattr(target, f.name, str(value) if spec.path else value)


def _without_none(hint: Any) -> Any:
    """`str | None` -> `str` (the option adds its own None: not given)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _typer_option(decls: list[str], help: str) -> Any:
    import typer

    return typer.Option(*decls, help=help)
