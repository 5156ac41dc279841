"""`gaze-train`'s command line: help that lists its choices and defaults, and no heavy imports on --help."""

from __future__ import annotations

import subprocess
import sys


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
