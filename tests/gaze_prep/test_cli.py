"""`gaze-prep`'s command line: help that explains, and no heavy imports on the --help path."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.support.prep import cli


@pytest.mark.parametrize("command", ["annotate", "validate", "inspect", "render"])
def test_every_command_explains_itself(command):
    text = cli(command, "--help").stdout
    assert "Usage" in text and len(text.splitlines()) > 5


def test_annotate_help_names_the_knobs():
    text = cli("annotate", "--help").stdout
    for flag in (
        "--source",
        "--output",
        "--patch-grid",
        "--window",
        "--weights",
        "--geometry",
        "--cameras",
        "--episodes",
        "--workers",
        "--executor",
        "--overwrite",
        "--skip-errors",
        "--dry-run",
    ):
        assert flag in text, flag


def test_annotate_choices_come_from_the_registry():
    from gaze_prep.sources import SOURCES

    # The --no-x flags parse (an unknown option would be refused before --source is checked), so a
    # flag can undo a default; the bad source is then refused with every registered name offered.
    undo = ("--no-skip-errors", "--no-overwrite", "--no-progress", "--no-dry-run")
    result = cli("annotate", "missing-dataset", *undo, "--source", "nope", expect=2)
    assert "No such option" not in result.output and "--source" in result.output
    for name in SOURCES:  # kinematic included (the old help text left it out)
        assert f"'{name}'" in result.output, name


def test_help_does_not_import_torch_or_lerobot():
    code = (
        "import sys; from typer.testing import CliRunner; from gaze_prep.cli import app; "
        "r = CliRunner().invoke(app, ['annotate', '--help']); assert r.exit_code == 0; "
        "print(sorted(m for m in ('torch', 'lerobot', 'zarr', 'datatrove') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
