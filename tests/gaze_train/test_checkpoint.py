"""Checkpoints as a specification (`gaze_train.checkpoint`): what a save writes, what a load gives back,
and which damaged or misplaced checkpoints are refused in one `RunError` line.

Damaged weights (a checksum mismatch, a truncated file, NaN values) are specified in
tests/gaze_train/test_faults.py (`test_damaged_checkpoints_are_refused_in_one_line`); these tests use a
tiny lean policy saved straight into tmp_path, without training.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from gaze_train.checkpoint import (
    CHECKSUMS,
    POLICY,
    STATE,
    WEIGHTS,
    last_checkpoint,
    load_policy,
    load_training_state,
    resolve_checkpoint,
    save_checkpoint,
)
from gaze_train.config import FitConfig
from gaze_train.errors import RunError
from gaze_train.model.policy import GazePolicy
from tests.support.train import tiny_policy


def _policy(**changes) -> GazePolicy:
    torch.manual_seed(0)
    return GazePolicy(tiny_policy(cameras=["a"], state_dim=3, action_dim=2, vocab=["pick"], **changes))


def _state() -> dict:
    return {"step": 3, "optimizer": {"lr": 0.001, "moments": torch.arange(4.0)}, "rng": torch.ones(2)}


def _run(tmp_path: Path, steps: tuple[int, ...] = (3,), keep: int = 2) -> Path:
    """A run directory (config.json) with a checkpoint of the tiny policy at each of `steps`."""
    run = tmp_path / "run"
    run.mkdir()
    FitConfig(dataset="/data/pick").save(run / "config.json")
    for step in steps:
        save_checkpoint(run, step, _policy(), _state(), keep=keep)
    return run


def refused(path: Path, load=load_policy, one_line: bool = True) -> str:
    with pytest.raises(RunError) as err:
        load(path)
    assert not one_line or "\n" not in str(err.value)
    return str(err.value)


# --- round trip --------------------------------------------------------------------------------------


def test_a_saved_policy_loads_back_with_the_same_weights(tmp_path):
    original = _policy().state_dict()
    loaded = load_policy(_run(tmp_path))
    assert loaded.state_dict().keys() == original.keys()
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in original.items())
    assert not loaded.training  # ready to evaluate


def test_the_policy_config_is_saved_beside_the_weights(tmp_path):
    loaded = load_policy(_run(tmp_path))
    assert loaded.cfg == _policy().cfg


def test_the_training_state_loads_back_as_tensors_and_numbers(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    state = load_training_state(ckpt)
    assert state["step"] == 3 and state["optimizer"]["lr"] == 0.001
    assert torch.equal(state["optimizer"]["moments"], torch.arange(4.0))


def test_a_checkpoint_holds_safetensors_weights_and_checksums_of_every_file(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    assert sorted(p.name for p in ckpt.iterdir()) == sorted([WEIGHTS, POLICY, STATE, CHECKSUMS])
    assert set(json.loads((ckpt / CHECKSUMS).read_text())) == {WEIGHTS, POLICY, STATE}
    # a safetensors file starts with the little-endian length of its JSON header, then the header
    header = (ckpt / WEIGHTS).read_bytes()
    assert header[8:9] == b"{"


def test_last_names_the_newest_checkpoint_and_only_the_kept_ones_remain(tmp_path):
    run = _run(tmp_path, steps=(2, 4, 6), keep=2)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["last", "step-000004", "step-000006"]
    assert resolve_checkpoint(run).name == "step-000006"


def test_keep_zero_keeps_every_checkpoint(tmp_path):
    run = _run(tmp_path, steps=(2, 4, 6), keep=0)
    assert len(list((run / "checkpoints").glob("step-*"))) == 3


def test_a_staging_folder_left_by_a_killed_save_is_cleared_by_the_next_save(tmp_path):
    run = _run(tmp_path, steps=(2,))
    stale = run / "checkpoints" / ".step-000004.tmp-99999"
    stale.mkdir()
    (stale / WEIGHTS).write_bytes(b"half")
    save_checkpoint(run, 4, _policy(), _state(), keep=2)
    assert not stale.exists()


# --- refusals ----------------------------------------------------------------------------------------


def test_a_path_that_is_neither_a_run_nor_a_checkpoint_is_refused(tmp_path):
    assert refused(tmp_path, resolve_checkpoint) == (
        f"{tmp_path}: neither a run directory (no config.json) nor a checkpoint (no {WEIGHTS})"
    )


def test_a_run_without_a_checkpoint_is_refused(tmp_path):
    run = _run(tmp_path, steps=())
    assert refused(run, resolve_checkpoint) == f"{run}: this run has no checkpoint yet"


def test_last_naming_a_folder_outside_the_run_is_refused(tmp_path):
    run = _run(tmp_path)
    elsewhere = tmp_path / "elsewhere"
    resolve_checkpoint(run).rename(elsewhere)  # a complete checkpoint, but not this run's
    (run / "checkpoints" / "last").write_text("../../elsewhere\n")
    assert "which is not a complete checkpoint of this run" in refused(run, last_checkpoint)


def test_last_naming_an_incomplete_checkpoint_is_refused(tmp_path):
    run = _run(tmp_path)
    (resolve_checkpoint(run) / WEIGHTS).unlink()
    assert refused(run, last_checkpoint) == (
        f"{run / 'checkpoints' / 'last'}: names step-000003, which is not a complete checkpoint of this run"
    )


def test_an_unreadable_policy_config_is_refused(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    (ckpt / CHECKSUMS).unlink()  # as a checkpoint from before checksums: the reader itself must refuse
    (ckpt / POLICY).write_text('{"dim": ')
    assert refused(ckpt).startswith(f"{ckpt / POLICY}: cannot read the policy config (")


def test_weights_of_another_architecture_are_refused(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    (ckpt / CHECKSUMS).unlink()
    saved = json.loads((ckpt / POLICY).read_text())
    (ckpt / POLICY).write_text(json.dumps(saved | {"depth": saved["depth"] + 1}))
    assert refused(ckpt).startswith(f"{ckpt / WEIGHTS}: weights do not fit the policy in {POLICY} (")


def _pickled_object_state(tmp_path: Path) -> Path:
    """A checkpoint (from before checksums) whose training state pickles an object, not just tensors."""
    ckpt = resolve_checkpoint(_run(tmp_path))
    (ckpt / CHECKSUMS).unlink()
    torch.save({"step": 3, "sampler": Path("/x")}, ckpt / STATE)
    return ckpt


def test_a_training_state_that_is_not_plain_tensors_is_refused(tmp_path):
    """weights_only=True: a pickled object (which could run code when loaded) is never unpickled."""
    ckpt = _pickled_object_state(tmp_path)
    message = refused(ckpt, load_training_state, one_line=False)
    assert message.startswith(f"{ckpt / STATE}: cannot read the training state (UnpicklingError)")


def test_a_training_state_that_is_not_plain_tensors_is_refused_in_one_line(tmp_path):
    assert "\n" not in refused(_pickled_object_state(tmp_path), load_training_state, one_line=False)


def test_a_file_missing_from_a_checksummed_checkpoint_is_refused(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    (ckpt / STATE).unlink()
    assert refused(ckpt, load_training_state) == f"{ckpt / STATE}: missing from the checkpoint"


def test_damaged_checksums_are_refused(tmp_path):
    ckpt = resolve_checkpoint(_run(tmp_path))
    (ckpt / CHECKSUMS).write_text("{")
    assert refused(ckpt) == (
        f"{ckpt / CHECKSUMS}: unreadable or has no entry for {POLICY}; the checkpoint is damaged"
    )


def test_an_edited_policy_config_is_a_checksum_mismatch(tmp_path):
    """Session 9's probe: policy.json was in checksums.json but never compared, so an edited one built
    another policy (and gave advice about the sidecar) instead of being refused like the weights."""
    ckpt = resolve_checkpoint(_run(tmp_path))
    saved = json.loads((ckpt / POLICY).read_text())
    (ckpt / POLICY).write_text(json.dumps(saved | {"grid": 16}))
    assert refused(ckpt).startswith(f"{ckpt / POLICY}: checksum mismatch")


def test_a_run_whose_last_pointer_is_gone_names_its_checkpoints(tmp_path):
    run = _run(tmp_path, steps=(3, 6))
    (run / "checkpoints" / "last").unlink()
    assert refused(run, resolve_checkpoint) == (
        f"{run}: checkpoints/last is missing, though step-000003, step-000006 are there; "
        f"pass a checkpoint directory, e.g. {run / 'checkpoints' / 'step-000006'}"
    )
