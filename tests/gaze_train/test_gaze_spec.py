"""Typed settings behind `gaze-train`'s flags (issue 23 items 2 and 4): `--gaze` parsed once into a
`GazeSpec` that saves as the string it was given, `overlap`'s saved summary, `eval`'s own checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gaze_train.choices import EvalPolicy
from gaze_train.config import FitConfig, GazeKind, GazeSpec
from gaze_train.errors import ConfigError
from gaze_train.evaluation.settings import EvalSettings
from gaze_train.overlap import OverlapResult, OverlapSummary, RunSplit, select_episodes


@pytest.mark.parametrize(
    ("given", "kind"),
    [("none", GazeKind.none), ("uniform", GazeKind.uniform), ("/data/gaze/fixations", GazeKind.sidecar)],
)
def test_gaze_is_parsed_once_and_saved_as_given(given, kind, tmp_path):
    cfg = FitConfig.from_dict({"dataset": "d", "gaze": given})
    assert cfg.gaze.kind is kind
    assert cfg.uses_sidecar is (kind is GazeKind.sidecar)
    assert (cfg.gaze.sidecar_path is not None) is (kind is GazeKind.sidecar)
    cfg.save(tmp_path / "config.json")
    assert json.loads((tmp_path / "config.json").read_text())["gaze"] == given  # old runs still load
    assert FitConfig.load(tmp_path / "config.json").gaze == cfg.gaze


def test_no_gaze_turns_the_kl_off_and_a_sidecar_named_none_stays_a_sidecar():
    assert not FitConfig(gaze="none", lambda_=1.0).kl_weight_active
    assert FitConfig(gaze="uniform", lambda_=1.0).kl_weight_active
    assert GazeSpec.sidecar("none").sidecar_path is not None  # overlap's --gaze takes only paths
    assert GazeSpec.parse("/a/b/").name == "b" and GazeSpec.parse("none").name == "none"


def test_a_gaze_that_is_not_a_string_is_one_line():
    with pytest.raises(ConfigError, match="gaze 3: expected none, uniform or a sidecar directory"):
        FitConfig.from_dict({"dataset": "d", "gaze": 3})


def test_overlap_summary_keeps_the_saved_keys_and_is_written_once(tmp_path):
    cams = ["observation.images.a", "observation.images.b"]
    overlap = np.array([[0.5, np.nan], [0.7, 0.2]])
    tokens = np.full((2, 2, 16), 1 / 16)
    result = OverlapResult(cams, 4, [1], None, np.array([10, 11]), overlap, tokens, tokens)
    other = tmp_path / "saliency"
    summary = OverlapSummary.of(result, tmp_path, "val", tmp_path / "fixations", {other: result})
    path = summary.write(tmp_path)
    assert path.name == "overlap-fixations-k4.json"
    saved = json.loads(path.read_text())
    assert list(saved) == [
        "run",
        "k",
        "episodes",
        "frames",
        "mean",
        "chance",
        "cameras",
        "gaze",
        "independent",
    ]
    assert saved["chance"] == 4 / 16 and saved["frames"] == 2
    assert saved["cameras"][cams[1]] == {"mean": 0.2, "std": 0.0}
    assert saved["independent"] == {"saliency": {"sidecar": str(other), "mean": result.mean}}


def test_episode_choices_are_members():
    assert RunSplit("val") is RunSplit.val
    assert select_episodes("all", [0, 1], None) == [0, 1]
    assert select_episodes("1,0", [0, 1], None) == [1, 0]
    with pytest.raises(ConfigError, match="--episodes train needs a run directory"):
        select_episodes("train", [0, 1], None)


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"suite": "robosuite:lift"}, "give a run directory or checkpoint"),
        ({"policy": EvalPolicy.replay}, "--policy replay needs --dataset DIR"),
        ({"policy": EvalPolicy.scripted}, "--suite is required"),
    ],
)
def test_eval_settings_refuse_what_the_policy_lacks(settings, message):
    with pytest.raises(ConfigError, match=message):
        EvalSettings(**settings).checked()


def test_eval_settings_parse_the_suite_once_checked():
    s = EvalSettings(suite="robosuite:lift", policy=EvalPolicy.scripted).checked()
    assert s.tasks == ["lift"]
    assert EvalSettings(policy=EvalPolicy.replay, dataset="d").checked().tasks == []
