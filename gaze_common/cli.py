"""Command-line glue shared by `gaze-prep` and `gaze-train`: their apps, one-line errors and KEY=VALUE
options."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import typer

from gaze_common.errors import GazeVlaError


def command_app(help: str, name: str | None = None) -> typer.Typer:
    """A `gaze-prep` / `gaze-train` app (or sub-app, `gaze-train sim`).

    Its help is written as click writes it, not as rich's table: at 80 columns rich gives the type
    column a width of its own and folds a choice list mid-word (`<stretch|pad-cen` / `ter|...>`),
    and cuts a `--no-x` flag short. click keeps an option and its choices on one line and wraps the help
    beside it (tests/gaze_common/test_help_width.py renders every command at 80 columns)."""
    return typer.Typer(
        name=name,
        help=help,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        rich_markup_mode=None,
        # The terminal's width, as rich's help had (click's own cap is 80 columns).
        context_settings={"max_content_width": 100_000},
    )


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
