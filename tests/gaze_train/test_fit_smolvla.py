"""`gaze-train fit --policy smolvla`: lerobot's SmolVLA through the same adapter, in this project's trainer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests.support.prep import annotate_fixations
from tests.support.train import tiny_fit

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")


def smolvla_fit(dataset, out, gaze, vlm, **changes):
    policy = {"backbone": "smolvla", "vlm": str(vlm), "chunk": 4, "n_action_steps": 2}
    base = dict(steps=4, batch_size=2, log_every=2, eval_every=4, save_every=2, eval_batches=1, lr=1e-3)
    return tiny_fit(dataset, out, str(gaze), policy=policy, **{**base, **changes})


def test_fit_policy_smolvla_trains_resumes_and_is_measured(tiny_dataset, tmp_path):
    from gaze_train.backbones.base import NoKLGradient
    from gaze_train.backbones.tiny_vlm import write_tiny_smolvlm
    from gaze_train.checkpoint import load_policy
    from gaze_train.overlap import measure_overlap
    from gaze_train.trainer import fit

    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "8", "--geometry", "pad-bottomright")
    vlm = write_tiny_smolvlm(tmp_path / "vlm", ["move the square (0)", "move the square (1)"])

    run = fit(smolvla_fit(tiny_dataset, tmp_path / "run", sidecar, vlm), progress=False, stop_after=2)
    cfg = json.loads((run / "config.json").read_text())["policy"]
    # The backbone fixed the grid and geometry from the VLM; the defaults let the KL reach the VLM.
    assert (cfg["grid"], cfg["geometry"], cfg["train_expert_only"]) == (8, "pad-bottomright", False)
    run = fit(smolvla_fit(tiny_dataset, tmp_path / "run", sidecar, vlm), resume=True, progress=False)
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines if m["split"] == "train"] == [2, 4]
    assert all(m["kl"] > 0 and 0 <= m["overlap"] <= 1 for m in lines)

    policy = load_policy(run)
    assert type(policy).__name__ == "SmolVLATrainable"
    result = measure_overlap(run, tiny_dataset, sidecar, k=10, episodes="val", batch_size=4)
    assert 0 <= result.mean <= 1
    frames = {key: np.zeros((48, 64, 3), np.uint8) for key in cfg["cameras"]}
    obs = frames | {"observation.state": np.zeros(2, np.float32), "task": "move the square (0)"}
    assert policy.select_action(obs).shape == (2,)  # what gaze-train eval calls; no gaze anywhere

    # Exported as a stock lerobot SmolVLA (weights + processors with the dataset's stats).
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from typer.testing import CliRunner

    from gaze_train.cli import app

    exported = tmp_path / "exported"
    result = CliRunner().invoke(app, ["export", str(run), "--out", str(exported)])
    assert result.exit_code == 0, result.output
    stock = SmolVLAPolicy.from_pretrained(exported)
    pre, post = make_pre_post_processors(stock.config, pretrained_path=exported)
    images = {key: torch.rand(3, 512, 512) for key in cfg["cameras"]}
    action = post(stock.select_action(pre(images | {"observation.state": torch.zeros(2), "task": "move"})))
    assert action.shape == (1, 2) and torch.isfinite(action).all()

    # lerobot's own default (VLM frozen) leaves the KL nothing to train: refused on the first step.
    frozen = smolvla_fit(tiny_dataset, tmp_path / "frozen", sidecar, vlm)
    frozen.policy.train_expert_only = True
    with pytest.raises(NoKLGradient, match="--train-expert-only"):
        fit(frozen, progress=False)
