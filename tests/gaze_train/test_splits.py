"""Evaluation scenes vs training scenes as a specification (`gaze_train.evaluation.splits`, and
`gaze_train.evaluation.episodes.check_split` that `gaze-train eval` asks before any scene is built).

robosuite scenes, from a hand-written `meta/sim.json`: the seed is the scene, so nothing is simulated.
LIBERO's init-state comparison is specified in tests/gaze_train/test_libero.py
(`test_split_check_finds_benchmark_scenes_in_training_data`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from gaze_train.choices import EvalPolicy
from gaze_train.config import FitConfig
from gaze_train.errors import ConfigError
from gaze_train.evaluation.episodes import check_split, episode_jobs
from gaze_train.evaluation.results import EpisodeJob, SplitCheck
from gaze_train.evaluation.settings import EvalSettings
from gaze_train.evaluation.splits import describe, overlapping_jobs
from gaze_train.sim.meta import SimMeta


def _meta(*episodes: tuple[str, int]) -> SimMeta:
    """A `sim record` dataset's metadata: one recorded episode per (task, seed)."""
    return SimMeta.from_json(
        {
            "task": episodes[0][0],
            "tasks": sorted({task for task, _ in episodes}),
            "cameras": {"observation.images.front": "frontview"},
            "size": 64,
            "control_freq": 20,
            "max_steps": 300,
            "episodes": [{"episode_index": i, "task": t, "seed": s} for i, (t, s) in enumerate(episodes)],
        }
    )


def _trained_run(tmp_path: Path, *episodes: tuple[str, int]) -> Path:
    """A run directory whose config.json names a training dataset recorded from `episodes`."""
    dataset = tmp_path / "recorded"
    (dataset / "meta").mkdir(parents=True)
    _meta(*episodes).write(dataset)
    run = tmp_path / "run"
    run.mkdir()
    FitConfig(dataset=str(dataset)).save(run / "config.json")
    return run


def _settings(run: Path, seed: int | None, allow_overlap: bool = False) -> EvalSettings:
    return EvalSettings(
        suite="pick:red",
        tasks=["pick:red"],
        checkpoint=str(run),
        seed=seed,
        episodes_per_task=2,
        allow_overlap=allow_overlap,
    )


def _jobs(task: str, *seeds: int) -> list[EpisodeJob]:
    return [EpisodeJob(task, seed, False) for seed in seeds]


# --- which scenes are the same -----------------------------------------------------------------------


def test_the_same_task_and_seed_is_the_same_scene():
    assert overlapping_jobs(_jobs("pick:red", 0, 1, 2), _meta(("pick:red", 1))) == _jobs("pick:red", 1)


def test_tasks_of_one_environment_share_their_scenes():
    # pick:green and stack both run robosuite's Stack scene: seed 5 places the cubes the same way
    assert overlapping_jobs(_jobs("pick:green", 5), _meta(("stack", 5))) == _jobs("pick:green", 5)


def test_tasks_of_another_environment_never_overlap():
    assert overlapping_jobs(_jobs("pick:red", 1), _meta(("lift", 1))) == []


def test_describe_names_the_first_scenes_and_counts_the_rest():
    assert describe(_jobs("pick:red", 1, 2, 3, 4, 5, 6)) == (
        "pick:red seed 1, pick:red seed 2, pick:red seed 3, pick:red seed 4 and 2 more"
    )


# --- the check eval runs -----------------------------------------------------------------------------


def test_disjoint_scenes_pass_and_are_recorded_as_checked(tmp_path):
    run = _trained_run(tmp_path, ("pick:red", 0), ("pick:red", 1))
    settings = _settings(run, seed=None)  # eval's own seeds start at 100000
    check = check_split(settings, episode_jobs(settings))
    assert check == SplitCheck(True, dataset=str(tmp_path / "recorded"), overlapping=())


def test_an_evaluation_scene_that_was_trained_on_is_refused_naming_it(tmp_path):
    run = _trained_run(tmp_path, ("pick:red", 0), ("pick:red", 1))
    settings = _settings(run, seed=1)  # seeds 1 and 2: 1 is a training scene
    with pytest.raises(ConfigError) as refused:
        check_split(settings, episode_jobs(settings))
    message = str(refused.value)
    assert message.startswith(
        "1 of 2 evaluation scenes are scenes the policy was trained on (pick:red seed 1; training scenes "
        f"from {tmp_path / 'recorded'}/meta/sim.json)"
    )
    assert "--allow-overlap" in message and "\n" not in message


def test_allow_overlap_runs_and_marks_the_overlapping_episodes(tmp_path):
    run = _trained_run(tmp_path, ("pick:red", 0), ("pick:red", 1))
    settings = _settings(run, seed=1, allow_overlap=True)
    check = check_split(settings, episode_jobs(settings))
    assert check.checked and check.overlapping == (("pick:red", 1),)
    assert check.to_json()["overlapping_episodes"] == 1


def test_a_scripted_policy_has_no_training_scenes_to_check(tmp_path):
    settings = EvalSettings(suite="pick:red", tasks=["pick:red"], policy=EvalPolicy.scripted)
    check = check_split(settings, episode_jobs(settings))
    assert check == SplitCheck(False, reason="scripted policy (no training scenes)")


def test_a_training_dataset_not_recorded_here_is_not_checked(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    FitConfig(dataset=str(tmp_path / "teleop")).save(run / "config.json")  # no meta/sim.json there
    settings = _settings(run, seed=1)
    check = check_split(settings, episode_jobs(settings))
    assert check == SplitCheck(False, reason="training dataset has no meta/sim.json")
