"""`gaze-train`: the trainer's command line. `fit`, `eval` and `sim` arrive with issues 4-6."""

from __future__ import annotations

import typer

app = typer.Typer(
    name="gaze-train",
    help="Train and evaluate VLA policies with a gaze prior from a gaze-prep sidecar (in development: "
    "only `version` exists so far).",
    no_args_is_help=True,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Keeps `gaze-train` a command group while it has a single command."""


@app.command()
def version() -> None:
    """Print the gaze-train version."""
    from gaze_train import __version__

    typer.echo(__version__)


def main() -> None:
    app(prog_name="gaze-train")
