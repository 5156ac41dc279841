"""gaze-train under faults: non-finite data, moved or resumed runs, corrupted checkpoints."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import zarr
from helpers import annotate_fixations
from safetensors.torch import load_file
from train_helpers import TINY_GRID, tiny_fit
from typer.testing import CliRunner

from gaze_prep.errors import SidecarError
from gaze_prep.sidecar import GazeSidecar, validate
from gaze_train.checkpoint import load_policy, resolve_checkpoint
from gaze_train.cli import app
from gaze_train.errors import RunError
from gaze_train.trainer import fit


def train_cli(*args, expect: int = 0):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == expect, f"exit {result.exit_code}\n{result.stdout}\n{result.stderr}"
    return result


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


@pytest.fixture
def sidecar(tiny_dataset, tmp_path):
    return annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", str(TINY_GRID))


def weights(run):
    return load_file(resolve_checkpoint(run) / "model.safetensors")


def same_weights(a, b) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def metric_steps(run):
    return [(r["step"], r["split"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]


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
