"""SmolVLA at full size on CPU: SmolVLM2-500M's published architecture with random weights
(`write_full_size_smolvlm`), SmolVLA's defaults (`num_vlm_layers=16`, `load_vlm_weights=false`), two 4:3
cameras. The tiny tests' claims, checked where the sizes are a real user's: S has 64 columns per camera
and sums to 1 per camera in fp32 and under bf16 autocast, a marker pixel lands on the token the
`pad-bottomright` sidecar gives its mass, and one training step with the KL runs through both doors
(`gaze-train fit` and the installed `lerobot-train --policy.type=gaze_smolvla`), in fp32 and in bf16
autocast.

Slow: a 450 M-parameter model (306 M trainable) is built per test, batch 1, one step, about 10 GB of
memory. Run by `make test-fullsize`, not by `make test`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gaze_common.patches import Geometry, project
from tests.support.prep import cli
from tests.support.smolvla import CAMERAS, TASKS, preprocessed_batch, smolvla_policy

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
pytestmark = [pytest.mark.slow, pytest.mark.fullsize]

FRAME_HW = (96, 128)  # 4:3, as 480 x 640 cameras are; resize_with_pad puts 128 rows of padding on top


@pytest.fixture(scope="module")
def full_vlm(tmp_path_factory):
    from tests.support.tiny_vlm import write_full_size_smolvlm

    return write_full_size_smolvlm(tmp_path_factory.mktemp("vlm") / "smolvlm2-500m", TASKS)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """(dataset, sidecar): one 6-frame episode, the two cameras at 96 x 128, centre gaze on 8 x 8."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("full") / "ds"
    features = {
        key: {"dtype": "video", "shape": (*FRAME_HW, 3), "names": ["height", "width", "channels"]}
        for key in CAMERAS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (2,), "names": ["x", "y"]}
    features["action"] = {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}
    ds = LeRobotDataset.create("local/full", fps=10, features=features, root=root, use_videos=True)
    rng = np.random.default_rng(0)
    for _ in range(6):
        frame = {key: rng.integers(0, 255, (*FRAME_HW, 3), dtype=np.uint8) for key in CAMERAS}
        frame |= {"observation.state": np.zeros(2, np.float32), "action": np.zeros(2, np.float32)}
        ds.add_frame(frame | {"task": TASKS[0]})
    ds.save_episode()
    ds.finalize()
    cli("annotate", root, "--source", "center", "--patch-grid", "8", "--geometry", "pad-bottomright",
        "--no-progress")  # fmt: skip
    return root, root / "gaze" / "center"


def test_full_size_s_has_64_columns_per_camera_and_the_marker_lands_on_its_token(full_vlm):
    from gaze_train.backbones.smolvla import SmolVLAAttention
    from gaze_train.kl import head_mean

    policy = smolvla_policy(full_vlm, train_expert_only=False, frame_hw=FRAME_HW)
    vlm = policy.model.vlm_with_expert
    text = vlm.config.text_config
    assert vlm.num_vlm_layers == 16 and (text.hidden_size, text.num_attention_heads) == (960, 15)
    assert text.num_key_value_heads == 5 and vlm.config.vision_config.num_hidden_layers == 12

    batch = preprocessed_batch(policy, batch_size=1, frame_hw=FRAME_HW)
    adapter = SmolVLAAttention(policy, CAMERAS, "last")
    for autocast in (False, True):
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            with adapter.capturing(batch):
                policy.forward(batch)
            s = head_mean(adapter.attention())
        assert s.shape == (1, 2, 64) and s.dtype == torch.float32, autocast
        assert torch.allclose(s.sum(-1), torch.ones(1, 2), atol=1e-5), autocast

    # The marker test of test_backbone_smolvla at full size: 12 SigLIP layers of mixing still leave each
    # pixel's change largest on its own token. One batch of the frame and its marked copies.
    frame = torch.full((3, *FRAME_HW), 0.2)
    points = [(5, 7), (40, 100), (90, 60), (20, 125)]
    frames = [frame]
    for y, x in points:
        marked = frame.clone()
        marked[:, y, x] = torch.tensor([1.0, 0.0, 1.0])
        frames.append(marked)
    stack = torch.stack(frames)
    images, _ = policy.prepare_images({key: stack for key in CAMERAS})
    with torch.no_grad():
        emb = vlm.embed_image(images[0])  # [5, 64, 960]
    tokens = (emb[1:] - emb[:1]).norm(dim=-1).argmax(dim=-1).tolist()
    expected = []
    for y, x in points:
        heat = np.zeros((1, *FRAME_HW))
        heat[0, y, x] = 1.0
        expected.append(int(project(heat, FRAME_HW, 8, Geometry.pad_bottomright)[0].argmax()))
    assert tokens == expected


@pytest.mark.parametrize("mixed_precision", ["no", "bf16"])
def test_one_gaze_train_fit_step_with_the_kl_at_full_size(
    full_vlm, dataset, tmp_path, reset_accelerate, mixed_precision
):
    """fp32 and bf16 autocast (what `auto` is on CUDA)."""
    from gaze_train.config import FitConfig, PolicyConfig
    from gaze_train.trainer import fit

    root, sidecar = dataset
    cfg = FitConfig(
        dataset=str(root),
        gaze=str(sidecar),
        output=str(tmp_path / "run"),
        steps=1,
        batch_size=1,
        val_episodes=0,
        cache_frames=True,
        mixed_precision=mixed_precision,
        policy=PolicyConfig(backbone="smolvla", vlm=str(full_vlm), chunk=4, n_action_steps=4),
    )
    run = fit(cfg, progress=False)
    (line,) = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert line["kl"] > 0 and np.isfinite(line["loss"]) and 0 <= line["overlap"] <= 1


@pytest.mark.parametrize("amp", [False, True])
def test_one_lerobot_train_step_with_the_kl_at_full_size(full_vlm, dataset, tmp_path, amp):
    """The installed `lerobot-train`, SmolVLA's defaults but for one step at batch 1; `use_amp` is how
    lerobot-train runs SmolVLA in bf16 (autocast in the device's default type, bf16 on CPU)."""
    root, sidecar = dataset
    out = tmp_path / "out"
    command = [
        str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=gaze_smolvla",
        f"--policy.vlm_model_name={full_vlm}", "--policy.load_vlm_weights=false",
        "--policy.train_expert_only=false", f"--policy.gaze_sidecar={sidecar}", "--policy.gaze_lambda=0.1",
        f"--policy.use_amp={str(amp).lower()}", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--dataset.repo_id=local/full", f"--dataset.root={root}", "--dataset.video_backend=pyav",
        "--steps=1", "--batch_size=1", "--num_workers=0", "--log_freq=1", f"--output_dir={out}",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    run = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=3600)
    assert run.returncode == 0, run.stderr[-3000:]
    log = run.stdout + run.stderr
    kl = float(log.split("gaze_kl:")[-1].split()[0])
    assert np.isfinite(kl) and kl > 0
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
