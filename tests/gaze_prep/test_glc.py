"""GLC: the full architecture's keys, strict checkpoint loading, attention equivalences, dense inference,
the source end to end and fine-tuning on CPU (small config)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.errors import SourceConfigError
from gaze_prep.settings import GLCPrecision
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources.glc.checkpoint import config_from_state_dict, load_glc, save_glc, save_official_format
from gaze_prep.sources.glc.dense import clip_plan, crop_geometry, crop_to_frame, dense_gaze, sample_step
from gaze_prep.sources.glc.finetune import glc_kl_loss, labels_to_crop
from gaze_prep.sources.glc.model import GLC, GLCConfig, glc_attention, heatmaps_from_logits
from gaze_prep.sources.glc.precision import autocast, for_precision
from tests.support.datasets import TINY_LENGTHS
from tests.support.glc import filled_glc, reference_glc
from tests.support.prep import annotate_fixations, arrays, cli


@pytest.fixture(scope="module")
def full_state():
    return GLC().state_dict()


@pytest.fixture
def small_model():
    torch.manual_seed(0)
    return GLC(GLCConfig.small()).eval()


@pytest.fixture
def small_weights(tmp_path, small_model):
    """The small model saved as a checkpoint file, as a user would pass it to --checkpoint."""
    weights = tmp_path / "glc-small.safetensors"
    save_glc(small_model, weights)
    return weights


def annotate_glc(dataset, weights, *extra):
    """`gaze-prep annotate DATASET --source glc --checkpoint WEIGHTS ...` without a progress bar."""
    return cli("annotate", dataset, "--source", "glc", "--checkpoint", weights, "--no-progress", *extra)


def test_full_model_has_the_released_keys_and_size(full_state):
    assert len(full_state) == 447
    params = sum(
        v.numel()
        for k, v in full_state.items()
        if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))
    )
    assert params == 70_181_857
    shapes = {k: tuple(v.shape) for k, v in full_state.items()}
    # Attention runs at the block's input width (GLC's MultiScaleAttention): block 0 is 96 -> 192 with
    # qkv at 96. (Issue 3 quotes (576, 96) here; only (288, 96) adds up to 70,181,857 parameters.)
    assert shapes["blocks.0.attn.qkv.weight"] == (288, 96)
    assert shapes["blocks.0.mlp.fc2.weight"] == (192, 384) and shapes["blocks.0.proj.weight"] == (192, 96)
    assert shapes["global_embed.linear.weight"] == (96, 24576)
    assert shapes["decode_block1.attn.qkv.weight"] == (4608, 1536)
    assert shapes["blocks.5.attn.pool_k.weight"] == (96, 1, 3, 3, 3)  # head_dim 96 in the encoder
    assert shapes["pos_embed_spatial"] == (1, 4096, 96) and shapes["pos_embed_temporal"] == (1, 4, 96)
    assert shapes["decode_block4.attn.upsample_q.weight"] == (96, 1, 3, 3, 3)
    assert shapes["classifier.weight"] == (1, 96, 1, 1, 1)
    assert [i for i in range(16) if f"blocks.{i}.attn.pool_q.weight" in shapes] == [1, 3, 14]
    assert "global_fuse.attn.pool_q.weight" in shapes and "global_fuse.proj.weight" not in shapes
    assert config_from_state_dict(full_state) == GLCConfig()


def test_official_checkpoint_round_trips(tmp_path, small_model):
    path = tmp_path / "checkpoint_epoch_00005.pyth"
    save_official_format(small_model, path, epoch=5)
    blob = torch.load(path, weights_only=True)
    blob["model_state"] = {f"module.{k}": v for k, v in blob["model_state"].items()}  # DDP-saved file
    torch.save(blob, path)
    loaded = load_glc(path)  # architecture read back from the shapes
    assert loaded.config == small_model.config and not loaded.training
    x = torch.randn(1, 3, 8, 64, 64)
    with torch.inference_mode():
        assert torch.equal(loaded(x), small_model(x))
    st = tmp_path / "w.safetensors"
    save_glc(small_model, st)
    with torch.inference_mode():
        assert torch.equal(load_glc(st)(x), small_model(x))


def test_mismatched_checkpoint_is_refused_with_the_keys(tmp_path, small_model):
    state = small_model.state_dict()
    del state["blocks.2.mlp.fc1.bias"]
    state["classifier.weight"] = torch.zeros(2, 16, 1, 1, 1)
    torch.save({"model_state": state}, tmp_path / "bad.pyth")
    with pytest.raises(SourceConfigError) as err:
        load_glc(tmp_path / "bad.pyth", config=GLCConfig.small())
    message = str(err.value)
    assert "1 missing: blocks.2.mlp.fc1.bias" in message
    assert "classifier.weight (2, 16, 1, 1, 1) != (1, 16, 1, 1, 1)" in message


def test_pickled_code_is_not_loaded(tmp_path):
    torch.save({"model_state": {"x": torch.zeros(1)}, "hook": GLCConfig}, tmp_path / "evil.pyth")
    with pytest.raises(SourceConfigError, match="holds more than tensors and plain containers") as refused:
        load_glc(tmp_path / "evil.pyth")
    assert "weights_only=False" not in str(refused.value)  # torch's advice to load it anyway is not passed on


def test_glc_attention_equals_the_masked_softmax():
    torch.manual_seed(1)
    q, k, v = (torch.randn(2, 3, 9, 8) for _ in range(3))
    logits = q @ k.transpose(-2, -1) * 8**-0.5
    allowed = torch.eye(9, dtype=torch.bool)
    allowed[1:, 0] = True  # local tokens also see the global token; the global token only itself
    explicit = torch.softmax(logits - (~allowed) * 1e8, dim=-1) @ v  # GLC's own masking by offsets
    assert torch.allclose(glc_attention(q, k, v), explicit, atol=1e-6)


def test_fused_attention_equals_the_explicit_form():
    torch.manual_seed(2)
    q, k, v = torch.randn(2, 4, 17, 96), torch.randn(2, 4, 5, 96), torch.randn(2, 4, 5, 96)
    explicit = torch.softmax(q @ k.transpose(-2, -1) / 96**0.5, dim=-1) @ v
    assert torch.allclose(F.scaled_dot_product_attention(q, k, v), explicit, atol=1e-5)


def test_network_equals_the_b8d8fd8_network_in_inference_and_training():
    """The channels-last, one-conv-per-stride network against the frozen one on the same filled weights:
    every block kind (pooled q, upsampled q, GLC block, several heads) runs in the small config."""
    model = filled_glc(GLCConfig.small())
    reference = reference_glc(model)
    x = torch.randn(3, 3, 8, 64, 64, generator=torch.Generator().manual_seed(4))
    with torch.inference_mode():
        assert (model(x) - reference(x)).abs().max() <= 1e-5
    model.train(), reference.train()  # finetune-glc trains the same code: gradients must agree too
    model(x).square().mean().backward()
    reference(x).square().mean().backward()
    grads = dict(model.named_parameters())
    scale = max(p.grad.abs().max() for p in reference.parameters())
    assert all((grads[k].grad - p.grad).abs().max() <= 1e-4 * scale for k, p in reference.named_parameters())


def test_cpu_micro_batches_give_the_whole_batch_output():
    """The CPU runs a batch in micro-batches of clips (GLC.cpu_micro_batch; 0: the whole batch in one
    pass); the logits must not change."""
    model = filled_glc(GLCConfig.small()).eval()
    x = torch.randn(3, 3, 8, 64, 64, generator=torch.Generator().manual_seed(5))
    passes: list[int] = []  # clips per pass of the network
    whole = model._forward
    model._forward = lambda part: passes.append(len(part)) or whole(part)  # type: ignore[method-assign]
    with torch.inference_mode():
        outputs = {}
        for micro in (0, 1, 2, 3):
            model.cpu_micro_batch = micro
            outputs[micro] = model(x)
    assert passes == [3, 1, 1, 1, 2, 1, 3]  # the batch really was split
    assert all((outputs[m] - outputs[3]).abs().max() <= 1e-5 for m in (1, 2))
    assert torch.equal(outputs[0], outputs[3])
    assert outputs[3].shape == (3, 1, 8, 16, 16)


def precision_maps(model: GLC, x: torch.Tensor, precision: GLCPrecision) -> torch.Tensor:
    with torch.inference_mode(), autocast(x.device, precision):
        return heatmaps_from_logits(for_precision(model, precision)(x)).flatten(2)


@pytest.mark.parametrize(("precision", "max_kl"), [(GLCPrecision.bf16, 1e-5), (GLCPrecision.int8, 1e-4)])
def test_reduced_precision_stays_close_to_fp32(precision, max_kl):
    """Bounds a few times what the small filled network shows (bf16 ~1e-6 nats, int8 ~2e-5): a wrong
    quantisation (every linear layer's scale off, say) lands orders of magnitude above them."""
    model = filled_glc(GLCConfig.small())
    x = torch.randn(4, 3, 8, 64, 64, generator=torch.Generator().manual_seed(3))
    ref, maps = precision_maps(model, x, GLCPrecision.fp32), precision_maps(model, x, precision)
    kl = (ref * (ref.log() - maps.log())).sum(-1)
    assert 0 < kl.max() < max_kl  # not fp32 under another name, and close to it
    if precision is GLCPrecision.int8:  # the linear layers really are quantised, the original untouched
        quantized = for_precision(model, precision)
        assert type(quantized.blocks[0].attn.qkv).__module__.startswith("torch.ao.nn.quantized")
        assert type(model.blocks[0].attn.qkv) is torch.nn.Linear


@pytest.mark.parametrize(("n", "step", "passes"), [(23, 3, 1), (64, 8, 1), (5, 8, 1), (100, 3, 2), (1, 1, 1)])
def test_dense_tiling_covers_every_frame_once_per_pass(n, step, passes):
    plan = clip_plan(n, step, 8, passes)
    inside = plan[(plan >= 0) & (plan < n)]
    assert np.array_equal(np.bincount(inside, minlength=n), np.full(n, passes))
    if passes == 1:  # about n / 8 clips: each forward pass yields 8 maps
        assert -(-n // 8) <= len(plan) <= -(-n // (8 * step)) * step
    assert ((plan >= 0) & (plan < n)).any(axis=1).all()  # no clip of padding only
    assert (np.diff(plan, axis=1) == step).all()


@pytest.mark.parametrize("fps", [5, 10, 15, 20, 24, 25, 30, 50, 60])
def test_clip_stride_follows_the_official_linspace_rule(fps):
    # PySlowFast / GLC: a clip of 8 * 8 / 30 * fps frames, sampled at torch.linspace(start, end, 8).long()
    clip_size = 8 * 8 / 30 * fps
    official = torch.linspace(0, clip_size - 1, 8).long().numpy()
    step = sample_step(fps, 64 / 30, 8)
    assert step == round(float(official[-1] - official[0]) / 7)
    first = clip_plan(1000, step, 8)[0]
    # a non-integer official stride is rounded: each sample within half a frame per step of the official
    assert np.abs(first - official).max() <= 0.5 * 7 + 1
    if fps == 30:  # the official clip exactly: a stride of 9, not 8
        assert step == 9 and np.array_equal(first, official)
        assert np.array_equal(official, [0, 9, 18, 27, 36, 45, 54, 63])


def test_crop_geometry_and_its_inverse():
    assert crop_geometry((480, 640), 256) == ((256, 341), (0, 43))
    maps = np.full((1, 64, 64), 1 / 4096, np.float32)
    full = crop_to_frame(maps, (480, 640), 256)
    assert full.shape == (1, 64, 85) and full.sum() == pytest.approx(1.0, rel=1e-5)
    assert full[0, :, :10].sum() == 0 and full[0, :, -10:].sum() == 0  # GLC never saw the sides
    labels, ok = labels_to_crop(np.full((1, 32, 32), 1 / 1024, np.float32), (480, 640), 256, 64)
    assert ok.all() and np.allclose(labels, 1 / 4096, rtol=1e-4)  # uniform stays uniform inside the crop


def test_dense_inference_matches_single_clips(small_model):
    rng = np.random.default_rng(0)
    n, step = 21, 2
    video = rng.integers(0, 255, (n, 48, 64, 3), dtype=np.uint8)
    batches = (video[i : i + 5] for i in range(0, n, 5))
    maps = dense_gaze(small_model, batches, n, step, batch_size=3)
    assert maps.shape == (n, 16, 16) and np.allclose(maps.sum(axis=(1, 2)), 1, atol=1e-5)
    # frame 13 sits in the clip starting at 16*0 + phase 1 (frames 1, 3, ..., 15), position 6
    from gaze_prep.sources.glc.dense import MEAN, STD, preprocess
    from gaze_prep.sources.glc.model import heatmaps_from_logits

    clip = preprocess(video[1:16:2], 64).float().permute(1, 0, 2, 3)[None]
    with torch.inference_mode():
        direct = heatmaps_from_logits(small_model((clip - MEAN * 255) / (STD * 255)))[0, 6].numpy()
    assert np.allclose(maps[13], direct, atol=1e-5)


def test_every_frame_is_decoded_once_across_overlapping_clips(small_model):
    """Clips 2 frames apart overlap (a stride of 2 over 8 frames): each decoded batch is read once and
    kept while a pending clip needs it."""
    rng = np.random.default_rng(1)
    n = 37
    video = rng.integers(0, 255, (n, 48, 64, 3), dtype=np.uint8)
    served: list[int] = []

    def batches():
        for i in range(0, n, 4):
            served.extend(range(i, min(i + 4, n)))
            yield video[i : i + 4]

    maps = dense_gaze(small_model, batches(), n, 2, batch_size=3)
    assert served == list(range(n)) and maps.shape == (n, 16, 16)


def test_glc_source_end_to_end(tiny_dataset, small_weights):
    annotate_glc(tiny_dataset, small_weights, "--patch-grid", "8")
    out = tiny_dataset / "gaze" / "glc"
    assert validate(out, LeRobotReader.open(tiny_dataset).fingerprint()) == []
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"]["inputs"]["checkpoint"].startswith("sha256:")
    assert "device" not in manifest["source"]["config"]  # runtime settings do not change results
    patches = arrays(out)["patches"]
    assert patches.shape == (sum(TINY_LENGTHS), 2, 64)
    # GLC sees the 64x48 front camera's middle 48x48 (frame x 8.3 .. 55.7): the outer token columns
    # (x 0..8, 56..64) get almost nothing; what they get is the map's 3-pixel cells straddling the edge.
    front = patches[:, 0].reshape(-1, 8, 8).sum(axis=1)
    assert (front[:, 0] < 0.1 * front[:, 3]).all() and (front[:, -1] < 0.2 * front[:, 3]).all()
    line = cli("annotate", tiny_dataset, "--source", "glc", "--name", "x", expect=2).stderr
    assert "needs weights: --checkpoint" in line


def test_annotate_glc_with_int8_precision(tiny_dataset, small_weights):
    annotate_glc(tiny_dataset, small_weights, "--patch-grid", "8", "--name", "fp32")
    annotate_glc(tiny_dataset, small_weights, "--patch-grid", "8", "--name", "int8", "--precision", "int8")
    out = tiny_dataset / "gaze" / "int8"
    assert validate(out, LeRobotReader.open(tiny_dataset).fingerprint()) == []
    assert json.loads((out / "manifest.json").read_text())["source"]["config"]["precision"] == "int8"
    fp32, int8 = arrays(tiny_dataset / "gaze" / "fp32")["patches"], arrays(out)["patches"]
    assert not np.array_equal(fp32, int8) and np.allclose(fp32, int8, atol=1e-3)
    line = cli(
        "annotate", tiny_dataset, "--source", "glc", "--checkpoint", small_weights,
        "--precision", "int8", "--device", "cuda", "--name", "x", expect=2,
    ).stderr  # fmt: skip
    assert "int8 runs on the CPU only" in line
    # the default is auto, and the manifest records what it resolved to on this device
    assert (
        json.loads((tiny_dataset / "gaze" / "fp32" / "manifest.json").read_text())["source"]["config"][
            "precision"
        ]
        == "fp32"
    )


def test_auto_precision_is_bf16_on_cuda_and_fp32_on_the_cpu():
    from gaze_prep.sources.glc.source import check_precision

    assert check_precision("auto", "cuda:1") is GLCPrecision.bf16
    assert check_precision("auto", "cpu") is GLCPrecision.fp32
    assert check_precision("fp32", "cuda") is GLCPrecision.fp32


def test_glc_loss_is_the_normalised_kl():
    logits = torch.zeros(1, 1, 2, 4, 4)  # uniform prediction
    target = torch.zeros(1, 2, 4, 4)
    target[..., 0, 0] = 1.0
    valid = torch.tensor([[1.0, 0.0]])
    # KL(uniform || one-hot) = sum p log p - sum p log q = -log 16 - (15/16 log 1e-10 + 1/16 log 1)
    expected = (-np.log(16) - 15 / 16 * np.log(1e-10)) / (2 * np.log(16))
    assert float(glc_kl_loss(logits, target, valid)) == pytest.approx(expected, rel=1e-5)
    assert float(glc_kl_loss(logits, torch.full_like(target, 1 / 16), valid)) == pytest.approx(0, abs=1e-6)


@pytest.mark.slow
def test_finetune_learns_and_resumes_exactly(tiny_dataset, tmp_path):
    labels = annotate_fixations(tiny_dataset, tmp_path, "--heatmap-size", "32")
    common = [
        "finetune-glc",
        tiny_dataset,
        "--labels",
        labels,
        "--config",
        "small",
        "--steps",
        "12",
        "--batch-size",
        "4",
        "--lr",
        "2e-3",
        "--save-every",
        "6",
        "--no-progress",
    ]
    full = cli(*common, "--out", tmp_path / "full.safetensors").stdout
    first, last = (float(v) for v in full.split("loss ")[1].split(";")[0].split(" -> "))
    assert last < 0.7 * first, full
    # stopped after 6 of 12 steps (what a killed run leaves at its last checkpoint), then resumed
    cli(*common, "--stop-after", "6", "--out", tmp_path / "half.safetensors")
    state = torch.load(tmp_path / "half.safetensors.state.pt", weights_only=True)
    assert state["step"] == 6
    resumed = cli(*common, "--out", tmp_path / "half.safetensors", "--resume").stdout
    assert "trained 6 steps" in resumed
    a = load_glc(tmp_path / "full.safetensors").state_dict()
    b = load_glc(tmp_path / "half.safetensors").state_dict()
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-6) for k in a)


def test_batching_across_episodes_and_cameras_changes_nothing(tiny_dataset, small_weights):
    annotate_glc(tiny_dataset, small_weights, "-o", "batch_size=5", "--name", "one", "-o", "episode_batch=1")
    annotate_glc(tiny_dataset, small_weights, "-o", "batch_size=5", "--name", "all", "-o", "episode_batch=4")
    one, together = arrays(tiny_dataset / "gaze" / "one"), arrays(tiny_dataset / "gaze" / "all")
    assert np.allclose(one["patches"], together["patches"], atol=1e-6)
    manifests = [
        json.loads((tiny_dataset / "gaze" / n / "manifest.json").read_text())["source"]
        for n in ("one", "all")
    ]
    assert manifests[0] == manifests[1]  # a speed setting, not part of what the sidecar is


def test_a_bad_episode_in_a_batch_fails_alone(lingzu, small_weights):
    from gaze_common.sidecar import GazeSidecar

    (lingzu / "videos/image/chunk-000/file-004.mp4").write_bytes(b"\x00garbage" * 1000)  # episode 2
    annotate_glc(lingzu, small_weights, "-o", "episode_batch=5", "-o", "batch_size=16", "--skip-errors")
    statuses = [e["status"] for e in GazeSidecar(lingzu / "gaze" / "glc").episodes().to_pylist()]
    assert statuses == ["ok", "ok", "failed", "ok", "ok"]
