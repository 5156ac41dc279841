"""Every derived command's options are its settings dataclasses' flagged fields (`gaze_common.settings_cli`):
the same names, the same defaults (`gaze-train fit`: None, "not given"), the same choices, and each
field's range refused under the option's name. The gaze knobs follow one rule in both doors."""

from __future__ import annotations

import dataclasses
import enum
import math
from pathlib import Path
from typing import Any

import pytest
import typer.main
from typer.testing import CliRunner

from gaze_common import settings_cli
from gaze_common.settings_cli import RANGE, Range, flagged
from gaze_prep import cli as prep_cli
from gaze_prep.errors import GazePrepError
from gaze_train import cli as train_cli
from gaze_train.config import FitConfig
from gaze_train.errors import ConfigError
from gaze_train.gaze_settings import GazeFields

# command (its path in its app) -> (its app, its sections: (dataclass, the instance whose values are the
# defaults, prefix, whether a flag left out is None: "not given", so a config file's value stands))
Section = tuple[type[Any], Any, str, bool]


def _plain(kinds: tuple[type[Any], ...]) -> list[Section]:
    return [(kind, None, "", False) for kind in kinds]


COMMANDS: dict[str, tuple[Any, list[Section]]] = {
    "annotate": (prep_cli.app, _plain(prep_cli.ANNOTATE_SECTIONS)),
    "finetune-glc": (prep_cli.app, _plain(prep_cli.FINETUNE_SECTIONS)),
    "validate": (prep_cli.app, _plain(prep_cli.VALIDATE_SECTIONS)),
    "inspect": (prep_cli.app, _plain(prep_cli.INSPECT_SECTIONS)),
    "render": (prep_cli.app, _plain(prep_cli.RENDER_SECTIONS)),
    "view": (prep_cli.app, _plain(prep_cli.VIEW_SECTIONS)),
    "collect": (prep_cli.app, _plain(prep_cli.COLLECT_SECTIONS)),
    "fit": (
        train_cli.app,
        _plain(train_cli.FIT_OWN) + [(kind, d, prefix, True) for kind, d, prefix in train_cli.FIT_SECTIONS],
    ),
    "eval": (train_cli.app, _plain(train_cli.EVAL_SECTIONS)),
    "sim record": (train_cli.app, _plain(train_cli.SIM_RECORD_SECTIONS)),
    "sim replay": (train_cli.app, _plain(train_cli.SIM_REPLAY_SECTIONS)),
    "sim calibrate": (train_cli.app, _plain(train_cli.SIM_CALIBRATE_SECTIONS)),
    "overlap": (train_cli.app, _plain(train_cli.OVERLAP_SECTIONS)),
    "report": (train_cli.app, _plain(train_cli.REPORT_SECTIONS)),
    "export": (train_cli.app, _plain(train_cli.EXPORT_SECTIONS)),
}


def _params(app: Any, name: str) -> dict[str, Any]:
    command = typer.main.get_command(app)
    for part in name.split():  # "sim record": the group, then its command
        command = command.commands[part]  # type: ignore[attr-defined]
    return {p.name: p for p in command.params}


def _expected_names(spec: settings_cli.Flag, field: dataclasses.Field[Any], is_bool: bool) -> set[str]:
    option = spec.option(field.name)
    names = {option}
    if spec.off or is_bool:
        names.add(spec.off or "--no-" + option.removeprefix("--"))
    if spec.short:
        names.add(spec.short)
    return set() if spec.argument else names


def _refused(allowed: Range) -> Any:
    return allowed.low - 1 if allowed.integer else math.nan


@pytest.mark.parametrize("name", COMMANDS)
def test_a_commands_options_are_its_settings_fields(name):
    app, sections = COMMANDS[name]
    params = _params(app, name)
    derived = set()
    for kind, defaults, prefix, given_only in sections:
        for field, spec in flagged(kind):
            param = params[prefix + field.name]
            derived.add(param.name)
            value = (
                getattr(defaults, field.name) if defaults is not None else settings_cli._default(field, None)
            )
            is_bool = isinstance(value, bool)
            assert set(param.opts) | set(param.secondary_opts) - {""} >= _expected_names(spec, field, is_bool)
            if spec.argument:
                assert param.param_type_name == "argument", field.name
            if given_only:
                assert param.default is None, field.name
            elif value is inspect_empty():
                assert param.required, field.name
            else:
                shown = settings_cli._cli_value(spec, value)
                assert param.default == (shown.value if isinstance(shown, enum.Enum) else shown) or (
                    param.default == shown
                ), field.name
            kind_hint = settings_cli._without_none(settings_cli._hints(kind)[field.name])
            if isinstance(kind_hint, type) and issubclass(kind_hint, enum.Enum):
                assert param.type_descriptor.annotation is kind_hint, (
                    field.name
                )  # its choices, listed by --help
    # Nothing on the command line that is not a settings field.
    assert set(params) == derived


@pytest.mark.parametrize("name", COMMANDS)
def test_each_range_is_refused_under_its_options_name(name):
    app, sections = COMMANDS[name]
    params = _params(app, name)
    error = GazePrepError if app is prep_cli.app else ConfigError
    for kind, _, prefix, _ in sections:
        for field, spec in flagged(kind):
            allowed = field.metadata.get(RANGE)
            if allowed is None:
                continue
            assert spec.option(field.name) in params[prefix + field.name].opts
            instance = _instance(kind)
            setattr(instance, field.name, _refused(allowed))
            with pytest.raises(error, match=f"^{spec.option(field.name)} "):
                settings_cli.check(instance, error)


def _instance(kind: type[Any]) -> Any:
    """`kind` with each required field given an accepted value (a number its range accepts, "x", a path)."""
    hints = settings_cli._hints(kind)
    required = {}
    for f in dataclasses.fields(kind):
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            allowed = f.metadata.get(RANGE)
            hint = hints[f.name]
            bare = settings_cli._without_none(hint)
            if allowed is not None:
                required[f.name] = int(allowed.low) + 1
            elif isinstance(bare, type) and issubclass(bare, enum.Enum):
                required[f.name] = next(iter(bare))
            else:
                required[f.name] = "x" if hint is str else [Path("x")] if hint == list[Path] else Path("x")
    return kind(**required)


def inspect_empty() -> Any:
    import inspect

    return inspect.Parameter.empty


def test_the_gaze_knobs_follow_one_rule_in_both_doors():
    fit = {f.name: f for f in dataclasses.fields(FitConfig)}
    plugin = {f.name: f for f in dataclasses.fields(GazeFields)}
    for mine, theirs in (("lambda_", "gaze_lambda"), ("overlap_k", "gaze_overlap_k")):
        assert fit[mine].metadata[RANGE] is plugin[theirs].metadata[RANGE]
    with pytest.raises(ConfigError, match=r"^--lambda nan: must be a finite number >= 0$"):
        FitConfig(lambda_=math.nan).check()
    with pytest.raises(ConfigError, match=r"^--policy.gaze_lambda nan: must be a finite number >= 0$"):
        GazeFields(gaze_lambda=math.nan).check_gaze_fields()
    with pytest.raises(ConfigError, match=r"^--policy.gaze_overlap_k 0: must be an integer >= 1$"):
        GazeFields(gaze_overlap_k=0).check_gaze_fields()
    with pytest.raises(ConfigError, match=r"^--policy.gaze_layer='x': expected one of"):
        GazeFields(gaze_layer="x").check_gaze_fields()  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["eval", "--policy", "scripted", "--suite", "lift", "--workers", "0"], "--workers 0: must be"),
        (["eval", "--policy", "scripted", "--suite", "lift", "--seed", "-1"], "--seed -1: must be"),
        (["overlap", "run", "--dataset", "d", "--gaze", "g", "--k", "0"], "--k 0: must be"),
        (["sim", "record", "--task", "lift", "--episodes", "0", "--out", "o"], "--episodes 0: must be"),
        (
            ["sim", "calibrate", "--suite", "libero_goal", "--out", "c.json", "--task", "10"],
            "--task 10: must be",
        ),
        (
            ["sim", "calibrate", "--suite", "libero_goal", "--out", "no/c.json"],
            "--out no/c.json: the folder no ",
        ),
        (
            ["sim", "record", "--task", "lift", "--episodes", "1", "--out", "o", "--cameras", "x"],
            "--cameras 'x': ",
        ),
        (["render", "s", "--episode", "0", "--frames", "0"], "--frames 0: must be"),  # was a traceback
        (["render", "s", "--episode", "-1"], "--episode -1: must be"),
        (["view", "s", "--k", "0"], "--k 0: must be"),
        (["collect", "d", "--port", "65536"], "--port 65536: must be"),
    ],
)
def test_a_derived_commands_refusal_names_its_flag_before_anything_runs(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    app = prep_cli.app if args[0] in ("render", "view", "collect") else train_cli.app
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output  # friendly's exit status for a refused setting
    assert f"error: {message}" in result.output
    assert list(tmp_path.iterdir()) == []  # nothing written
