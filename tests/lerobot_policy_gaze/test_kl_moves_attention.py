"""The KL moves a lerobot VLA's attention (issue 20 item 4; docs/guide.md "Does the KL move a lerobot VLA's
attention?"): on a recorded sim `pick` dataset with kinematic gaze, a tiny SmolVLA trained with lambda 0.1
ends with a top-10 overlap clearly above the lambda = 0 run of the same seed and steps, through both doors:
`gaze-train fit` (its held-out episode) and `lerobot-train --policy.type=gaze_smolvla` (the
`gaze_overlap` it logs over the last quarter of the run, training batches); and so does a tiny Pi0
through `lerobot-train --policy.type=gaze_pi0`.

Settings a tiny model trained from scratch for a few dozen steps needs, and nothing else: lr 1e-3 (lerobot's
presets, 1e-4 / 2.5e-5, are fine-tuning rates for pretrained VLMs; gaze-train fit's 3e-4 decays to 10 % in
a short run; fit's warm-up is its default, capped at a tenth of the run), and a SmolVLM whose SigLIP takes the 64 px frames as they are (4 px
patches, pixel shuffle 2: still 8 x 8 tokens per camera, pad-bottomright), which makes a step about ten
times cheaper than the 512 px tiny SmolVLM.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator

import pytest

from tests.support.prep import cli
from tests.support.rendering import require_gl

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")

EPISODES = 4  # gaze-train fit holds the last one out (val_episodes=1)
FIT_STEPS = 60
BATCH = 8
LR = 1e-3
# overlap(lambda = 0.1) - overlap(lambda = 0): top-10 of 64 (SmolVLA) or 256 (Pi0) tokens per camera.
MARGIN = 0.08
KL_MARGIN = 0.1  # KL(G || S) of the lambda = 0 run minus that of the lambda = 0.1 run
# Each backbone's default gaze_layer (SmolVLA's penultimate: lerobot freezes its last VLM layer whole,
# whose random q / k projections keep S nearly flat; docs/results.md), as a user who sets none gets.
# Pi0 at 112 px (`image_resolution`): 8 x 8 SigLIP tokens per camera instead of 16 x 16 at 224 px, the
# same layers at a quarter of the image tokens.
PI0_RESOLUTION = 112
GRIDS = {"smolvla": (8, "pad-bottomright"), "pi0": (PI0_RESOLUTION // 14, "pad-center")}


@pytest.fixture(scope="module")
def pick(tmp_path_factory):
    """(dataset, vlm dir, tokenizer dir): scripted `pick` at 64 px, kinematic gaze for both backbones."""
    require_gl()
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from tests.support.pi import tiny_tokenizer
    from tests.support.tiny_vlm import write_tiny_smolvlm

    root = tmp_path_factory.mktemp("kl")
    ds = root / "pick"
    args = ["sim", "record", "--task", "pick", "--episodes", str(EPISODES), "--size", "64", "--out", str(ds)]
    result = CliRunner().invoke(app, [*args, "--no-progress"])
    assert result.exit_code == 0, result.output
    for kind, (grid, geometry) in GRIDS.items():
        cli(
            "annotate", ds, "--source", "kinematic", "-o", "objects=observation.object_pos", "--name", kind,
            "--patch-grid", str(grid), "--geometry", geometry, "--workers", "1", "--no-progress",
        )  # fmt: skip
    tasks = list(pq.read_table(ds / "meta" / "tasks.parquet").to_pandas().index.astype(str))
    vlm = write_tiny_smolvlm(root / "vlm", tasks, image_size=64, patch_size=4, scale_factor=2)
    tokenizer = root / "tokenizer"
    tiny_tokenizer().save_pretrained(tokenizer)
    return ds, vlm, tokenizer


@contextlib.contextmanager
def small_vocab_pi() -> Iterator[None]:
    """`tiny_pi_patches` with a 512-token PaliGemma vocabulary instead of the hard-coded 257152 (the tiny
    tokenizer's ids stop below 300): a Pi0 step costs about a third less, the layers are the same."""
    from lerobot.policies.pi0 import modeling_pi0

    from tests.support.pi import tiny_pi_patches

    with tiny_pi_patches():
        tiny = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma

        class SmallVocab(tiny):  # type: ignore[misc, valid-type]
            def __init__(self, config):
                config.text_config.vocab_size = 512
                super().__init__(config)

        modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = SmallVocab
        try:
            yield
        finally:
            modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = tiny


def fit_metrics(pick, out, lam: float, steps: int) -> dict[str, float]:
    """The held-out metrics at the end of a `gaze-train fit --policy smolvla` run."""
    from gaze_train.config import FitConfig, PolicyConfig
    from gaze_train.trainer import fit

    ds, vlm, _ = pick
    cfg = FitConfig(
        dataset=str(ds),
        gaze=str(ds / "gaze" / "smolvla"),
        lambda_=lam,
        output=str(out),
        steps=steps,
        batch_size=BATCH,
        lr=LR,
        seed=0,
        val_episodes=1,
        eval_every=steps,
        log_every=steps,
        save_every=10 * steps,
        cache_frames=True,
        policy=PolicyConfig(backbone="smolvla", vlm=str(vlm), chunk=4),
    )
    run = fit(cfg, progress=False)
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [m for m in lines if m["split"] == "val"][-1]


def lerobot_args(kind: str, vlm, tokenizer) -> list[str]:
    if kind == "smolvla":
        return [
            "--policy.type=gaze_smolvla", f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false",
            "--policy.train_expert_only=false", "--policy.resize_imgs_with_padding=[64,64]",
        ]  # fmt: skip
    return [
        "--policy.type=gaze_pi0",
        f"--policy.gaze_tokenizer={tokenizer}",
        "--policy.tokenizer_max_length=16",
        f"--policy.image_resolution=[{PI0_RESOLUTION},{PI0_RESOLUTION}]",
    ]


def lerobot_metrics(
    pick, out, monkeypatch, capsys, kind: str, lam: float, steps: int, batch: int
) -> dict[str, float]:
    """`gaze_overlap` / `gaze_kl` as lerobot-train logs them at its last log: the mean over the last quarter
    of the run (lerobot's meters average the steps since the previous log)."""
    from lerobot.scripts import lerobot_train

    ds, vlm, tokenizer = pick
    args = [
        *lerobot_args(kind, vlm, tokenizer), f"--policy.gaze_sidecar={ds / 'gaze' / kind}",
        f"--policy.gaze_lambda={lam}", f"--policy.optimizer_lr={LR}", "--policy.push_to_hub=false",
        "--policy.device=cpu", "--policy.chunk_size=4", "--policy.n_action_steps=4",
        "--dataset.repo_id=local/pick", f"--dataset.root={ds}", "--dataset.video_backend=pyav",
        f"--steps={steps}", f"--batch_size={batch}", f"--log_freq={steps // 4}", "--save_checkpoint=false",
        "--num_workers=0", "--seed=0", f"--output_dir={out}",
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["lerobot-train", *args])
    capsys.readouterr()
    with small_vocab_pi():
        lerobot_train.main()
    # lerobot's init_logging replaces the root handlers with its own console handler (stderr).
    text = capsys.readouterr().err
    logged = {
        name: [float(w.split(":")[1]) for w in text.split() if w.startswith(f"gaze_{name}:")]
        for name in ("overlap", "kl")
    }
    assert all(len(v) == 4 for v in logged.values()), text[-2000:]
    return {name: v[-1] for name, v in logged.items()}


@pytest.mark.slow
@pytest.mark.e2e
def test_gaze_train_fit_moves_held_out_smolvla_attention_toward_gaze(pick, tmp_path, reset_accelerate):
    with_kl = fit_metrics(pick, tmp_path / "kl", 0.1, steps=FIT_STEPS)
    without = fit_metrics(pick, tmp_path / "none", 0.0, steps=FIT_STEPS)
    print("fit smolvla", with_kl, without)  # the measured arms, shown by pytest -rP
    assert with_kl["overlap"] - without["overlap"] >= MARGIN, (with_kl, without)
    assert without["kl"] - with_kl["kl"] >= KL_MARGIN, (with_kl, without)


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.parametrize(("kind", "steps", "batch"), [("smolvla", 24, BATCH), ("pi0", 32, 4)])
def test_lerobot_train_moves_attention_toward_gaze(
    pick, tmp_path, monkeypatch, capsys, reset_accelerate, kind, steps, batch
):
    """Pi0 through this door only: at batch 4 a step still costs about four SmolVLA steps."""
    with_kl = lerobot_metrics(pick, tmp_path / "kl", monkeypatch, capsys, kind, 0.1, steps, batch)
    without = lerobot_metrics(pick, tmp_path / "none", monkeypatch, capsys, kind, 0.0, steps, batch)
    with capsys.disabled():
        print("lerobot-train", kind, with_kl, without)
    assert with_kl["overlap"] - without["overlap"] >= MARGIN, (with_kl, without)
    assert without["kl"] - with_kl["kl"] >= KL_MARGIN, (with_kl, without)
