"""The typed pieces of evaluation and simulation: task names parse in one place, meta/sim.json and the
eval journal and result files keep their on-disk format (files written before the types still load and
write back byte for byte). No scene is built here."""

from __future__ import annotations

import json

import pytest

from gaze_train.choices import EvalPolicy, RenderQuality
from gaze_train.errors import ConfigError, SimError
from gaze_train.evaluation.episodes import episode_jobs, first_seed
from gaze_train.evaluation.journal import read_journal
from gaze_train.evaluation.markdown import markdown_table, split_note
from gaze_train.evaluation.results import EpisodeJob, EvalResult
from gaze_train.evaluation.settings import EvalSettings
from gaze_train.sim.meta import SceneSource, SimMeta
from gaze_train.sim.tasks import Benchmark, LiberoSuite, RobosuiteTask, TaskName, parse_suite


def test_task_names_parse_once_with_their_parts():
    assert [str(t) for t in parse_suite("libero_goal")] == [f"libero_goal:{i}" for i in range(10)]
    assert [str(t) for t in parse_suite("robosuite:lift, pick:red")] == ["lift", "pick:red"]
    assert [str(t) for t in parse_suite("libero_10:3,stack")] == ["libero_10:3", "stack"]
    task = TaskName.parse("libero_object:7")
    assert task.libero is LiberoSuite.object and task.index == 7 and task.benchmark is Benchmark.libero
    assert LiberoSuite.long.max_steps == 520
    pick = TaskName.parse("pick")
    assert pick.robosuite is RobosuiteTask.pick and pick.benchmark is Benchmark.robosuite
    assert [pick.target_for(s) for s in (0, 1)] == ["red", "green"]  # language decides the cube
    assert TaskName.parse("pickplace:can").target_for(0) == "can"
    assert first_seed("libero_spatial:0", None) == 0 and first_seed("lift", None) == 100_000
    assert first_seed("lift", 7) == 7


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("push", "unknown task 'push': use lift, stack"),
        ("libero_spatial", "LIBERO tasks are <suite>:<id>"),
        ("libero_spatial:10", "libero_spatial has tasks 0..9"),
        ("pick:blue", "pick:blue: cubes are red, green"),
        ("pickplace:jam", "objects are milk, bread, cereal, can"),
        ("lift:red", "unknown task 'lift:red'"),
    ],
)
def test_bad_task_names_are_refused_before_any_scene(name, message):
    with pytest.raises(SimError, match=message):
        TaskName.parse(name)


def test_an_empty_robosuite_suite_is_refused():
    with pytest.raises(ConfigError, match="name the tasks"):
        parse_suite("robosuite:")


# meta/sim.json exactly as `sim record` wrote it before it was typed (a LIBERO recording of two tasks)
RECORDED = {
    "task": "libero_spatial:0,libero_spatial:1",
    "tasks": ["libero_spatial:0", "libero_spatial:1"],
    "cameras": {"observation.images.image": "agentview"},
    "size": 64,
    "render_quality": "fast",
    "control_freq": 20,
    "max_steps": 300,
    "scenes": "sampled",
    "episodes": [
        {
            "episode_index": 0,
            "task": "libero_spatial:1",
            "seed": 3,
            "steps": 120,
            "instruction": "pick up the black bowl",
            "init_state": [0.0, 0.25, -1.5],
        }
    ],
    "attempts": 4,
    "skipped_benchmark_scenes": 1,
}


def test_sim_meta_round_trips_byte_for_byte(tmp_path):
    (tmp_path / "meta").mkdir()
    text = json.dumps(RECORDED, indent=2) + "\n"
    (tmp_path / "meta" / "sim.json").write_text(text)
    meta = SimMeta.read(tmp_path)
    assert meta.render_quality is RenderQuality.fast and meta.scenes is SceneSource.sampled
    assert meta.episodes[0].task == "libero_spatial:1" and meta.episodes[0].init_state == [0.0, 0.25, -1.5]
    again = tmp_path / "again"
    (again / "meta").mkdir(parents=True)
    assert meta.write(again).read_text() == text


def test_sim_meta_of_an_older_recording_has_the_defaults_of_its_time(tmp_path):
    older = {k: RECORDED[k] for k in ("task", "cameras", "size", "control_freq", "max_steps")}
    older |= {"task": "libero_spatial:2", "episodes": [{"episode_index": 0, "seed": 51}]}
    meta = SimMeta.from_json(older)
    assert meta.render_quality is RenderQuality.full  # before --render-quality: the scene's own
    assert meta.scenes is SceneSource.benchmark  # before sampling: init state seed % 50
    assert meta.tasks == ["libero_spatial:2"] and meta.episodes[0].task == "libero_spatial:2"
    assert SimMeta.from_json(older | {"task": "lift"}).scenes is SceneSource.seed
    with pytest.raises(SimError, match="only datasets from `gaze-train sim record`"):
        SimMeta.read(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "sim.json").write_text('{"task": "lift"}')
    with pytest.raises(SimError, match="not a meta/sim.json of `gaze-train sim record`"):
        SimMeta.read(tmp_path)


def test_replay_jobs_come_from_the_recorded_episodes(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "sim.json").write_text(json.dumps(RECORDED))
    s = EvalSettings(policy=EvalPolicy.replay, dataset=str(tmp_path), episodes_per_task=0)
    assert episode_jobs(s) == [EpisodeJob("libero_spatial:1", 3, True, 0, [0.0, 0.25, -1.5])]


# A journal exactly as `gaze-train eval` wrote it before jobs and results were typed.
SETTINGS = EvalSettings(suite="robosuite:lift", policy=EvalPolicy.scripted, tasks=["lift"], size=64)
OLD_JOURNAL = (
    '{"settings": {"suite": "robosuite:lift", "policy": "scripted", "checkpoint": null, "dataset": null, '
    '"tasks": ["lift"], "episodes_per_task": 5, "seed": null, "size": 64, "render_quality": null, '
    '"cameras": null, "control_freq": 20, "max_steps": null, "missing_view": null, "paraphrase": false, '
    '"perturb": null, "video_dir": null, "videos_per_task": 1, "device": "cpu", "allow_overlap": false}, '
    '"checkpoint_used": null}\n'
    '{"task": "lift", "seed": 100000, "video": true, "instruction": "pick up the red cube", '
    '"success": true, "steps": 31, "video_path": "v/lift-seed100000.mp4"}\n'
    '{"task": "lift", "seed": 100001, "video": false, "instruction": "pick up the red cube", '
    '"success": false, "steps": 40}\n'
)


def test_a_journal_written_before_the_types_resumes_and_writes_back_the_same_lines(tmp_path):
    path = tmp_path / "eval-robosuite-lift-standard.partial.jsonl"
    path.write_text(OLD_JOURNAL)
    episodes = read_journal(path, SETTINGS, None)
    assert [(e.episode, e.success, e.video_path) for e in episodes] == [
        (("lift", 100000), True, "v/lift-seed100000.mp4"),
        (("lift", 100001), False, None),
    ]
    assert [json.dumps(e.to_json()) for e in episodes] == OLD_JOURNAL.splitlines()[1:]
    with pytest.raises(ConfigError, match="other settings"):
        read_journal(path, EvalSettings(suite="robosuite:lift", policy=EvalPolicy.scripted, size=96), None)


def _old_result() -> dict:
    """A result file as written before the types (key order included), two lift episodes."""
    from dataclasses import asdict

    rate = {"episodes": 2, "successes": 1, "rate": 0.5, "ci95": [0.0945, 0.9055], "mean_steps": 35.5}
    return {
        "policy": "scripted",
        "checkpoint": None,
        "checkpoint_used": None,
        "suite": "robosuite:lift",
        "protocol": "standard",
        "key": "robosuite-lift-standard",
        "settings": json.loads(json.dumps(asdict(SETTINGS))),
        "split": {"checked": False, "reason": "scripted policy (no training scenes)"},
        "tasks": {"lift": {"instruction": "pick up the red cube"} | rate},
        "overall": rate,
        "episodes": [json.loads(line) for line in OLD_JOURNAL.splitlines()[1:]],
    }


def test_a_result_file_written_before_the_types_loads_and_writes_back_byte_for_byte(tmp_path):
    text = json.dumps(_old_result(), indent=2) + "\n"
    (tmp_path / "eval-robosuite-lift-standard.json").write_text(text)
    result = EvalResult.read(tmp_path / "eval-robosuite-lift-standard.json")
    assert result.policy is EvalPolicy.scripted and result.overall.ci95 == (0.0945, 0.9055)
    assert result.settings == SETTINGS and not result.split.checked
    assert json.dumps(result.to_json(), indent=2) + "\n" == text


def test_an_older_result_without_split_intervals_or_steps_still_tabulates():
    old = _old_result()
    del old["split"], old["settings"], old["overall"]["ci95"], old["overall"]["mean_steps"]
    result = EvalResult.from_json(old)
    table = markdown_table({"run": result.summary})
    assert "| **all** | **50 %** (1/2) [9-91 %] |" in table  # the interval computed, no steps
    assert split_note({"run": result}) == ""
