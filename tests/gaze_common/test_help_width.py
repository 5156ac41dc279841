"""Every `gaze-prep` / `gaze-train` command's --help at 80 columns keeps its words whole (issue 23 item
9): each choice list on one line, each flag and each word of an option's help as written."""

from __future__ import annotations

import enum
import re
from typing import Any

import pytest
import typer.main
from typer.testing import CliRunner

from gaze_prep.cli import app as prep_app
from gaze_train.cli import app as train_app

APPS = {"gaze-prep": prep_app, "gaze-train": train_app}


def _commands(group: Any, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    found = []
    for name, command in getattr(group, "commands", {}).items():
        if command.hidden:
            continue
        found.append(((*path, name), command))
        found += _commands(command, (*path, name))
    return found


COMMANDS = [
    pytest.param(prog, path, command, id=" ".join((prog, *path)))
    for prog, app in APPS.items()
    for path, command in _commands(typer.main.get_command(app))
]


def _choices(param: Any) -> list[str]:
    kind = param.type_descriptor.annotation
    return [m.value for m in kind] if isinstance(kind, type) and issubclass(kind, enum.Enum) else []


@pytest.mark.parametrize(("prog", "path", "command"), COMMANDS)
def test_help_at_80_columns_breaks_no_word(prog, path, command):
    result = CliRunner().invoke(APPS[prog], [*path, "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    text = result.stdout
    assert max(len(line) for line in text.splitlines()) <= 80
    words = set(text.split())
    for param in command.params:
        if getattr(param, "hidden", False):
            continue
        for choices in filter(None, [_choices(param)]):
            assert "|".join(choices) in text, (param.name, choices)  # the list, on one line
        if param.param_type_name == "option":  # its flags, not cut short
            for flag in (*param.opts, *param.secondary_opts):
                assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", text), flag
        for word in (getattr(param, "help", None) or "").split():
            if "-" in word:  # prose may wrap at a hyphen, as "comma-" / "separated"
                assert all(part in text for part in word.split("-")), (param.name, word)
            else:
                assert word in words, (param.name, word)
