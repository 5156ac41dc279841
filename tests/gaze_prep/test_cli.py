"""The command line: help that explains, and no heavy imports on the --help path."""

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


def test_gaze_train_skeleton_runs():
    from typer.testing import CliRunner

    from gaze_train.cli import app

    result = CliRunner().invoke(app, ["version"])
    assert result.exit_code == 0 and result.stdout.strip() == "0.1.0"


def test_fit_help_lists_choices_and_config_defaults_without_torch():
    code = (
        "import sys; from typer.testing import CliRunner; from gaze_train.cli import app; "
        "r = CliRunner().invoke(app, ['fit', '--help'], env={'COLUMNS': '400'}); assert r.exit_code == 0; "
        "print(sorted(m for m in ('torch', 'lerobot', 'zarr', 'datatrove') if m in sys.modules)); "
        "print(r.stdout)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    modules, text = out.split("\n", 1)
    assert modules == "[]"
    for choices in (
        "<lean|smolvla|pi0|pi05>",
        "<learned|minilm>",
        "<last|mean>",
        "<readout|self>",
        "<mean|each>",
        "<l1|flow>",
        "<last|penultimate|expert>",
        "<stretch|pad-center|pad-bottomright|pad-topleft>",
    ):
        assert choices in text, choices
    for flag in ("--no-foveate", "--no-cache-frames", "--no-wandb", "--train-vlm"):
        assert flag in text, flag
    # defaults quoted from FitConfig, so they cannot drift from what a run uses
    assert "Total optimiser steps (2000)" in text and "Peak AdamW learning rate (0.0003)" in text
