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
    from gaze_train.checkpoint import load_policy
    from gaze_train.kl import NoKLGradient
    from gaze_train.overlap import measure_overlap
    from gaze_train.trainer import fit
    from tests.support.tiny_vlm import write_tiny_smolvlm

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


@pytest.mark.slow  # a whole annotate + fit + checkpoint: ~45 s of CPU
@pytest.mark.usefixtures("reset_accelerate")
def test_fit_policy_smolvla_bf16_step_on_cpu(tiny_dataset, tmp_path, monkeypatch):
    """`gaze-train fit --policy smolvla --mixed-precision bf16` on CPU: accelerate runs the step under CPU
    bf16 autocast (the layer's q and k are bf16) and S is still real float32, equal to the same capture
    from a float64 softmax of those q and k, a distribution per camera; the losses are finite."""
    from typer.testing import CliRunner

    from gaze_train.backbones import smolvla
    from gaze_train.backbones.base import camera_attention
    from gaze_train.cli import app
    from tests.support.precision import ProbsSpy, float64_probs
    from tests.support.tiny_vlm import write_tiny_smolvlm

    sidecar = annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "8", "--geometry", "pad-bottomright")
    vlm = write_tiny_smolvlm(tmp_path / "vlm", ["move the square (0)", "move the square (1)"])
    spy, views = ProbsSpy(), []

    def recording(probs, rows, layout):
        views.append((rows, layout, camera_attention(probs, rows, layout)))
        return views[-1][2]

    monkeypatch.setattr(smolvla, "attention_probs", spy)
    monkeypatch.setattr(smolvla, "camera_attention", recording)
    run = tmp_path / "run"
    args = ["fit", str(tiny_dataset), "--gaze", str(sidecar), "--output", str(run), "--policy", "smolvla"]
    args += ["--vlm", str(vlm), "--mixed-precision", "bf16", "--steps", "1", "--batch-size", "2"]
    args += ["--cache-frames", "--no-progress"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    call, (rows, layout, s) = spy.calls[0], views[0]
    assert call.autocast and call.q.dtype == torch.bfloat16
    assert s.dtype == torch.float32 and torch.allclose(s.sum(-1), torch.ones_like(s[..., 0]), atol=1e-5)
    assert (s - camera_attention(float64_probs(call), rows, layout)).abs().max() <= 1e-5
    train = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()][0]
    assert train["split"] == "train" and np.isfinite(train["loss"]) and train["kl"] > 0


def test_lerobot_backbones_train_on_the_pixels_of_lerobots_own_resize(tiny_dataset):
    """A lerobot policy is fed at deployment by its own resize (SmolVLA: `resize_with_pad`, padding left
    and top; Pi0 / Pi0.5: `resize_with_pad_torch`, centred; both plain bilinear). `gaze-train fit` gives it
    the very same pixels in training (no antialiasing), for a downscaled 4:3 frame and for the tiny
    dataset's items; the lean VLA keeps its antialiased resize."""
    from lerobot.policies.common.vla_utils import resize_with_pad, resize_with_pad_torch

    from gaze_train.config import PolicyConfig
    from gaze_train.data import ItemSpec, TrainSet, read_dataset
    from gaze_train.model.vision import to_canvas

    frame = torch.rand(2, 3, 480, 640, generator=torch.Generator().manual_seed(0))
    smolvla_px = resize_with_pad(frame, 512, 512, pad_value=0)
    pi_px = resize_with_pad_torch(frame.permute(0, 2, 3, 1), 224, 224).permute(0, 3, 1, 2)
    assert torch.equal(to_canvas(frame, 512, "pad-bottomright", antialias=False), smolvla_px)
    assert torch.equal(to_canvas(frame, 224, "pad-center", antialias=False), pi_px)
    assert (to_canvas(frame, 224, "pad-center") - pi_px).abs().max() > 0.1  # antialiasing does differ

    info = read_dataset(tiny_dataset)
    cams = [c.key for c in info.reader.cameras]
    for backbone, grid, patch_px, geometry in [
        ("smolvla", 8, 64, "pad-bottomright"),
        ("pi0", 16, 14, "pad-center"),
    ]:
        policy = PolicyConfig(
            backbone=backbone, grid=grid, patch_px=patch_px, geometry=geometry, cameras=cams
        )
        spec = ItemSpec.of(policy, tiny_dataset, info.episodes[:1])
        assert not spec.antialias
        items = TrainSet(spec, info.reader)
        raw = items.lerobot[3]
        for v, cam in enumerate(cams):
            x = raw[cam][None]
            own = (
                resize_with_pad(x, 512, 512, pad_value=0)
                if backbone == "smolvla"
                else resize_with_pad_torch(x.permute(0, 2, 3, 1), 224, 224).permute(0, 3, 1, 2)
            )
            assert torch.equal(items[3]["images"][v], own[0]), (backbone, cam)
    assert ItemSpec.of(PolicyConfig(cameras=cams), tiny_dataset, info.episodes[:1]).antialias
