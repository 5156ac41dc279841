"""gaze-train under a hostile first user (issue 22): outputs that are not runs, numbers out of range, two
writers, torn metrics, full disks, moved working directories, evaluations of another checkpoint, damaged
exports, overlap files named after their sidecar.

One small run (two steps, a fixations sidecar, started with relative paths) is shared by the module;
tests that change a run work on a copy of it."""

from __future__ import annotations

import json
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from safetensors.torch import save_file

from gaze_train.checkpoint import resolve_checkpoint
from gaze_train.errors import ConfigError, RunError
from gaze_train.evaluation.markdown import write_result
from gaze_train.evaluation.results import EpisodeResult, EvalResult
from gaze_train.evaluation.settings import EvalSettings
from gaze_train.report import write_report
from gaze_train.resume import trim_metrics
from tests.support.train import TINY_GRID, TINY_RUN, FixationsRun, one_line, tiny_fit, train_cli

TINY = TINY_RUN | {"eval_every": 2}


class Trained(FixationsRun):
    def copy_run(self, dst: Path) -> Path:
        shutil.copytree(self.run, dst)
        return dst


@pytest.fixture(scope="module")
def trained(tiny_dataset_master, tmp_path_factory) -> Trained:
    t = Trained(tmp_path_factory.mktemp("issue22"), eval_every=2)
    t.prepare(tiny_dataset_master)
    t.fit(relative=True)  # relative paths, as a user types them
    return t


# --- item 6: every number checked before anything is written --------------------------------------------


@pytest.mark.parametrize(
    ("changes", "says"),
    [
        ({"lambda_": float("nan")}, "--lambda nan: must be a finite number >= 0"),
        ({"lambda_": float("inf")}, "--lambda inf: must be a finite number >= 0"),
        ({"lr": float("nan")}, "--lr nan"),
        ({"lr": -1.0}, "--lr -1.0: must be a finite number > 0"),
        ({"lr": 0.0}, "--lr 0.0: must be a finite number > 0"),
        ({"grad_clip": float("nan")}, "grad_clip (config field) nan"),
        ({"weight_decay": -0.1}, "weight_decay (config field) -0.1"),
        ({"foveate_sigma": 0.0}, "foveate_sigma (config field) 0.0: must be a finite number > 0"),
        ({"lambda_warmup": -1}, "--lambda-warmup -1: must be an integer >= 0"),
        ({"log_every": 0}, "log_every (config field) 0: must be an integer >= 1"),
        ({"save_every": 0}, "save_every (config field) 0"),
        ({"eval_every": 0}, "eval_every (config field) 0"),
        ({"overlap_k": 0}, "overlap_k (config field) 0"),
        ({"num_workers": -1}, "--workers -1: must be an integer >= 0"),
        ({"seed": -1}, "--seed -1: must be an integer >= 0"),
        ({"steps": 2.5}, "--steps 2.5: must be an integer >= 1"),
        ({"policy": {"dropout": float("nan")}}, "policy.dropout (config field) nan"),
        (
            {"policy": {"dropout": 1.0}},
            "policy.dropout (config field) 1.0: must be a finite number >= 0 and < 1",
        ),
        ({"policy": {"depth": 0}}, "policy.depth (config field) 0"),
        ({"policy": {"patch_px": 0}}, "policy.patch_px (config field) 0"),
        ({"policy": {"grid": 0}}, "--grid 0: must be an integer >= 1"),
    ],
)
def test_out_of_range_numbers_are_refused_by_the_config(tmp_path, changes, says):
    policy = changes.pop("policy", None)
    cfg = tiny_fit(tmp_path / "data", tmp_path / "run", policy=policy, **changes)
    with pytest.raises(ConfigError) as refused:
        cfg.check()
    assert says in str(refused.value)


def test_a_refused_flag_leaves_no_run_behind(trained, tmp_path):
    out = tmp_path / "run"
    args = [
        "fit",
        trained.dataset,
        "--config",
        trained.config,
        "--steps",
        2,
        "--output",
        out,
        "--no-progress",
    ]
    line = one_line(train_cli(*args, "--lambda", "nan", expect=2))
    assert "--lambda nan: must be a finite number >= 0" in line
    assert "lower --lr" not in one_line(train_cli(*args, "--lambda", "inf", expect=2))
    line = one_line(train_cli(*args, "--grid", 0, expect=2))
    assert "--grid 0" in line and "--patch-grid 0" not in line
    assert not out.exists()  # a corrected rerun is not refused as "a run exists here"
    overlap = ["overlap", trained.run, "--dataset", trained.dataset, "--gaze", trained.sidecar, "--k"]
    assert "--k 0: must be an integer >= 1" in one_line(train_cli(*overlap, 0, expect=2))
    # the upper bound is the policy's tokens per camera, known once the run is read
    too_many = one_line(train_cli(*overlap, TINY_GRID**2 + 1, expect=2))
    assert f"--k {TINY_GRID**2 + 1}: must be in 1..{TINY_GRID**2}" in too_many


# --- item 1: --overwrite replaces a run, nothing else ------------------------------------------------------


def test_overwrite_never_deletes_what_is_not_a_run(trained, tmp_path):
    args = ["--config", trained.config, "--steps", 2, "--no-progress", "--overwrite"]
    unrelated = tmp_path / "photos"
    unrelated.mkdir()
    (unrelated / "holiday.jpg").write_bytes(b"jpeg")
    line = one_line(train_cli("fit", trained.dataset, "--output", unrelated, *args, expect=2))
    assert "holds files that are not a gaze-train run (holiday.jpg)" in line
    assert (unrelated / "holiday.jpg").read_bytes() == b"jpeg"
    # a run holding the user's own files (session 9's probe: "is not a gaze-train run", of a run)
    kept = tmp_path / "kept"
    shutil.copytree(trained.run, kept)
    (kept / "videos").mkdir()
    line = one_line(train_cli("fit", trained.dataset, "--output", kept, *args, expect=2))
    assert f"--output {kept} is a run that also holds files a run does not write (videos)" in line
    assert (kept / "videos").is_dir() and (kept / "config.json").is_file()
    # the training dataset itself, a copy of a dataset, a file
    info = trained.dataset / "meta" / "info.json"
    line = one_line(train_cli("fit", trained.dataset, "--output", trained.dataset, *args, expect=2))
    assert "would write over the training dataset" in line and info.is_file()
    inside = trained.dataset / "meta" / "run"
    assert "would write over" in one_line(
        train_cli("fit", trained.dataset, "--output", inside, *args, expect=2)
    )
    copy = shutil.copytree(trained.dataset, tmp_path / "copy")
    line = one_line(train_cli("fit", trained.dataset, "--output", copy, *args, expect=2))
    assert "not a gaze-train run" in line and (copy / "meta" / "info.json").is_file()
    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine")
    line = one_line(train_cli("fit", trained.dataset, "--output", a_file, *args, expect=2))
    assert "is a file" in line and a_file.read_text() == "mine"
    # a link to a run: one line, the run behind it untouched
    run = trained.copy_run(tmp_path / "run")
    link = tmp_path / "link"
    link.symlink_to(run)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    line = one_line(train_cli("fit", trained.dataset, "--output", link, *args, expect=2))
    assert "is a symbolic link" in line and f"pass --output {run}" in line
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_overwrite_replaces_a_run(trained, tmp_path):
    run = trained.copy_run(tmp_path / "run")
    (run / "metrics.jsonl").write_text('{"step": 999, "split": "train"}\n')
    train_cli(
        "fit",
        trained.dataset,
        "--config",
        trained.config,
        "--steps",
        2,
        "--output",
        run,
        "--overwrite",
        "--no-progress",
    )
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert 999 not in steps and resolve_checkpoint(run).name == "step-000002"


# --- item 7: one writer per run ----------------------------------------------------------------------------


def test_a_second_writer_of_a_run_is_refused(trained, tmp_path):
    from gaze_common.output import exclusive_dir

    run = trained.copy_run(tmp_path / "run")
    metrics = (run / "metrics.jsonl").read_text()
    common = ["--output", run, "--no-progress"]
    with exclusive_dir(run, RunError("held by the test")):  # as a running fit holds it
        resume = ["--resume", "--steps", 4, "--gaze", trained.sidecar]
        resumed = train_cli("fit", trained.dataset, *common, *resume, expect=2)
        assert "another gaze-train fit is writing this run" in one_line(resumed)
        replaced = train_cli(
            "fit", trained.dataset, "--config", trained.config, *common, "--overwrite", expect=2
        )
        assert "another gaze-train fit is writing this run" in one_line(replaced)
    assert (run / "metrics.jsonl").read_text() == metrics  # neither touched the running fit's files
    assert resolve_checkpoint(run).name == "step-000002"


# --- item 12: a torn last metrics line -----------------------------------------------------------------


def test_a_torn_metrics_line_is_dropped_on_resume_and_by_report(trained, tmp_path):
    run = trained.copy_run(tmp_path / "run")
    metrics = run / "metrics.jsonl"
    whole = metrics.read_text()
    metrics.write_text(whole + '{"step": 3, "split": "train", "action_lo')  # the disk filled mid-line
    text = (write_report([run], tmp_path / "report")).read_text()
    assert "| run | fixations, lambda 0.1 | 2 | " in text  # the last whole row is step 2's
    trim_metrics(metrics, 2)
    assert metrics.read_text() == whole  # new rows start on a line of their own
    metrics.write_text('{"step": 1}\nnot json\n' + whole)
    with pytest.raises(Exception, match="line 2 is not JSON"):  # damage inside the file is not guessed at
        trim_metrics(metrics, 2)


# --- item 13: output problems are one line ----------------------------------------------------------------


def test_a_file_in_the_output_path_is_one_line(trained, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    args = ["--config", trained.config, "--steps", 2, "--no-progress"]
    line = one_line(train_cli("fit", trained.dataset, "--output", blocker / "run", *args, expect=2))
    assert "blocker" in line and "a file stands where a directory is expected" in line
    line = one_line(train_cli("report", trained.run, "--out", blocker / "report", expect=2))
    assert "a file stands where a directory is expected" in line
    scripted = ["eval", "--policy", "scripted", "--suite", "robosuite:lift", "--no-progress"]
    line = one_line(train_cli(*scripted, "--output", blocker / "eval", expect=2))
    assert "a file stands where a directory is expected" in line


def _no_large_files() -> None:  # in the child: files above 40 kB fail as a full disk would
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))


def _fit_in_a_process(trained) -> list[str]:
    """`gaze-train fit` of the trained fixture's dataset and config, as a command for a child process."""
    return [
        sys.executable,
        "-m",
        "gaze_train.cli",
        "fit",
        str(trained.dataset),
        "--config",
        str(trained.config),
    ]


@pytest.mark.slow
def test_a_full_disk_while_saving_a_checkpoint_is_one_line(trained, tmp_path):
    out = tmp_path / "run"
    cmd = _fit_in_a_process(trained)
    cmd += ["--steps", "2", "--output", str(out), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=_no_large_files, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and "Traceback" not in done.stderr, done.stderr
    assert "model.safetensors" in lines[-1] and "rerun with --resume" in lines[-1]
    assert not list((out / "checkpoints").glob(".step-*"))  # no half-written checkpoint left


# --- item 15: a run resumed from another working directory -------------------------------------------------


def test_run_paths_are_absolute_and_an_old_relative_one_is_explained(trained, tmp_path):
    saved = json.loads((trained.run / "config.json").read_text())
    assert saved["dataset"] == str(trained.dataset) and saved["gaze"] == str(trained.sidecar)
    run = trained.copy_run(tmp_path / "run")
    old = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(old | {"gaze": "tiny/gaze/fixations"}))  # as runs saved it
    line = one_line(train_cli("fit", trained.dataset, "--output", run, "--resume", "--steps", 4, expect=2))
    assert "relative to the directory the run was started in" in line and "pass --gaze" in line


# --- item 5 (called here): a sidecar with no valid frame ---------------------------------------------------


def test_fit_and_overlap_refuse_a_sidecar_without_valid_gaze(trained, tmp_path):
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    sidecar = dataset / "gaze" / "fixations"
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")
    group["valid"][:] = np.zeros(group["valid"].shape, bool)
    args = ["--config", trained.config, "--steps", 2, "--output", tmp_path / "run", "--no-progress"]
    line = one_line(train_cli("fit", dataset, "--gaze", sidecar, *args, expect=2))
    assert "no valid gaze frame" in line and not (tmp_path / "run").exists()
    line = one_line(train_cli("overlap", trained.run, "--dataset", dataset, "--gaze", sidecar, expect=2))
    assert "no valid gaze frame" in line


# --- item 16: overlap files named after their sidecar ------------------------------------------------------


def test_overlap_files_are_named_after_the_sidecar_and_report_says_which(trained, tmp_path):
    run = trained.copy_run(tmp_path / "run")
    other = shutil.copytree(trained.sidecar, trained.dataset / "gaze" / "fixations-again")
    try:
        ov = ["overlap", run, "--dataset", trained.dataset, "--episodes", "all", "--k", 3]
        train_cli(*ov, "--gaze", trained.sidecar)
        train_cli(*ov, "--gaze", other)  # measured last, but not the run's own gaze
    finally:
        shutil.rmtree(other)
    assert {p.name for p in run.glob("overlap-*.json")} == {
        "overlap-fixations-k3.json",
        "overlap-fixations-again-k3.json",
    }
    text = write_report([run], tmp_path / "report").read_text()
    assert " vs fixations (k=3, " in text


# --- item 8: an evaluation names the checkpoint it measured ------------------------------------------------


def test_eval_journal_of_another_checkpoint_is_refused_and_results_name_it(trained, tmp_path):
    from gaze_train.checkpoint import checkpoint_identity
    from gaze_train.evaluation.journal import header, read_journal

    run = trained.copy_run(tmp_path / "run")
    s = EvalSettings(suite="robosuite:lift", checkpoint=str(run), tasks=["lift"])
    before = checkpoint_identity(resolve_checkpoint(run))
    assert before["name"] == "step-000002" and before["step"] == 2 and len(before["sha256"]) == 64
    journal = tmp_path / "eval-lift.partial.jsonl"
    episode = {"task": "lift", "seed": 100000, "success": True, "steps": 5, "instruction": "lift"}
    journal.write_text(json.dumps(header(s, before)) + "\n" + json.dumps(episode) + "\n")
    assert read_journal(journal, s, before) == [EpisodeResult.from_json(episode)]
    train_cli("fit", trained.dataset, "--output", run, "--resume", "--steps", 4, "--no-progress")
    after = checkpoint_identity(resolve_checkpoint(run))
    with pytest.raises(ConfigError, match="episodes of checkpoint step-000002 .* is now step-000004"):
        read_journal(journal, s, after)
    journal.write_text("")  # killed before the header: nothing to keep, not "other settings"
    assert read_journal(journal, s, after) == []
    result = {
        "key": "lift-standard",
        "suite": "robosuite:lift",
        "protocol": "standard",
        "checkpoint_used": after,
    }
    result |= {"tasks": {}, "overall": {"episodes": 0, "successes": 0, "rate": 0.0, "ci95": [0.0, 1.0]}}
    json_path, md_path = write_result(EvalResult.from_json(result), tmp_path / "eval", "run")
    assert json.loads(json_path.read_text())["checkpoint_used"]["sha256"] == after["sha256"]
    assert f"Checkpoint step-000004 (sha256 {after['sha256'][:12]})" in md_path.read_text()


# --- item 9: export verifies the weights before copying ----------------------------------------------------


def test_export_refuses_a_truncated_checkpoint(tmp_path):
    from gaze_train.export import export_base

    src = tmp_path / "pretrained_model"
    src.mkdir()
    (src / "config.json").write_text(json.dumps({"type": "gaze_smolvla", "gaze_lambda": 0.1}))
    save_file({"w": torch.arange(4096, dtype=torch.float32)}, src / "model.safetensors")
    good = (src / "model.safetensors").read_bytes()
    (src / "model.safetensors").write_bytes(good[: len(good) // 2])  # a copy cut short
    with pytest.raises(ConfigError, match="not a complete safetensors file"):
        export_base(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    (src / "model.safetensors").write_bytes(good)
    assert json.loads((export_base(src, tmp_path / "out") / "config.json").read_text())["type"] == "smolvla"
    unrelated = tmp_path / "photos"
    unrelated.mkdir()
    (unrelated / "holiday.jpg").write_bytes(b"jpeg")
    with pytest.raises(ConfigError, match="--overwrite replaces only an export"):
        export_base(src, unrelated, overwrite=True)
    assert (unrelated / "holiday.jpg").is_file()
    export_base(src, tmp_path / "out", overwrite=True)  # an earlier export is replaced


# --- issue 35 ------------------------------------------------------------------------------------------
# A run on the shared real dataset: its features are `state` / `actions` and its camera `image`.
LINGZU_MAP = '{"state": "observation.state", "actions": "action"}'
LINGZU_TINY = TINY | {"batch_size": 2, "eval_batches": 1, "cache_frames": False}


def _lingzu_fit(lingzu: Path, sidecar: Path, out: Path, *extra) -> list:
    config = out.parent / "lingzu-tiny.json"
    config.write_text(json.dumps(LINGZU_TINY))
    common = ["--gaze", sidecar, "--config", config, "--steps", 1, "--output", out, "--no-progress"]
    return ["fit", lingzu, *common, *extra]


# --- item 12: the quick start trains on its own dataset ----------------------------------------------------


def test_a_dataset_naming_state_and_action_otherwise_trains_with_the_map_the_refusal_names(lingzu, tmp_path):
    from tests.support.prep import cli as prep_cli

    prep_cli("annotate", lingzu, "--source", "center", "--patch-grid", TINY_GRID)
    sidecar = lingzu / "gaze" / "center"
    out = tmp_path / "run"
    line = one_line(train_cli(*_lingzu_fit(lingzu, sidecar, out), expect=2))
    assert line == (
        f"error: {lingzu}: the dataset has no 'observation.state' or 'action' feature (it calls them "
        f"'state' and 'actions'): pass --rename-map '{LINGZU_MAP}'"
    )
    assert not out.exists()
    train_cli(*_lingzu_fit(lingzu, sidecar, out, "--rename-map", line.split("--rename-map ")[1].strip("'")))
    saved = json.loads((out / "config.json").read_text())
    assert saved["rename_map"] == json.loads(LINGZU_MAP) and saved["policy"]["state_dim"] == 34
    assert resolve_checkpoint(out).name == "step-000001"
    # overlap reads the dataset by the names the run trained with
    measured = train_cli("overlap", out, "--dataset", lingzu, "--gaze", sidecar, "--k", 3)
    assert "chance level" in measured.stdout
    # a map that names nothing, renames a camera, or is not JSON: one line, nothing written
    bad = {
        '{"joints": "observation.state", "actions": "action"}': "--rename-map 'joints': ",
        '{"image": "observation.images.top"}': "only observation.state and action can be renamed",
        "{state: observation.state}": "--rename-map '{state: observation.state}': not JSON",
        '["state"]': "expected a JSON object of dataset feature",
    }
    for given, says in bad.items():
        other = tmp_path / "other"
        line = one_line(train_cli(*_lingzu_fit(lingzu, sidecar, other, "--rename-map", given), expect=2))
        assert says in line and not other.exists(), line


# --- items 1, 2: a run knows the gaze it trained on; checksums are checked where the sidecar is used -------


def _roll_rows(sidecar: Path) -> None:
    """Every row moved on by one frame: still distributions, no longer the gaze of their frames."""
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")
    group["patches"][:] = np.roll(group["patches"][:], 1, axis=0)


def test_a_run_records_its_gaze_and_refuses_to_resume_or_measure_against_other_gaze(trained, tmp_path):
    from gaze_common.sidecar import GazeSidecar
    from tests.support.prep import cli as prep_cli

    saved = json.loads((trained.run / "config.json").read_text())
    assert saved["gaze_identity"] == GazeSidecar(trained.sidecar).identity()
    assert saved["gaze_identity"].startswith("sha256:")
    # the run's sidecar re-annotated in place with another source, as `annotate --overwrite` under a fit
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    sidecar = dataset / "gaze" / "fixations"
    run = trained.copy_run(tmp_path / "run")
    (run / "config.json").write_text(json.dumps(saved | {"gaze": str(sidecar), "dataset": str(dataset)}))
    prep_cli(
        "annotate", dataset, "--source", "center", "--patch-grid", TINY_GRID, "--output", sidecar,
        "--overwrite", "--no-progress",
    )  # fmt: skip
    line = one_line(train_cli("fit", dataset, "--output", run, "--resume", "--steps", 4, expect=2))
    assert f"{sidecar}: not the gaze the run trained on (gaze identity {saved['gaze_identity'][7:19]}" in line
    assert resolve_checkpoint(run).name == "step-000002"  # nothing trained
    line = one_line(train_cli("overlap", run, "--dataset", dataset, "--gaze", sidecar, expect=2))
    assert "not the gaze the run trained on" in line
    # the same gaze moved elsewhere is the same gaze: resume follows it
    moved = shutil.copytree(trained.sidecar, tmp_path / "moved")
    train_cli("fit", dataset, "--output", run, "--resume", "--steps", 4, "--gaze", moved, "--no-progress")
    assert resolve_checkpoint(run).name == "step-000004"


def test_an_edited_sidecar_is_refused_where_it_is_used(trained, tmp_path):
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    sidecar = dataset / "gaze" / "fixations"
    _roll_rows(sidecar)
    out = tmp_path / "run"
    args = ["--gaze", sidecar, "--config", trained.config, "--steps", 2, "--output", out, "--no-progress"]
    line = one_line(train_cli("fit", dataset, *args, expect=2))
    assert f"{sidecar}: patches differ from the checksums in manifest.json" in line and not out.exists()
    ov = ["overlap", trained.run, "--dataset", dataset, "--k", 3]
    assert "differ from the checksums" in one_line(train_cli(*ov, "--gaze", sidecar, expect=2))
    line = one_line(train_cli(*ov, "--gaze", trained.sidecar, "--independent", sidecar, expect=2))
    assert "differ from the checksums" in line


def test_checksums_are_verified_once_per_process_until_the_files_change(trained, tmp_path):
    from gaze_common import sidecar as module

    copy = shutil.copytree(trained.sidecar, tmp_path / "fixations")
    reads = []
    original = module.GazeSidecar.read

    def counting(self, name, selection):
        reads.append(name)
        return original(self, name, selection)

    module.GazeSidecar.read = counting
    try:
        first = module.GazeSidecar(copy).identity()
        n = len(reads)
        assert n > 0 and module.GazeSidecar(copy).identity() == first and len(reads) == n  # cached
        _roll_rows(copy)  # new bytes, new mtime: verified again, and refused
        with pytest.raises(module.SidecarError, match="patches differ from the checksums"):
            module.GazeSidecar(copy).identity()
    finally:
        module.GazeSidecar.read = original


# --- items 3, 5: export replaces only an export, and refuses weights that are not finite -------------------


def _plugin_checkpoint(root: Path) -> Path:
    src = root / "out" / "checkpoints" / "000002" / "pretrained_model"
    src.mkdir(parents=True)
    (src / "config.json").write_text(json.dumps({"type": "gaze_smolvla", "gaze_lambda": 0.1}))
    (src / "train_config.json").write_text(json.dumps({"policy": {"type": "gaze_smolvla"}}))
    save_file({"w": torch.arange(4096, dtype=torch.float32)}, src / "model.safetensors")
    return src


def test_export_overwrite_never_replaces_a_checkpoint_or_its_own_source(trained, tmp_path):
    from gaze_train.export import MARKER, export_base

    src = _plugin_checkpoint(tmp_path)
    other = _plugin_checkpoint(tmp_path / "another")
    before = sorted(p.name for p in src.iterdir())
    for target, says in [
        (src, "is the checkpoint being exported"),
        (src.parent, "is the checkpoint being exported"),  # holds it
        (tmp_path / "out", "is the checkpoint being exported"),  # lerobot-train's output dir
        (src / "inside", "is the checkpoint being exported"),
        (other, "not an earlier export"),  # another run's checkpoint
        (trained.run, "not an earlier export"),  # a gaze-train run
    ]:
        line = one_line(train_cli("export", src, "--out", target, "--overwrite", expect=2))
        assert says in line, line
    assert sorted(p.name for p in src.iterdir()) == before and (other / "train_config.json").is_file()
    out = export_base(src, tmp_path / "export")
    marker = json.loads((out / MARKER).read_text())
    assert marker["source"] == str(src.resolve()) and (out / "config.json").is_file()
    export_base(src, out, overwrite=True)  # its own earlier export is replaced
    (out / MARKER).unlink()  # an export without its marker is not known as one
    assert "not an earlier export" in one_line(
        train_cli("export", src, "--out", out, "--overwrite", expect=2)
    )


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_export_refuses_weights_that_are_not_finite(tmp_path, bad):
    src = _plugin_checkpoint(tmp_path)
    weights = torch.arange(4096, dtype=torch.float32)
    weights[100] = bad
    save_file({"w": weights}, src / "model.safetensors")
    line = one_line(train_cli("export", src, "--out", tmp_path / "export", expect=2))
    assert "model.safetensors: weight w holds NaN or infinite values" in line
    assert not (tmp_path / "export").exists()


# --- item 6: every field checked before anything is written; a config file that is not one -----------------


def test_a_config_that_is_not_one_is_one_line_and_leaves_nothing(trained, tmp_path):
    out = tmp_path / "run"
    loop = tmp_path / "loop.json"
    loop.symlink_to(loop)
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"steps": 2, "note": "\xe9"}')
    files = {
        tmp_path: "a directory, not a config file",
        loop: "cannot read the config file",
        latin: "not UTF-8",
    }
    for text, says in [
        ("[1, 2]", "expected a JSON object of fields, got list"),
        ('{"steps": ' + "9" * 300 + "}", "(300 characters): must be an integer >= 1 below 2**63"),
        ("null", "expected a JSON object of fields, got NoneType"),
        ('"steps"', "expected a JSON object of fields, got str"),
        (
            '{"seed": ' + "9" * 500 + "}",
            "--seed 999999999999... (500 characters): must be an integer >= 0 and < 4294967296",
        ),
        ('{"steps": ' + "9" * 5000 + "}", "invalid JSON"),
        ('{"val_episodes_list": [99]}', "val_episodes_list (config field): no episode 99"),
        ('{"train_episodes_list": "abc"}', 'train_episodes_list (config field) "abc": must be a list'),
        ('{"policy": {"vision": "resnet18", "vision_weights": "nowhere.pt"}}', "nowhere.pt: no such file"),
    ]:
        path = tmp_path / f"config-{len(files)}.json"
        path.write_text(text)
        files[path] = says
    for path, says in files.items():
        line = one_line(train_cli("fit", trained.dataset, "--config", path, "--output", out, expect=2))
        assert says in line and not out.exists(), (path.name, line)
    args = ["fit", trained.dataset, "--config", trained.config, "--output", out, "--no-progress"]
    line = one_line(train_cli(*args, "--seed", 10**20, expect=2))
    assert "--seed 100000000000000000000: must be an integer >= 0 and < 4294967296" in line
    assert not out.exists()


# --- items 7, 8: a full disk under the optimiser state, a long name, a truncated video: one line each -----


@pytest.mark.slow
def test_a_full_disk_while_saving_the_optimiser_state_is_one_line(trained, tmp_path):
    from gaze_train.checkpoint import STATE, WEIGHTS

    ckpt = resolve_checkpoint(trained.run)
    weights, state = (ckpt / WEIGHTS).stat().st_size, (ckpt / STATE).stat().st_size
    assert state > weights + 2000
    limit = (weights + state) // 2  # the weights fit, the optimiser state does not

    def no_room() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "run"
    cmd = _fit_in_a_process(trained)
    cmd += ["--gaze", str(trained.sidecar), "--steps", "2", "--output", str(out), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, preexec_fn=no_room, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert lines[-1].startswith("error: ") and "Traceback" not in done.stderr, done.stderr
    assert f"cannot write {STATE}" in lines[-1] and "rerun with --resume" in lines[-1]
    assert not list((out / "checkpoints").glob(".step-*"))


def test_an_output_name_too_long_is_one_line(trained, tmp_path):
    out = tmp_path / ("x" * 300)
    args = ["--config", trained.config, "--steps", 2, "--output", out, "--no-progress"]
    line = one_line(train_cli("fit", trained.dataset, *args, expect=2))
    assert "File name too long" in line and "pass a shorter --output" in line


def test_a_truncated_video_stops_fit_in_one_line_naming_the_episode_and_file(trained, tmp_path):
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    video = next((dataset / "videos").rglob("*.mp4"))
    whole = video.read_bytes()
    video.write_bytes(whole[: len(whole) // 2])
    config = tmp_path / "streamed.json"
    config.write_text(json.dumps(TINY | {"cache_frames": False}))
    for workers in (0, 1):
        out = tmp_path / f"run-{workers}"
        args = ["--config", config, "--steps", 8, "--output", out, "--no-progress", "--workers", workers]
        line = one_line(train_cli("fit", dataset, *args, expect=2))
        assert line.startswith("error: episode ") and str(video.relative_to(dataset)) in line, line
        if (out / "checkpoints").exists():
            assert "then continue with --resume" in line
        else:  # stopped before its first checkpoint: nothing to resume, nothing left in the way
            assert "then run the same command again" in line and "--resume" not in line
            assert not out.exists()


# --- item 10: an evaluation resumed with the run named another way is the same evaluation -------------------


def test_an_eval_journal_resumes_with_the_run_given_by_another_path(tmp_path, monkeypatch):
    from gaze_train.evaluation.journal import header, read_journal

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "a").mkdir(parents=True)
    relative = EvalSettings(suite="robosuite:lift", checkpoint="runs/a", tasks=["lift"])
    absolute = EvalSettings(suite="robosuite:lift", checkpoint=str(tmp_path / "runs" / "a"), tasks=["lift"])
    journal = tmp_path / "eval-lift.partial.jsonl"
    episode = {"task": "lift", "seed": 100000, "success": True, "steps": 5, "instruction": "lift"}
    journal.write_text(json.dumps(header(relative, None)) + "\n" + json.dumps(episode) + "\n")
    assert read_journal(journal, absolute, None) == [EpisodeResult.from_json(episode)]
    other = EvalSettings(suite="robosuite:lift", checkpoint="runs/a", tasks=["lift"], max_steps=40)
    with pytest.raises(ConfigError, match=r"other settings \(max_steps None, now 40\)"):
        read_journal(journal, other, None)
