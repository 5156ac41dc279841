"""Command-line glue shared by `gaze-prep` and `gaze-train`: one-line errors and KEY=VALUE options."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import typer

from gaze_common.errors import GazeVlaError


def friendly[F: Callable[..., Any]](fn: F) -> F:
    """User errors become one line on stderr and exit status 2; bugs keep their traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except GazeVlaError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
        except KeyboardInterrupt:
            typer.echo("interrupted; run the same command again to resume", err=True)
            raise typer.Exit(130)

    return wrapper  # type: ignore[return-value]


def key_values(items: list[str] | None, flag: str) -> dict[str, str]:
    """`["a=1", "b=x"]` -> `{"a": "1", "b": "x"}`; an item without `=` is a one-line error naming `flag`."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise GazeVlaError(f"{flag} {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out
