"""`gaze_pi0` / `gaze_pi05` as a LeRobot user runs them (issue 20): a pretrained start from a stock Pi0
checkpoint, a saved gaze pipeline reloaded by lerobot's own loader in a fresh process, bf16, and the
quantile stats of an exported Pi0.5 `gaze-train fit` run. Tiny Pi0 / Pi0.5 (`tests.support.pi`), tiny
dataset, a local word-level tokenizer: nothing downloads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.support.datasets import TINY_CAMERAS
from tests.support.pi import tiny_pi, tiny_pi_patches, tiny_processors, tiny_tokenizer
from tests.support.prep import annotate_fixations


def logged(caplog, capsys) -> str:
    """lerobot's log lines (its init_logging writes to stderr beside pytest's capture)."""
    captured = capsys.readouterr()
    return caplog.text + captured.err + captured.out


def lerobot_train(monkeypatch, *args: str | Path) -> None:
    from lerobot.scripts import lerobot_train as script

    monkeypatch.setattr(sys, "argv", ["lerobot-train", *map(str, args)])
    with tiny_pi_patches():
        script.main()


def run_args(dataset: Path, sidecar: Path, tokenizer: Path, out: Path) -> list[str]:
    return [
        f"--policy.gaze_sidecar={sidecar}", f"--policy.gaze_tokenizer={tokenizer}",
        "--policy.gaze_lambda=0.1", "--policy.push_to_hub=false", "--policy.device=cpu",
        "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.tokenizer_max_length=16",
        "--dataset.repo_id=local/tiny", f"--dataset.root={dataset}", "--dataset.video_backend=pyav",
        "--batch_size=2", "--num_workers=0", "--log_freq=1", "--steps=1", f"--output_dir={out}",
    ]  # fmt: skip


@pytest.fixture
def pi_setup(tiny_dataset, tmp_path):
    """(dataset, sidecar on Pi0's 16 x 16 pad-center grid, local tokenizer directory)."""
    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "16", "--geometry", "pad-center")
    tokenizer = tmp_path / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    return tiny_dataset, sidecar, tokenizer


@pytest.mark.slow
def test_a_stock_pi0_checkpoint_starts_a_gaze_pi0_run_with_task_text_rows(
    pi_setup, tmp_path, monkeypatch, caplog, capsys
):
    """`--policy.type=gaze_pi0 --policy.pretrained_path=CKPT`: lerobot loads the checkpoint's own (stock)
    preprocessor, which has lerobot's tokenizer step and no instruction-row mask; the default
    `gaze_rows=task-text` still trains at step 1."""
    from gaze_train.backbones.pi0 import stock_pipeline_file

    dataset, sidecar, tokenizer = pi_setup
    ckpt = tmp_path / "pi0"
    policy = tiny_pi("pi0", TINY_CAMERAS, tokenizer_max_length=16)
    policy.save_pretrained(ckpt)
    for pipeline in tiny_processors(policy.config, str(tokenizer)):
        pipeline.save_pretrained(ckpt)
    for f in ckpt.glob("*processor*.json"):
        stock_pipeline_file(f)  # lerobot's own Pi0 pipeline, as a hub checkpoint has it
    assert "gaze_pi_tokenizer" not in (ckpt / "policy_preprocessor.json").read_text()
    caplog.set_level("INFO")
    out = tmp_path / "run"
    lerobot_train(
        monkeypatch,
        "--policy.type=gaze_pi0",
        f"--policy.pretrained_path={ckpt}",
        *run_args(dataset, sidecar, tokenizer, out),
    )
    assert "gaze_kl:" in logged(caplog, capsys)
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


@pytest.mark.slow
def test_a_saved_gaze_pi_pipeline_reloads_in_a_fresh_process(tmp_path):
    """lerobot's pretrained-pipeline loader (what `--resume`, `--policy.path` and lerobot-eval use), in a
    process that only ran lerobot's plugin discovery, finds the gaze tokenizer step of both policies."""
    from lerobot_policy_gaze import GazePI0Config, GazePI05Config
    from tests.support.pi import tiny_features

    tokenizer = tmp_path / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    inputs, outputs = tiny_features(TINY_CAMERAS)
    for cls in (GazePI0Config, GazePI05Config):
        config = cls(input_features=inputs, output_features=outputs, device="cpu")
        pre, _ = tiny_processors(config, str(tokenizer))
        pre.save_pretrained(tmp_path / config.type)
    script = (
        "import sys\n"
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.processor import PolicyProcessorPipeline\n"
        "register_third_party_plugins()\n"
        "for path in sys.argv[1:]:\n"
        "    pipe = PolicyProcessorPipeline.from_pretrained(path, config_filename='policy_preprocessor.json')\n"
        "    print(path, [type(s).__name__ for s in pipe.steps])\n"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    dirs = [str(tmp_path / "gaze_pi0"), str(tmp_path / "gaze_pi05")]
    run = subprocess.run(
        [sys.executable, "-c", script, *dirs], capture_output=True, text=True, env=env, timeout=600
    )
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.strip().splitlines()
    assert len(lines) == 2 and all("GazeTokenizerProcessorStep" in line for line in lines)


@pytest.mark.slow
@pytest.mark.usefixtures("reset_accelerate")
def test_lerobot_train_gaze_pi0_in_bfloat16(pi_setup, tmp_path, monkeypatch, caplog, capsys):
    """`--policy.dtype=bfloat16` (lerobot-train's bf16 autocast for Pi0): one step with the KL, finite."""
    dataset, sidecar, tokenizer = pi_setup
    caplog.set_level("INFO")
    lerobot_train(
        monkeypatch,
        "--policy.type=gaze_pi0",
        "--policy.dtype=bfloat16",
        *run_args(dataset, sidecar, tokenizer, tmp_path / "run"),
    )
    kl = float(logged(caplog, capsys).split("gaze_kl:")[-1].split()[0])
    assert np.isfinite(kl) and kl > 0


@pytest.mark.slow
def test_an_exported_pi05_fit_run_carries_its_quantile_stats(tiny_dataset, tmp_path):
    """`gaze-train fit --policy pi05` then `gaze-train export`: the exported pipeline holds q01/q99 (what
    Pi0.5's quantile normaliser reads) and stock lerobot's Pi0.5 preprocessor runs on a frame with them."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from gaze_train.trainer import fit
    from tests.support.train import tiny_fit

    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "16", "--geometry", "pad-center")
    tokenizer = tmp_path / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    policy = {"backbone": "pi05", "vlm": str(tokenizer), "chunk": 4, "n_action_steps": 2}
    policy["lerobot"] = {"tokenizer_max_length": 40}
    base = dict(steps=1, batch_size=2, log_every=1, eval_every=1, save_every=1, eval_batches=1)
    with tiny_pi_patches():
        run = fit(
            tiny_fit(tiny_dataset, tmp_path / "run", str(sidecar), policy=policy, **base), progress=False
        )
        exported = tmp_path / "exported"
        result = CliRunner().invoke(app, ["export", str(run), "--out", str(exported)])
    assert result.exit_code == 0, result.output
    config = PreTrainedConfig.from_pretrained(exported)
    pre, _ = make_pre_post_processors(config, pretrained_path=str(exported))
    normalizer = next(s for s in pre.steps if type(s).__name__ == "NormalizerProcessorStep")
    for key in ("observation.state", "action"):
        assert {"q01", "q99"} <= set(normalizer.stats[key]), normalizer.stats[key].keys()
    obs = {k: torch.rand(1, 3, h, w) for k, (h, w) in TINY_CAMERAS.items()}
    obs |= {"observation.state": torch.zeros(1, 2), "task": ["move the square (0)"]}
    batch = pre(obs)
    assert torch.isfinite(batch["observation.state"]).all()
    assert json.loads((exported / "config.json").read_text())["type"] == "pi05"
