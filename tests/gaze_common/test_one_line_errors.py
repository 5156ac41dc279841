"""`gaze_common.cli` as a specification: a user's error is one `error:` line and exit status 2 on both
command lines; a bug keeps its traceback; KEY=VALUE options are parsed or refused naming their flag."""

from __future__ import annotations

import pytest
import typer
from typer.testing import CliRunner

from gaze_common.cli import friendly, key_values
from gaze_common.errors import GazeVlaError, SidecarMismatchError
from gaze_train.errors import ConfigError

RAISED: dict[str, BaseException] = {
    "root": GazeVlaError("out/run: no such run; pass --output"),
    "prep": SidecarMismatchError("gaze/: recorded for another dataset; annotate this one"),
    "train": ConfigError("--lr 0: must be a finite number > 0"),
    "bug": ValueError("an internal mistake"),
    "interrupt": KeyboardInterrupt(),
}

app = typer.Typer()


@app.command()
@friendly
def run(kind: str) -> None:
    raise RAISED[kind]


def invoke(kind: str):
    return CliRunner().invoke(app, [kind])


@pytest.mark.parametrize("kind", ["root", "prep", "train"])
def test_a_user_error_of_either_package_is_one_line_and_exit_status_2(kind):
    result = invoke(kind)
    assert result.exit_code == 2
    assert result.stderr == f"error: {RAISED[kind]}\n" and result.stdout == ""


def test_a_bug_is_not_turned_into_a_line_and_keeps_its_traceback():
    result = invoke("bug")
    assert result.exit_code == 1 and result.exception is RAISED["bug"]
    assert result.exception.__traceback__ is not None and "error:" not in result.stderr


def test_ctrl_c_says_how_to_resume_and_exits_130():
    result = invoke("interrupt")
    assert result.exit_code == 130
    assert result.stderr == "interrupted; run the same command again to resume\n"


def test_key_values_are_split_at_the_first_equals_sign_and_stripped():
    assert key_values([" sigma = 0.5", "path=a=b"], "--option") == {"sigma": "0.5", "path": "a=b"}
    assert key_values(None, "--option") == {}


def test_an_item_without_equals_sign_is_refused_naming_its_flag():
    with pytest.raises(GazeVlaError, match=r"^--option 'sigma': expected KEY=VALUE$"):
        key_values(["sigma"], "--option")
