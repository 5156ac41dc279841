"""`gaze-train report` as a specification: the Markdown it writes from run directories made by hand in
tmp_path (config.json, metrics.jsonl, eval/eval-KEY.json, overlap-*.json), and what it refuses.

The paired comparison's table and its refusal of runs on different episodes are specified in
tests/gaze_train/test_paired.py (`test_report_shows_the_paired_table_and_refuses_unpaired_runs`).
One report of three runs is written per module; each test reads one part of it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gaze_train.errors import RunError
from gaze_train.evaluation.results import EpisodeResult
from gaze_train.evaluation.stats import summarise
from gaze_train.report import write_report

SPATIAL = "libero_spatial:0"


def _run(root: Path, name: str, gaze: str, lambda_: float) -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    config = {"dataset": "/data/d", "gaze": gaze, "lambda": lambda_, "foveate": False, "policy": {}}
    (run / "config.json").write_text(json.dumps(config))
    return run


def _metrics(run: Path, train_loss: float, val_loss: float) -> None:
    rows = [
        {"step": 10, "split": "train", "action_loss": 0.5},
        {"step": 20, "split": "train", "action_loss": train_loss},
        {"step": 20, "split": "val", "action_loss": val_loss},
    ]
    rows = [r | {"overlap": 0.3, "kl": 1.0} for r in rows]  # logged by every run, gaze or not
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _result(
    run: Path, key: str, suite: str, outcomes: list[tuple[str, int, bool, int]], split: dict | None
) -> dict:
    """Write RUN/eval/eval-KEY.json for episodes (task, seed, success, steps); returns its JSON."""
    episodes = [
        EpisodeResult(task, seed, False, f"instruction of {task}", ok, steps)
        for task, seed, ok, steps in outcomes
    ]
    result = {"key": key, "suite": suite, "protocol": "standard", "split": split}
    result |= summarise(episodes).to_json() | {"episodes": [e.to_json() for e in episodes]}
    (run / "eval" / f"eval-{key}.json").write_text(json.dumps(result))
    return result


CHECKED = {"checked": True, "dataset": "/data/d", "overlapping_episodes": 0, "overlapping": []}


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> str:
    root = tmp_path_factory.mktemp("report")
    baseline = _run(root, "baseline", "none", 0.0)
    _metrics(baseline, 0.12345, 0.2)
    _result(
        baseline,
        "spatial-standard",
        "libero_spatial",
        [(SPATIAL, s, s < 2, 10 + 2 * s) for s in range(3)],
        CHECKED,
    )
    # a result file from before intervals and mean steps: the report computes the interval itself
    old = _result(
        baseline, "pick-red-standard", "pick:red", [("pick:red", 0, True, 9), ("pick:red", 1, False, 9)], None
    )
    for rate in (old["tasks"]["pick:red"], old["overall"]):
        rate["ci95"] = rate["mean_steps"] = None
    (baseline / "eval" / "eval-pick-red-standard.json").write_text(json.dumps(old))

    gaze = _run(root, "gaze", "/data/fixations", 0.1)
    _metrics(gaze, 0.1, 0.15)
    marked = CHECKED | {"overlapping_episodes": 1, "overlapping": [[SPATIAL, 0]]}
    _result(gaze, "spatial-standard", "libero_spatial", [(SPATIAL, s, True, 12) for s in range(3)], marked)
    summary = {"gaze": "/data/fixations", "k": 10, "mean": 0.42, "chance": 10 / 256, "cameras": {}}
    (gaze / "overlap-fixations-k10.json").write_text(json.dumps(summary))

    fresh = _run(root, "fresh", "uniform", 0.1)  # nothing trained or evaluated yet
    return write_report([baseline, gaze, fresh], root / "out").read_text()


def _row(text: str, first_cell: str) -> str:
    rows = [line for line in text.splitlines() if line.startswith(f"| {first_cell} |")]
    assert len(rows) == 1, rows
    return rows[0]


# --- the runs table ----------------------------------------------------------------------------------


def test_a_run_row_gives_its_variant_last_step_and_final_losses(report):
    assert _row(report, "baseline") == "| baseline | no gaze | 20 | 0.1235 | 0.2000 | - |"


def test_a_sidecar_run_row_names_the_sidecar_lambda_and_its_measured_overlap(report):
    assert _row(report, "gaze") == (
        "| gaze | fixations, lambda 0.1 | 20 | 0.1000 | 0.1500 | 0.420 vs fixations (k=10, chance 0.039) |"
    )


def test_a_run_with_nothing_logged_yet_shows_dashes(report):
    assert _row(report, "fresh") == "| fresh | uniform, lambda 0.1 | - | - | - | - |"


# --- success tables ----------------------------------------------------------------------------------


def test_a_success_cell_gives_rate_count_wilson_interval_and_mean_steps(report):
    # Wilson 95 % by hand: 2/3 -> [0.208, 0.939]; 3/3 -> [0.438, 1]
    assert _row(report, f"{SPATIAL} (instruction of {SPATIAL})") == (
        f"| {SPATIAL} (instruction of {SPATIAL}) | 67 % (2/3) [21-94 %], 12 steps | "
        "100 % (3/3) [44-100 %], 12 steps |"
    )


def test_the_all_tasks_row_is_bold(report):
    assert "| **all** | **67 %** (2/3) [21-94 %], 12 steps | **100 %** (3/3) [44-100 %], 12 steps |" in report


def test_an_older_result_file_gets_its_wilson_interval_computed(report):
    # 1/2 -> [0.095, 0.905]; no mean steps recorded, so none shown
    assert _row(report, "pick:red (instruction of pick:red)") == (
        "| pick:red (instruction of pick:red) | 50 % (1/2) [9-91 %] |"
    )


def test_tables_are_headed_by_suite_and_protocol_with_runs_as_columns(report):
    assert "## Success per task: libero_spatial, standard\n\n| task | baseline | gaze |" in report
    assert "## Success per task: pick:red, standard\n\n| task | baseline |" in report


def test_a_checked_split_is_noted_under_its_table(report):
    assert "baseline: no evaluation scene is a training scene (/data/d/meta/sim.json)." in report


def test_episodes_run_in_training_scenes_are_marked_in_bold(report):
    assert "**gaze: 1 of 3 episodes ran in scenes the policy was trained on (--allow-overlap)" in report


def test_a_table_of_one_run_has_no_paired_comparison(report):
    assert "### Checkpoints paired: libero_spatial, standard" in report
    assert "### Checkpoints paired: pick:red" not in report


def test_the_papers_libero_spatial_numbers_appear_once_for_each_runs_variant(report):
    row = "| the paper's Table 8 (other policy, data and budget) | 85.9 % (no gaze) | 95.5 % (gaze) |"
    assert row in report and report.count("the paper's Table 8") == 1


# --- refusals ----------------------------------------------------------------------------------------


def test_runs_with_the_same_directory_name_are_refused(tmp_path):
    runs = [_run(tmp_path / "a", "run", "none", 0.0), _run(tmp_path / "b", "run", "none", 0.0)]
    with pytest.raises(RunError, match=r"^runs need distinct directory names to be told apart: run, run$"):
        write_report(runs, tmp_path / "out")


def test_a_folder_that_is_not_a_run_is_refused(tmp_path):
    with pytest.raises(RunError) as refused:
        write_report([tmp_path], tmp_path / "out")
    assert str(refused.value) == f"{tmp_path}: not a gaze-train run directory (no config.json)"


def test_a_damaged_result_file_is_refused_naming_it(tmp_path):
    run = _run(tmp_path, "run", "none", 0.0)
    (run / "eval" / "eval-x-standard.json").write_text('{"key": "x"')
    with pytest.raises(RunError) as refused:
        write_report([run], tmp_path / "out")
    message = str(refused.value)
    assert message.startswith(
        f"{run / 'eval' / 'eval-x-standard.json'}: not a result file of `gaze-train eval`"
    )
    assert message.endswith("; remove it") and "\n" not in message


@pytest.mark.parametrize(
    "content",
    [b'{"gaze": "none", "lam', b"\xff\xfe not utf-8", b"[1, 2]", b'{"gaze": "none", "no_such_field": 1}'],
    ids=["torn", "not-utf8", "a-list", "unknown-field"],
)
def test_an_unreadable_config_is_one_line_and_leaves_no_output(tmp_path, content):
    run = _run(tmp_path, "run", "none", 0.0)
    (run / "config.json").write_bytes(content)
    with pytest.raises(RunError) as refused:
        write_report([run], tmp_path / "out")
    assert str(refused.value).startswith(f"{run / 'config.json'}: cannot read the run's config (")
    assert "\n" not in str(refused.value) and not (tmp_path / "out").exists()


def test_a_config_missing_fields_reads_with_their_defaults(tmp_path):
    run = _run(tmp_path, "run", "none", 0.0)
    (run / "config.json").write_text(json.dumps({"gaze": "none"}))  # no "foveate", no "lambda"
    assert "| run | no gaze |" in write_report([run], tmp_path / "out").read_text()


def test_a_refused_pairing_leaves_no_output_and_a_link_is_not_a_second_run(tmp_path):
    a, b = _run(tmp_path, "a", "none", 0.0), _run(tmp_path, "b", "none", 0.1)
    _result(a, "k-standard", "s", [(SPATIAL, 0, True, 5)], CHECKED)
    _result(b, "k-standard", "s", [(SPATIAL, 1, True, 5)], CHECKED)
    with pytest.raises(RunError, match="cannot pair a with b: their episode lists differ"):
        write_report([a, b], tmp_path / "out")
    assert not (tmp_path / "out").exists()
    (tmp_path / "a-again").symlink_to(a)
    with pytest.raises(RunError, match="is given twice"):
        write_report([a, tmp_path / "a-again"], tmp_path / "out")


def test_runs_with_the_same_split_finding_share_one_line(tmp_path):
    runs = []
    for name in ("a-s0", "b-s0", "a-s1"):
        run = _run(tmp_path, name, "none", 0.0)
        _result(run, "pick-red-standard", "pick:red", [("pick:red", 0, True, 9)], CHECKED)
        runs.append(run)
    text = write_report(runs, tmp_path / "out").read_text()
    line = "a-s0, b-s0, a-s1: no evaluation scene is a training scene (/data/d/meta/sim.json)."
    assert line in text and text.count("no evaluation scene is a training scene") == 1


def test_runs_trained_on_different_datasets_are_said_to_be(tmp_path):
    """Runs with no common evaluation are not paired, but the Runs table still sets them side by side:
    a line under it names each dataset and its runs (one dataset: no line)."""
    runs = [_run(tmp_path, name, "none", 0.0) for name in ("a", "b", "c")]
    config = json.loads((runs[2] / "config.json").read_text()) | {"dataset": "/data/other"}
    (runs[2] / "config.json").write_text(json.dumps(config))
    text = write_report(runs, tmp_path / "out").read_text()
    assert "**These runs trained on 2 datasets** (a, b on /data/d; c on /data/other)" in text, text
    assert "trained on 2 datasets" not in write_report(runs[:2], tmp_path / "same").read_text()
