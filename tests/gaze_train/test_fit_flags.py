"""`gaze-train fit`'s settings are declared once, as config fields with a flag (`gaze_common.settings_cli`): the
command line's options, their help and their defaults come from those fields, and a flag given lands on
the field it names."""

from __future__ import annotations

import dataclasses
import json

import typer.main

from gaze_common.settings_cli import FLAG
from gaze_train.cli import app
from gaze_train.config import FitConfig, PolicyConfig
from tests.support.train import train_cli

# What users type today (README, Makefile, configs): these must keep working.
USER_FLAGS = {
    "--gaze", "--config", "--output", "--steps", "--batch-size", "--lambda", "--lambda-warmup",
    "--foveate", "--no-foveate", "--lr", "--seed", "--workers", "--language", "--vision",
    "--freeze-vision", "--train-vision", "--action-head", "--attention-layers", "--attention",
    "--kl-heads", "--grid", "--geometry", "--cache-frames", "--no-cache-frames", "--mixed-precision",
    "--policy", "--vlm", "--pretrained", "--gaze-layer", "--train-expert-only", "--train-vlm",
    "--resume", "--overwrite", "--wandb", "--no-wandb", "--progress", "--no-progress",
}  # fmt: skip


def fit_options() -> dict[str, str]:
    """option name -> help, of the `fit` command typer builds."""
    command = typer.main.get_command(app).commands["fit"]  # type: ignore[attr-defined]
    found = {}
    for param in command.params:
        for name in [*param.opts, *param.secondary_opts]:
            found[name] = getattr(param, "help", "") or ""
    return found


def test_the_flags_users_type_are_all_there():
    assert set(fit_options()) >= USER_FLAGS


def test_each_flagged_field_is_an_option_whose_help_ends_in_its_default():
    options = fit_options()
    for kind, defaults in ((FitConfig, FitConfig()), (PolicyConfig, PolicyConfig())):
        for f in dataclasses.fields(kind):
            spec = f.metadata.get(FLAG)
            if spec is None:
                continue
            name = spec.name or "--" + f.name.removesuffix("_").replace("_", "-")
            assert options[name].startswith(spec.help.removesuffix(".")), name
            default = getattr(defaults, f.name)
            if spec.show_default and not isinstance(default, bool):
                assert options[name].endswith(f"({default}).") or options[name].endswith(f"({default})"), name
    assert options["--foveate"].endswith("(off).") and options["--freeze-vision"].endswith(
        "(--freeze-vision)."
    )


def test_each_flag_given_lands_on_its_field(tiny_dataset, tmp_path, reset_accelerate):
    run = tmp_path / "run"
    args = [
        "fit", tiny_dataset, "--output", run, "--steps", 7, "--batch-size", 3, "--lambda", 0.3,
        "--lambda-warmup", 2, "--lr", 0.002, "--seed", 5, "--workers", 0, "--language", "learned",
        "--vision", "patch", "--train-vision", "--action-head", "flow", "--attention-layers", "mean",
        "--attention", "self", "--kl-heads", "each", "--grid", 4, "--geometry", "pad-center",
        "--cache-frames", "--mixed-precision", "no", "--no-wandb", "--no-foveate", "--train-vlm",
        "--gaze-layer", "penultimate", "--no-progress", "--stop-after", 0,
    ]  # fmt: skip
    train_cli(*args)
    saved = json.loads((run / "config.json").read_text())
    policy = saved.pop("policy")
    assert {k: saved[k] for k in ("steps", "batch_size", "lambda", "lambda_warmup", "lr", "seed")} == {
        "steps": 7, "batch_size": 3, "lambda": 0.3, "lambda_warmup": 2, "lr": 0.002, "seed": 5,
    }  # fmt: skip
    assert (saved["num_workers"], saved["kl_heads"], saved["cache_frames"], saved["mixed_precision"]) == (
        0, "each", True, "no",
    )  # fmt: skip
    assert (saved["wandb"], saved["foveate"], saved["output"]) == (False, False, str(run))
    assert {k: policy[k] for k in ("vision", "freeze_vision_encoder", "action_head", "attention_layers")} == {
        "vision": "patch", "freeze_vision_encoder": False, "action_head": "flow", "attention_layers": "mean",
    }  # fmt: skip
    assert (policy["attention"], policy["grid"], policy["geometry"], policy["gaze_layer"]) == (
        "self", 4, "pad-center", "penultimate",
    )  # fmt: skip
    assert (policy["train_expert_only"], policy["language"], policy["backbone"]) == (False, "learned", "lean")
