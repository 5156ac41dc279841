"""gaze-train under faults: non-finite data, moved or resumed runs, corrupted checkpoints."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import zarr
from safetensors.torch import load_file

from gaze_common.errors import SidecarError
from gaze_common.sidecar import GazeSidecar
from gaze_prep.sidecar_validate import validate
from gaze_train.checkpoint import load_policy, resolve_checkpoint
from gaze_train.errors import RunError
from gaze_train.trainer import fit
from tests.support.prep import annotate_fixations
from tests.support.train import TINY_GRID, one_line, tiny_fit, train_cli


@pytest.fixture
def sidecar(tiny_dataset, tmp_path):
    return annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", str(TINY_GRID))


def weights(run):
    return load_file(resolve_checkpoint(run) / "model.safetensors")


def same_weights(a, b) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def metric_steps(run):
    return [
        (r["step"], r["split"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
    ]


# --- item 1: non-finite gaze and losses -----------------------------------------------------------------


def test_nan_gaze_rows_are_refused_by_reader_fit_and_validate(tiny_dataset, sidecar, tmp_path):
    # index 14 is frame 2 of episode 1 (episode 0 has 12 frames)
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")
    row = group["patches"][14]
    row[0, 3] = np.nan
    group["patches"][14] = row
    with pytest.raises(SidecarError, match="episode 1 frame 2 .*observation.images.front"):
        GazeSidecar(sidecar).rows([13, 14])
    assert GazeSidecar(sidecar).rows([13])[0].shape == (1, 2, TINY_GRID**2)  # good rows still read
    line = one_line(
        train_cli(
            "fit", tiny_dataset, "--gaze", sidecar, "--grid", TINY_GRID, "--output", tmp_path / "r", expect=2
        )
    )
    assert "episode 1 frame 2" in line and "not a distribution" in line and "non-finite" in line
    assert not (tmp_path / "r").exists()
    problems = validate(sidecar)
    assert any("episode 1 frame 2" in p and "1 such rows" in p for p in problems), problems
    # a row that is finite but not normalised is refused the same way
    group["patches"][14] = np.abs(np.nan_to_num(row)) * 3
    with pytest.raises(SidecarError, match="episode 1 frame 2.*sum 3"):
        GazeSidecar(sidecar).check_rows()


def test_non_finite_loss_stops_training_before_saving_nan_weights(tiny_dataset, tmp_path):
    path = tiny_dataset / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    actions = table["action"].to_pylist()
    actions[20] = [float("nan"), 0.0]  # one frame of episode 1
    column = pa.array(actions, type=table.schema.field("action").type)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", column), path)
    run = tmp_path / "run"
    with pytest.raises(RunError, match=r"loss is not finite .* training stopped before the update"):
        fit(tiny_fit(tiny_dataset, run, steps=40, save_every=1, val_episodes=0), progress=False)
    for ckpt in (run / "checkpoints").glob("step-*"):  # whatever was saved before the bad batch is finite
        assert all(torch.isfinite(v).all() for v in load_file(ckpt / "model.safetensors").values())


# --- items 2-4: relocatable runs, resume settings, exact extension -----------------------------------


def test_a_copied_run_resumes_in_place_and_leaves_the_original_alone(tiny_dataset, tmp_path):
    common = dict(steps=12, save_every=4, keep_checkpoints=1, val_episodes=0)
    whole = fit(tiny_fit(tiny_dataset, tmp_path / "whole", **common), progress=False)
    original = tmp_path / "original"
    fit(tiny_fit(tiny_dataset, original, **common), progress=False, stop_after=4)
    copy = tmp_path / "moved" / "copy"
    shutil.copytree(original, copy)
    before = {p.relative_to(original): p.read_bytes() for p in original.rglob("*") if p.is_file()}
    result = train_cli("fit", tiny_dataset, "--output", copy, "--resume", "--no-progress")
    assert "resume: " in result.stdout and "from step 4; no settings changed" in result.stdout
    after = {p.relative_to(original): p.read_bytes() for p in original.rglob("*") if p.is_file()}
    assert after == before  # not one byte of the original run changed, its checkpoint is still there
    assert resolve_checkpoint(copy).name == "step-000012"
    assert json.loads((copy / "config.json").read_text())["output"] == str(copy)
    assert same_weights(copy, whole)


def test_resume_keeps_the_runs_settings_and_says_what_changed(tiny_dataset, tmp_path):
    out = tmp_path / "run"
    config = tmp_path / "fit.json"
    settings = dict(batch_size=8, cache_frames=True, save_every=3, log_every=3, val_episodes=0)
    config.write_text(
        json.dumps(
            {**settings, "policy": {"grid": TINY_GRID, "patch_px": 4, "dim": 32, "depth": 1, "heads": 2}}
        )
    )
    args = ["fit", tiny_dataset, "--output", out, "--no-progress"]
    train_cli(*args, "--config", config, "--steps", 3)
    saved = (out / "config.json").read_text()
    # --resume without --steps: the run's own 3 steps (not the default 2000); nothing to do
    result = train_cli(*args, "--resume")
    assert "no settings changed" in result.stdout and (out / "config.json").read_text() == saved
    # a setting the checkpoint fixes is refused in one line, and config.json stays as it was
    line = one_line(train_cli(*args, "--resume", "--steps", 6, "--lr", 1.0, expect=2))
    assert "lr cannot change on resume" in line
    assert "--resume needs --output" in one_line(train_cli("fit", tiny_dataset, "--resume", expect=2))
    # a failure before any step leaves config.json untouched even though --steps changed
    video = next((tiny_dataset / "videos" / "observation.images.wrist").rglob("*.mp4"))
    moved = video.with_suffix(".bak")
    video.rename(moved)
    train_cli(*args, "--resume", "--steps", 6, expect=2)
    assert (out / "config.json").read_text() == saved
    moved.rename(video)
    result = train_cli(*args, "--resume", "--steps", 6, "--batch-size", 4)
    assert "steps 3 -> 6" in result.stdout and "batch_size 8 -> 4" in result.stdout
    new = json.loads((out / "config.json").read_text())
    assert (new["steps"], new["batch_size"], new["schedule_steps"]) == (6, 4, 3)
    assert resolve_checkpoint(out).name == "step-000006"


def test_extending_a_run_is_exact_and_logs_each_step_once(tiny_dataset, tmp_path):
    common = dict(save_every=6, log_every=2, eval_every=6, lambda_=0.5, warmup_steps=2)
    # the uninterrupted reference: 12 steps whose LR decay is over the first 6 (what extension means)
    whole = fit(
        tiny_fit(tiny_dataset, tmp_path / "whole", steps=12, schedule_steps=6, **common), progress=False
    )
    parted = tmp_path / "parted"
    fit(tiny_fit(tiny_dataset, parted, steps=6, **common), progress=False)
    # killed at step 9 after logging steps 8 and 9 but before a checkpoint: resume from step 6
    fit(tiny_fit(tiny_dataset, parted, steps=12, **common), resume=True, progress=False, stop_after=9)
    shutil.rmtree(parted / "checkpoints" / "step-000009")
    (parted / "checkpoints" / "last").write_text("step-000006\n")
    fit(tiny_fit(tiny_dataset, parted, steps=12, **common), resume=True, progress=False)
    assert same_weights(parted, whole)
    steps = metric_steps(parted)
    assert len(steps) == len(set(steps)), steps  # no row twice
    assert [s for s in steps if s[1] == "train"] == [s for s in metric_steps(whole) if s[1] == "train"]


# --- item 7: damaged checkpoints -----------------------------------------------------------------------


def test_damaged_checkpoints_are_refused_in_one_line(tiny_dataset, sidecar, tmp_path):
    from safetensors.torch import save_file

    run = fit(tiny_fit(tiny_dataset, tmp_path / "run", steps=2, val_episodes=0), progress=False)
    ckpt = resolve_checkpoint(run)
    weights_file = ckpt / "model.safetensors"
    good = weights_file.read_bytes()
    load_policy(run)  # intact: loads
    # a few bytes flipped inside the tensor data: still a valid safetensors file, NaN-free or not
    damaged = bytearray(good)
    damaged[-64:-56] = b"\xff" * 8
    weights_file.write_bytes(bytes(damaged))
    with pytest.raises(RunError, match="checksum mismatch"):
        load_policy(run)
    args = ["overlap", run, "--dataset", tiny_dataset, "--gaze", sidecar]
    assert "checksum mismatch" in one_line(train_cli(*args, expect=2))
    with pytest.raises(RunError, match="checksum mismatch"):
        fit(tiny_fit(tiny_dataset, run, steps=4, val_episodes=0), resume=True, progress=False)
    # checkpoints from before checksums: a truncated file and NaN weights are still refused
    (ckpt / "checksums.json").unlink()
    weights_file.write_bytes(good[: len(good) // 2])
    with pytest.raises(RunError, match="not a readable safetensors file"):
        load_policy(run)
    weights_file.write_bytes(good)
    tensors = load_file(weights_file)
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = torch.full_like(tensors[name], float("nan"))
    save_file(tensors, weights_file)
    with pytest.raises(RunError, match=f"weight {name} holds NaN"):
        load_policy(run)


# --- issue 22 -----------------------------------------------------------------------------------------


def _alive(pid: int) -> bool:  # a process that exited may linger as a zombie until reaped
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_loader_workers_exit_when_fit_is_killed():
    """`fit --workers N` killed with -9 runs no exit handler: its workers, mid-item, must end at once
    (torch's own check only runs between items, minutes later for a long episode)."""
    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen(
        [sys.executable, "-m", "tests.support.loader"], cwd=root, stdout=subprocess.PIPE, text=True
    )
    pids: list[int] = []
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2
        assert [parent.stdout.readline().strip() for _ in pids] == ["busy", "busy"]
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 20  # each item would take 120 s
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(p) for p in pids), "DataLoader workers outlived their killed parent"
    finally:
        parent.kill()
        for pid in pids:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
