"""GLC's CPU batch shape: micro-batches or the whole batch, chosen by timing both on the job's own batches
(gaze_prep/sources/glc/batch_shape.py), recorded in the manifest's `runtime`, and forced with
`-o batch_shape`."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.settings import GLCBatchShape
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources.glc.batch_shape import ORDER, WARM_UP, BatchShapePicker, fastest
from gaze_prep.sources.glc.checkpoint import save_glc
from gaze_prep.sources.glc.model import GLC, GLCConfig
from tests.support.glc import filled_glc
from tests.support.prep import arrays, cli

micro, whole = GLCBatchShape.micro, GLCBatchShape.whole
SLOW_S = 1.5  # added to each batch of the slowed shape: well above this machine's noise (0.2-0.7 s)


@pytest.fixture
def small_weights(tmp_path):
    weights = tmp_path / "glc-small.safetensors"
    save_glc(filled_glc(GLCConfig.small()), weights)
    return weights


def annotate_glc(dataset, weights, name, *extra):
    """The tiny dataset's 24 clips (4 episodes x 2 cameras x 3) in 8 batches of 3 through one process."""
    cli("annotate", dataset, "--source", "glc", "--checkpoint", weights, "--no-progress", "--name", name,
        "-o", "batch_size=3", *extra)  # fmt: skip
    return json.loads((dataset / "gaze" / name / "manifest.json").read_text())


def passes_of(monkeypatch, slow: GLCBatchShape | None = None) -> list[int]:
    """Record the clips of every pass of the network; `slow` makes one shape slower for real: each
    whole-batch pass (more than one clip) or each one-clip pass sleeps, so that a batch of 3 clips
    takes `SLOW_S` longer in that shape."""
    passes: list[int] = []
    inner = GLC._forward

    def forward(self, x):
        passes.append(len(x))
        if slow is whole and len(x) > 1:
            time.sleep(SLOW_S)
        if slow is micro and len(x) == 1:
            time.sleep(SLOW_S / 3)
        return inner(self, x)

    monkeypatch.setattr(GLC, "_forward", forward)
    return passes


def test_fastest_is_the_lowest_median():
    assert fastest({micro: [1.0, 1.1], whole: [1.2, 1.3]}) is micro
    assert fastest({micro: [1.0, 3.0, 1.1], whole: [1.2, 1.2, 1.2]}) is micro  # one slow outlier: median
    assert fastest({micro: [2.0, 2.1], whole: [1.9, 2.0]}) is whole
    assert fastest({micro: [1.0], whole: [1.0]}) is micro  # a tie keeps the first listed


def test_the_schedule_times_real_calls_and_follows_a_change():
    """The picker's schedule with a clock that charges each shape a set cost (the shape read from the
    network's `cpu_micro_batch`, as the picker sets it; the network itself is not run): warm-up once per
    shape, then A B B A timed, the cheaper kept, checked again every `recheck` batches."""
    model = GLC(GLCConfig.small())
    cost = {micro: 1.0, whole: 2.0}  # seconds per call, read by the clock
    now = [0.0]
    shapes: list[str] = []

    def forward(x):
        shape = micro if model.cpu_micro_batch else whole
        shapes.append(shape.value)
        now[0] += cost[shape]
        return x[:, :1]

    picker = BatchShapePicker(model, forward=forward, recheck=8, clock=lambda: now[0])
    x = torch.randn(2, 3, 8, 4, 4)
    for _ in range(6):
        assert picker(x) is not None
    assert shapes == [s.value for s in (*WARM_UP, *ORDER)]
    assert picker.chosen is micro and len(picker.checks) == 1
    assert picker.checks[0].seconds_per_clip == {"micro": [0.5, 0.5], "whole": [1.0, 1.0]}
    assert picker.checks[0].first_batch == 2
    cost[micro] = 3.0  # the load changes: micro-batching is now the slower
    for _ in range(4):
        picker(x)
    assert shapes[6:] == ["micro"] * 4 and picker.chosen is micro  # the next check starts at 2 + 8
    for _ in range(4):
        picker(x)
    assert shapes[10:] == [s.value for s in ORDER] and picker.chosen is whole
    assert picker.checks[1].first_batch == 10
    picker(x[:1])  # one clip: a single shape, neither counted nor timed
    assert picker.batches == 14 and len(picker.checks) == 2 and len(shapes) == 15
    record = picker.record()
    assert record["mode"] == "auto" and record["chosen"] == "whole" and "untimed" not in record


@pytest.mark.parametrize("slow", [whole, micro])
def test_annotate_does_not_choose_a_slowed_shape(tiny_dataset, small_weights, monkeypatch, slow):
    passes = passes_of(monkeypatch, slow)
    manifest = annotate_glc(tiny_dataset, small_weights, "auto")
    assert validate(tiny_dataset / "gaze" / "auto", LeRobotReader.open(tiny_dataset).fingerprint()) == []
    (record,) = manifest["runtime"]  # one worker process
    shape = record["batch_shape"]
    assert record["host"] and shape["mode"] == "auto" and shape["micro_batch"] == 1
    assert shape["chosen"] == (micro if slow is whole else whole).value, shape
    (check,) = shape["checks"]  # 8 batches: 2 warm-up, 4 timed, 2 in the shape kept
    timed = check["seconds_per_clip"]
    assert min(timed[slow.value]) > max(timed[shape["chosen"]])  # the measurement saw the slowdown
    assert check["first_batch"] == 2 and len(timed["micro"]) == len(timed["whole"]) == 2
    kept = [1, 1, 1] if shape["chosen"] == "micro" else [3]
    assert passes[-2 * len(kept) :] == 2 * kept  # the last two batches ran in the shape kept
    assert "batch_shape" not in manifest["source"]["config"]  # a speed setting, not what the sidecar is


def test_forcing_a_shape_runs_it_and_changes_no_map(tiny_dataset, small_weights, monkeypatch):
    passes = passes_of(monkeypatch)
    maps, manifests = {}, {}
    for shape in GLCBatchShape:
        passes.clear()
        manifests[shape] = annotate_glc(
            tiny_dataset, small_weights, shape.value, "-o", f"batch_shape={shape}"
        )
        maps[shape] = arrays(tiny_dataset / "gaze" / shape.value)["patches"]
        if shape is micro:
            assert passes == [1] * 24
        if shape is whole:
            assert passes == [3] * 8
    for shape in (micro, whole):
        record = manifests[shape]["runtime"][0]["batch_shape"]
        assert record["chosen"] == shape.value and record["checks"] == [] and record["untimed"] == "forced"
    assert len(manifests[GLCBatchShape.auto]["runtime"][0]["batch_shape"]["checks"]) == 1
    # the same sidecar whichever shape ran: maps equal to float rounding (the GEMMs' blocking differs
    # with the batch; 6e-7 on the logits), the same `source` entry, and a rerun finds it complete
    assert all(np.allclose(maps[s], maps[micro], atol=1e-6, rtol=0) for s in GLCBatchShape)
    assert len({json.dumps(m["source"], sort_keys=True) for m in manifests.values()}) == 1
    again = cli("annotate", tiny_dataset, "--source", "glc", "--checkpoint", small_weights,
                "--no-progress", "--name", "micro", "-o", "batch_size=3", "-o", "batch_shape=whole")  # fmt: skip
    assert "already" in again.stdout, again.stdout


def test_a_bad_batch_shape_is_one_line(tiny_dataset, small_weights):
    line = cli("annotate", tiny_dataset, "--source", "glc", "--checkpoint", small_weights,
               "-o", "batch_shape=fast", expect=2).stderr  # fmt: skip
    assert "-o batch_shape='fast' is not one of auto, micro, whole" in line
