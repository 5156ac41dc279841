"""A run that cannot start, or stops before its first checkpoint, for something the user can change
(probe of issue 35, #23 #25 #26 #29): refused before anything is written where the value alone says
so, otherwise one line naming what to change, and nothing left that refuses the corrected command.

The module shares one two-step run on the tiny dataset's fixations sidecar (`FixationsRun`), the
source of --init-from; each test writes its own --output."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from gaze_train.config import FitConfig
from gaze_train.errors import ConfigError
from gaze_train.trainer import open_run, write_run
from tests.support.train import FixationsRun, one_line, tiny_fit, train_cli


@pytest.fixture(scope="module")
def trained(tiny_dataset_master, tmp_path_factory) -> FixationsRun:
    t = FixationsRun(tmp_path_factory.mktemp("failed-start"))
    t.prepare(tiny_dataset_master)
    t.fit()
    return t


def fit_args(t: FixationsRun, out: Path, *extra: object) -> list[object]:
    return ["fit", t.dataset, "--gaze", t.sidecar, "--config", t.config, "--steps", 2, "--output", out,
            "--no-progress", *extra]  # fmt: skip


def config_with(t: FixationsRun, path: Path, **fields: object) -> Path:
    saved = json.loads(t.config.read_text())
    policy = saved.pop("policy") | dict(fields.pop("policy", {}))
    path.write_text(json.dumps(saved | fields | {"policy": policy}))
    return path


def test_an_lr_torch_cannot_step_with_is_refused_by_its_range(trained, tmp_path):
    out = tmp_path / "run"
    line = one_line(train_cli(*fit_args(trained, out, "--lr", "1e300"), expect=2))
    assert line == "error: --lr 1e+300: must be a finite number > 0 and <= 1"
    assert not out.exists()
    train_cli(*fit_args(trained, out, "--lr", 1))  # the bound itself trains


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({"lr": 1e30}, "--lr 1e+30: must be a finite number > 0 and <= 1"),
        ({"foveate_sigma": 1e300}, "foveate_sigma (config field) 1e+300: must be a finite number > 0 and <= 10"),
        ({"policy": {"mlp_ratio": 1e300}}, "policy.mlp_ratio (config field) 1e+300: must be a finite number > 0 and <= 64"),
    ],
)  # fmt: skip
def test_float_settings_that_crash_torch_have_an_upper_bound(tmp_path, changes, says):
    policy = changes.pop("policy", None)
    with pytest.raises(ConfigError) as refused:
        tiny_fit(tmp_path / "data", tmp_path / "run", policy=policy, **changes).check()
    assert str(refused.value) == says


def test_a_kl_term_that_overflows_names_lambda_and_leaves_no_run(trained, tmp_path, reset_accelerate):
    out = tmp_path / "run"
    line = one_line(train_cli(*fit_args(trained, out, "--lambda", "1e300"), expect=2))
    assert "step 1: the loss is not finite" in line and "(last good checkpoint: none)" in line
    assert "the KL term overflows: lambda * kl = 1e+300 * " in line and "lower --lambda" in line
    assert "--lr" not in line
    assert "nothing of it was kept: the same command (with what is to change) starts it again" in line
    assert not out.exists()
    train_cli(*fit_args(trained, out))  # the corrected command is not refused as "a run exists here"


def test_weights_a_weight_decay_flips_name_weight_decay_and_leave_no_run(trained, tmp_path):
    out = tmp_path / "run"
    config = config_with(trained, tmp_path / "decay.json", weight_decay=1e300)
    args = ["fit", trained.dataset, "--gaze", "none", "--config", config, "--output", out, "--no-progress"]
    line = one_line(train_cli(*args, "--steps", 2, expect=2))
    assert "step 2: the loss is not finite" in line and "after 1 update(s) with a finite loss" in line
    assert "lower weight_decay (config field)" in line and "--lambda" not in line
    assert not out.exists()


@pytest.mark.parametrize("damage", ["truncated", "another size"])
def test_init_from_a_checkpoint_that_cannot_load_leaves_no_run(trained, tmp_path, damage):
    out, source, extra = tmp_path / "run", trained.run, []
    if damage == "truncated":
        source = shutil.copytree(trained.run, tmp_path / "source")
        weights = source / "checkpoints" / "step-000002" / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:1000])
        says = "checksum mismatch"
    else:
        extra = ["--config", config_with(trained, tmp_path / "wide.json", policy={"dim": 64})]
        says = "weights do not fit this run's policy"
    args = fit_args(trained, out, "--init-from", source)
    line = one_line(train_cli(*args, *extra, expect=2))
    assert says in line and "nothing of it was kept" in line
    assert not out.exists()
    if damage == "another size":
        train_cli(*args)  # the corrected command


def test_resume_of_a_run_without_a_checkpoint_says_overwrite_starts_it_again(trained, tmp_path):
    out = tmp_path / "run"
    cfg = tiny_fit(trained.dataset, out, gaze=str(trained.sidecar), steps=2, lr=0.1)
    write_run(open_run(cfg, resume=False), resume=False, overwrite=False)  # as a run killed at step 1
    assert (out / "config.json").is_file() and not (out / "checkpoints").exists()
    line = one_line(train_cli("fit", trained.dataset, "--output", out, "--resume", "--lr", 1e-3, expect=2))
    assert "fixed by the checkpoint" not in line
    assert f"lr is 0.1 in {out / 'config.json'} and 0.001 asked, but {out} has no checkpoint yet" in line
    assert "start the run again with --overwrite instead of --resume" in line
    # what it says: the run's other settings from its config.json, the new lr
    config = f"--config {out / 'config.json'} --gaze {trained.sidecar}"
    assert config in line
    train_cli("fit", trained.dataset, *config.split(), "--output", out, "--overwrite", "--lr", 1e-3,
              "--no-progress")  # fmt: skip
    saved = FitConfig.load(out / "config.json")
    assert (saved.lr, saved.gaze.path, (out / "checkpoints" / "last").is_file()) == (
        1e-3,
        trained.sidecar,
        True,
    )


def test_eval_refuses_a_file_for_its_video_folder_and_a_damaged_replay_dataset(tmp_path, monkeypatch):
    """Session 9's probe: both ran a scene first, then failed (a traceback, and a journal left behind)."""
    monkeypatch.chdir(tmp_path)
    Path("afile").write_text("x")
    scripted = ["eval", "--policy", "scripted", "--suite", "robosuite:lift", "--video-dir", "afile"]
    line = one_line(train_cli(*scripted, "--output", "out", expect=2))
    assert line == "error: --video-dir afile: is a file; pass a folder for the videos"
    (tmp_path / "d" / "meta").mkdir(parents=True)
    (tmp_path / "d" / "meta" / "info.json").write_text('{"codebase_')
    replay = ["eval", "--policy", "replay", "--dataset", "d", "--output", "out"]
    assert one_line(train_cli(*replay, expect=2)).startswith(
        f"error: {Path('d') / 'meta' / 'info.json'}: invalid JSON"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "d"]


def test_overlap_checks_figures_and_independent_sidecars_before_measuring(tmp_path):
    """Session 9's probe: a file for --figures was refused only after the overlap JSON was replaced, and
    the run's own training sidecar passed as --independent was reported as independent."""
    from gaze_train.overlap import check_overlap_paths

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"gaze": str(tmp_path / "trained")}))
    (tmp_path / "afile").write_text("x")

    def refusal(figures: Path | None = None, independent: tuple[Path, ...] = ()) -> str:
        with pytest.raises(ConfigError) as err:
            check_overlap_paths(run, tmp_path / "g", figures, list(independent))
        return str(err.value)

    assert (
        refusal(figures=tmp_path / "afile")
        == f"--figures {tmp_path / 'afile'}: is a file; pass a folder for the figures"
    )
    assert refusal(independent=[tmp_path / "g"]).endswith("is --gaze; pass a sidecar the run never saw")
    assert "is the sidecar the run trained on" in refusal(independent=[tmp_path / "trained"])
    check_overlap_paths(run, tmp_path / "g", None, [tmp_path / "other"])


def test_overlap_on_a_dataset_the_run_cannot_read_names_the_runs_dataset(trained, tmp_path):
    """Session 9's probe: overlap (and view --run) on another robot's dataset said "pass --rename-map",
    a flag neither command has."""
    other = tmp_path / "other"
    shutil.copytree(trained.dataset, other)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["features"]["qpos"] = info["features"].pop("observation.state")
    (other / "meta" / "info.json").write_text(json.dumps(info))
    args = ["overlap", trained.run, "--dataset", other, "--gaze", trained.sidecar, "--episodes", "all"]
    line = one_line(train_cli(*args, expect=2))
    assert line == (
        f"error: {other}: has no state and action features under the names run {trained.run} reads (it "
        f"trained on {trained.dataset}); measure on that dataset or one with its features"
    )


def test_a_smolvla_vlm_that_is_not_a_local_directory_is_one_line(tmp_path):
    """Session 9's probe: `--vlm nonexist` reached transformers' hub lookup (an OSError traceback offline)."""
    from gaze_train.backbones.smolvla import prepare_config
    from gaze_train.config import PolicyConfig

    with pytest.raises(
        ConfigError, match=r"^--vlm .*nope: not a local SmolVLM directory \(no config.json there\)$"
    ):
        prepare_config(PolicyConfig(backbone="smolvla", vlm=str(tmp_path / "nope")))
