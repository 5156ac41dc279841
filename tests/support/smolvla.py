"""Builders for the SmolVLA tests: lerobot's own SmolVLAPolicy on a tiny local SmolVLM (random weights)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

CAMERAS = ["observation.images.front", "observation.images.wrist"]
TASKS = ["pick up the red cube", "lift the green cube from the table"]


def tiny_vlm_dir(root: Path) -> Path:
    from tests.support.tiny_vlm import write_tiny_smolvlm

    return write_tiny_smolvlm(root, TASKS)


def smolvla_config(vlm: Path, frame_hw=(96, 128), state_dim=3, action_dim=2, **changes):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    base = dict(vlm_model_name=str(vlm), load_vlm_weights=False, chunk_size=4, n_action_steps=4, device="cpu")
    cfg = SmolVLAConfig(**{**base, **changes})
    cfg.input_features = {key: PolicyFeature(FeatureType.VISUAL, (3, *frame_hw)) for key in CAMERAS}
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return cfg


def smolvla_policy(vlm: Path, **changes):
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    torch.manual_seed(0)
    return SmolVLAPolicy(smolvla_config(vlm, **changes))


def preprocessed_batch(policy, batch_size=2, frame_hw=(96, 128), seed=0) -> dict:
    """A batch as lerobot's SmolVLA preprocessor makes it (tokenised tasks, normalised state/action)."""
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    g = torch.Generator().manual_seed(seed)
    pre, _ = make_smolvla_pre_post_processors(policy.config, dataset_stats=None)
    raw = {key: torch.rand(batch_size, 3, *frame_hw, generator=g) for key in CAMERAS}
    raw["observation.state"] = torch.randn(batch_size, 3, generator=g)
    raw["action"] = torch.randn(batch_size, policy.config.chunk_size, 2, generator=g)
    raw["task"] = [TASKS[i % len(TASKS)] for i in range(batch_size)]
    return pre(raw)


def newline_vlm_dir(root: Path) -> Path:
    """The tiny SmolVLM with a tokenizer that keeps the `\\n` lerobot appends to every task as a token of
    its own, as SmolVLM2's byte-level tokenizer does (the tiny one drops whitespace)."""
    import json

    from tokenizers import Regex, Tokenizer, models, pre_tokenizers

    out = tiny_vlm_dir(root)
    tok = Tokenizer.from_file(str(out / "tokenizer.json"))
    vocab = tok.get_vocab()
    vocab["\n"] = len(vocab)
    tok.model = models.WordLevel(vocab=vocab, unk_token="<unk>")
    # Whitespace's own rule (words, punctuation runs) plus the newline, which it would drop.
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(r"\w+|[^\w\s]+|\n"), behavior="removed", invert=True)
    tok.save(str(out / "tokenizer.json"))
    config = json.loads((out / "config.json").read_text())
    config["text_config"]["vocab_size"] = len(vocab)
    (out / "config.json").write_text(json.dumps(config))
    return out


def run_issue_command(dataset: Path, sidecar: Path, vlm: Path, out: Path) -> subprocess.CompletedProcess:
    """Issue 20's `lerobot-train --policy.type=gaze_smolvla ...` command, as a user types it (plus a log
    line per step and no DataLoader workers, for 2 CPU cores), run by the installed `lerobot-train`."""
    command = [
        str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=gaze_smolvla",
        f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false",
        "--policy.train_expert_only=false", f"--policy.gaze_sidecar={sidecar}", "--policy.gaze_lambda=0.1",
        "--policy.push_to_hub=false", "--dataset.repo_id=local/x", f"--dataset.root={dataset}",
        "--steps=3", "--batch_size=2", f"--output_dir={out}", "--log_freq=1", "--num_workers=0",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    return subprocess.run(command, capture_output=True, text=True, env=env, cwd=out.parent, timeout=900)
