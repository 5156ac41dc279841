"""`gaze-train fit` and `gaze-train overlap` as a user types them, one behaviour per test, on one 4-step
run made from a `--config` file (built once for the module; a test that changes a run works on a copy)."""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from gaze_train.checkpoint import resolve_checkpoint
from gaze_train.overlap import measure_overlap
from tests.support.prep import annotate_fixations, cli
from tests.support.train import TINY_GRID, train_cli

CONFIG = {
    "batch_size": 8,
    "lr": 3e-3,
    "cache_frames": True,
    "log_every": 2,
    "policy": {"grid": TINY_GRID, "patch_px": 4, "dim": 32, "depth": 1, "heads": 2},
}


@dataclass(frozen=True)
class CliRun:
    dataset: Path  # a private copy of the tiny dataset, with a fixations sidecar
    sidecar: Path
    config: Path  # the --config file (CONFIG)
    run: Path

    def fit_args(self, output: Path | None = None, config: Path | None = None) -> list[object]:
        out, cfg = output or self.run, config or self.config
        return [
            "fit",
            self.dataset,
            "--gaze",
            self.sidecar,
            "--config",
            cfg,
            "--output",
            out,
            "--no-progress",
        ]


@pytest.fixture(scope="module")
def made(tiny_dataset_master, tmp_path_factory) -> CliRun:
    root = tmp_path_factory.mktemp("fit-cli")
    dataset = root / "tiny"
    shutil.copytree(tiny_dataset_master, dataset)
    sidecar = annotate_fixations(dataset, root, "--patch-grid", str(TINY_GRID))
    config = root / "fit.json"
    config.write_text(json.dumps(CONFIG))
    made = CliRun(dataset, sidecar, config, root / "run")
    train_cli(*made.fit_args(), "--steps", 4)
    return made


def saved_config(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())


def test_the_config_files_fields_are_the_runs_and_the_rest_are_defaults(made):
    saved = saved_config(made.run)
    assert (saved["batch_size"], saved["lr"], saved["policy"]["depth"]) == (8, 3e-3, 1)
    assert saved["cache_frames"] is True  # an unset --cache-frames flag keeps the file's value
    assert saved["lambda"] == 0.1  # not in the file: the default


def test_the_run_holds_out_episodes_it_does_not_train_on(made):
    saved = saved_config(made.run)
    assert saved["val_episodes_list"]
    assert set(saved["train_episodes_list"]).isdisjoint(saved["val_episodes_list"])


def test_fitting_into_an_existing_run_is_refused(made):
    assert "a run exists here" in train_cli(*made.fit_args(), "--steps", 4, expect=2).stderr


def test_resume_continues_to_the_new_step_count_and_names_the_changed_flag(made, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(made.run, run)  # a run directory moves: resume follows it
    resumed = train_cli(*made.fit_args(run), "--steps", 6, "--resume", "--no-cache-frames")
    assert resolve_checkpoint(run).name == "step-000006"
    assert "cache_frames true -> false" in resumed.stdout + resumed.stderr
    assert saved_config(run)["cache_frames"] is False  # the flag switched the file's value off


def test_overlap_prints_the_held_out_mean_that_measure_overlap_computes(made):
    out = train_cli("overlap", made.run, "--dataset", made.dataset, "--gaze", made.sidecar, "--k", 3)
    last = out.stdout.strip().splitlines()[-1]
    expected = measure_overlap(made.run, made.dataset, made.sidecar, k=3).mean
    assert float(last) == pytest.approx(expected, abs=1e-6)


def test_overlap_stores_an_independent_source_next_to_the_training_gaze(made):
    cli(
        "annotate", made.dataset, "--source", "center", "--patch-grid", TINY_GRID, "--window", "0",
        "--no-progress",
    )  # fmt: skip
    center = made.dataset / "gaze" / "center"
    args = ["overlap", made.run, "--dataset", made.dataset, "--gaze", made.sidecar, "--k", 3]
    assert "(independent)" in train_cli(*args, "--independent", center).stdout
    stored = json.loads((made.run / "overlap-fixations-k3.json").read_text())  # named after the sidecar
    assert stored["gaze"] == str(made.sidecar)
    expected = measure_overlap(made.run, made.dataset, center, k=3).mean
    assert stored["independent"]["center"]["mean"] == pytest.approx(expected)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({"batch_sise": 8}, "unknown field(s) batch_sise"),
        ({"policy": {"vision": "vit"}}, "policy.vision='vit': expected one of patch, resnet18"),
    ],
)
def test_a_config_file_with_a_wrong_field_or_choice_is_one_line(made, tmp_path, content, message):
    config = tmp_path / "fit.json"
    config.write_text(json.dumps(content))
    err = train_cli(*made.fit_args(tmp_path / "run", config), expect=2).stderr
    assert message in err and len(err.strip().splitlines()) == 1
