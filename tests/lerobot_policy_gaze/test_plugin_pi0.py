"""`lerobot-train --policy.type=gaze_pi0`: lerobot's own training loop with the gaze term (tiny Pi0, CPU).

lerobot builds Pi0 at full size; the run happens in-process under `tiny_pi_patches` (the same three
size patches the adapter tests use), everything else is `lerobot-train` as a user runs it: plugin
discovery, the dataset, `gaze_pi0`'s processors and forward, the checkpoint.
"""

from __future__ import annotations

import sys

import pytest
import torch

from gaze_train.kl import NoKLGradient
from tests.support.datasets import TINY_CAMERAS
from tests.support.pi import tiny_pi_patches, tiny_tokenizer
from tests.support.prep import annotate_fixations


def lerobot_train(monkeypatch, *args: str) -> None:
    from lerobot.scripts import lerobot_train as script

    monkeypatch.setattr(sys, "argv", ["lerobot-train", *args])
    with tiny_pi_patches():
        script.main()


def common_args(dataset, sidecar, tokenizer, out) -> list[str]:
    return [
        "--policy.type=gaze_pi0",
        f"--policy.gaze_sidecar={sidecar}",
        f"--policy.gaze_tokenizer={tokenizer}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--policy.chunk_size=4",
        "--policy.n_action_steps=4",
        "--policy.tokenizer_max_length=16",
        "--dataset.repo_id=local/tiny",
        f"--dataset.root={dataset}",
        "--dataset.video_backend=pyav",
        "--batch_size=2",
        "--num_workers=0",
        f"--output_dir={out}",
    ]


def test_lerobot_train_gaze_pi0_logs_the_kl_and_writes_a_checkpoint(
    tiny_dataset, tmp_path, monkeypatch, capsys, caplog
):
    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "16", "--geometry", "pad-center")
    tokenizer = tmp_path / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    out = tmp_path / "run"
    caplog.set_level("INFO")
    lerobot_train(
        monkeypatch,
        *common_args(tiny_dataset, sidecar, tokenizer, out),
        "--policy.gaze_lambda=0.1",
        "--steps=2",
        "--log_freq=1",
        "--save_freq=2",
    )
    logged = caplog.text + capsys.readouterr().err
    assert "gaze_kl:" in logged and "gaze_overlap:" in logged
    model = out / "checkpoints" / "last" / "pretrained_model"
    assert (model / "model.safetensors").is_file()
    assert '"type": "gaze_pi0"' in (model / "config.json").read_text()

    # Exported as `pi0`, stock lerobot loads it (weights, config, pre/post-processors) and acts, no gaze.
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from gaze_train.cli import app

    exported = tmp_path / "exported"
    result = CliRunner().invoke(app, ["export", str(model), "--out", str(exported)])
    assert result.exit_code == 0, result.output
    assert '"type": "pi0"' in (exported / "config.json").read_text()
    assert "gaze_" not in (exported / "config.json").read_text()
    with tiny_pi_patches():
        policy = PI0Policy.from_pretrained(exported)
    assert type(policy.config).__name__ == "PI0Config"
    trained = load_file(model / "model.safetensors")
    for name, p in policy.state_dict().items():
        assert torch.equal(p, trained[name]), name
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(exported))
    assert "GazeTokenizerProcessorStep" not in [type(s).__name__ for s in pre.steps]
    obs = {key: torch.rand(1, 3, h, w) for key, (h, w) in TINY_CAMERAS.items()}
    obs |= {"observation.state": torch.zeros(1, 2), "task": ["move the square (0)"]}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 2) and torch.isfinite(action).all()

    # A sidecar made for another token grid is refused, with the annotate command to re-run.
    annotate_fixations(
        tiny_dataset, tmp_path, "--patch-grid", "8", "--geometry", "pad-center", "--name", "coarse"
    )
    wrong = tiny_dataset / "gaze" / "coarse"
    with pytest.raises(Exception, match="--for-policy pi0 "):
        lerobot_train(monkeypatch, *common_args(tiny_dataset, wrong, tokenizer, tmp_path / "r2"), "--steps=1")


def test_lerobot_train_gaze_pi0_refuses_a_frozen_vlm(tiny_dataset, tmp_path, monkeypatch):
    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "16", "--geometry", "pad-center")
    with pytest.raises(NoKLGradient, match="train_expert_only=false"):
        lerobot_train(
            monkeypatch,
            *common_args(tiny_dataset, sidecar, tmp_path / "tok", tmp_path / "run"),
            "--policy.train_expert_only=true",
            "--steps=1",
        )


def test_gaze_train_fit_policy_pi0_trains_and_is_measured(tiny_dataset, tmp_path):
    """`gaze-train fit --policy pi0` (in-process, tiny Pi0): the backbone fixes 16x16 pad-center, the KL is
    logged, the checkpoint reloads as the same trainable and `overlap` measures it."""
    import json

    from gaze_train.checkpoint import load_policy
    from gaze_train.overlap import measure_overlap
    from gaze_train.trainer import fit
    from tests.support.train import tiny_fit

    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "16", "--geometry", "pad-center")
    tokenizer = tmp_path / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    policy = {"backbone": "pi0", "vlm": str(tokenizer), "chunk": 4, "n_action_steps": 2}
    policy["lerobot"] = {"tokenizer_max_length": 16}
    base = dict(steps=2, batch_size=2, log_every=1, eval_every=2, save_every=2, eval_batches=1, lr=1e-4)
    with tiny_pi_patches():
        run = fit(
            tiny_fit(tiny_dataset, tmp_path / "run", str(sidecar), policy=policy, **base), progress=False
        )
        cfg = json.loads((run / "config.json").read_text())["policy"]
        assert (cfg["grid"], cfg["geometry"], cfg["patch_px"]) == (16, "pad-center", 14)
        lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert all(m["kl"] > 0 and 0 <= m["overlap"] <= 1 for m in lines)
        assert type(load_policy(run)).__name__ == "PiTrainable"
        result = measure_overlap(run, tiny_dataset, sidecar, k=10, episodes="val", batch_size=2)
    assert 0 <= result.mean <= 1
