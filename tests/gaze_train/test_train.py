"""gaze-train fit: data join, policy attention, KL objective, checkpoints, resume, overlap, CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from gaze_common.sidecar import GazeSidecar
from gaze_train.checkpoint import load_policy, load_run_config, resolve_checkpoint
from gaze_train.cli import app
from gaze_train.data import ItemSpec, StreamBatches, TrainSet, read_dataset
from gaze_train.errors import ConfigError, GazeMismatchError
from gaze_train.foveate import foveate
from gaze_train.kl import gaze_kl, topk_overlap
from gaze_train.model.policy import GazePolicy
from gaze_train.overlap import measure_overlap, select_episodes
from gaze_train.trainer import fit, item_spec
from tests.support.prep import annotate_fixations, redeclare_camera_size
from tests.support.train import TINY_GRID, tiny_fit, tiny_policy


def train_cli(*args, expect: int = 0):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == expect, f"exit {result.exit_code}\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture
def sidecar(tiny_dataset, tmp_path):
    return annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", str(TINY_GRID))


def metrics(run, split="train"):
    return [
        r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["split"] == split
    ]


# --- data ---------------------------------------------------------------------------------------------


def test_cached_items_equal_lerobot_items(tiny_dataset, sidecar):
    info = read_dataset(tiny_dataset)
    spec = ItemSpec(
        str(tiny_dataset),
        (1, 2),
        tuple(c.key for c in info.reader.cameras),
        chunk=6,
        image_size=16,
        grid=TINY_GRID,
        geometry="pad-center",
        gaze=str(sidecar),
    )
    streamed, cached = TrainSet(spec, info.reader), TrainSet(spec, info.reader, cache_frames=True)
    assert len(streamed) == len(cached) == 7 + 15
    for i in [0, 3, 6, 7, 20, 21]:  # episode starts and ends, where the action chunk is padded
        a, b = streamed[i], cached[i]
        assert a["index"] == b["index"] == 12 + i
        assert a["task"] == b["task"]
        assert torch.equal(a["action_is_pad"], b["action_is_pad"])
        assert torch.allclose(a["action"], b["action"])
        assert torch.equal(a["gaze"], b["gaze"]) and torch.equal(a["gaze_valid"], b["gaze_valid"])
        assert (a["images"] - b["images"]).abs().max() <= 0.5 / 255 + 1e-6  # uint8 cache of the canvas
    assert cached[6]["action_is_pad"].tolist() == [False, True, True, True, True, True]
    # gaze rows are the sidecar's rows for the item's global index, not a neighbour's
    rows, _ = GazeSidecar(sidecar).rows(list(range(12, 12 + 22)))
    for i in range(22):
        assert torch.equal(cached[i]["gaze"], torch.from_numpy(rows[i]))


def test_training_image_and_its_gaze_row_peak_at_the_same_place(tiny_dataset, sidecar):
    # the sidecar's grid and geometry (stretch): the image's brightest token is where the square is
    info = read_dataset(tiny_dataset)
    spec = ItemSpec(
        str(tiny_dataset),
        (0, 1, 2, 3),
        ("observation.images.front",),
        2,
        16,
        TINY_GRID,
        "stretch",
        str(sidecar),
    )
    items = TrainSet(spec, info.reader, cache_frames=True)
    hits = 0
    for i in range(len(items)):
        item = items[i]
        bright = torch.nn.functional.avg_pool2d(item["images"][0].mean(0)[None], 16 // TINY_GRID).flatten()
        hits += int(bright.argmax()) == int(item["gaze"][0].argmax())
    # the 8x8 square straddles a token edge in some frames; a join off by one frame misses most
    assert hits >= 0.8 * len(items), f"{hits}/{len(items)}"


def test_stream_batches_resume_and_shards():
    full = StreamBatches(10, 4, seed=3)
    stream = iter(full)
    first = [next(stream) for _ in range(8)]
    flat = [i for b in first for i in b]
    assert sorted(flat[:10]) == sorted(flat[10:20]) == list(range(10))  # whole epochs, no repeats
    resumed = iter(StreamBatches(10, 4, seed=3, start=5))
    assert [next(resumed) for _ in range(3)] == first[5:]
    rank0, rank1 = iter(StreamBatches(10, 4, 3, 0, stride=2)), iter(StreamBatches(10, 4, 3, 1, stride=2))
    assert [
        b
        for pair in zip(*(([next(rank0) for _ in range(4)]), [next(rank1) for _ in range(4)]), strict=True)
        for b in pair
    ] == first


# --- model and objective --------------------------------------------------------------------------------


def tiny_model(**changes) -> GazePolicy:
    torch.manual_seed(0)
    cfg = tiny_policy(cameras=["a", "b"], state_dim=3, action_dim=2, vocab=["pick", "cube"], **changes)
    return GazePolicy(cfg)


@pytest.mark.parametrize("layers", ["last", "mean"])
@pytest.mark.parametrize("heads", ["mean", "each"])
def test_kl_gradient_reaches_language_query_and_keys(layers, heads):
    model = tiny_model(attention_layers=layers)
    images, state = torch.rand(3, 2, 3, 16, 16), torch.randn(3, 3)
    _, attn = model.encode(images, state, ["pick cube", "pick", "cube cube"])
    assert attn.shape == (3, 2, 2, TINY_GRID * TINY_GRID)  # per head
    assert torch.allclose(attn.sum(-1), torch.ones(3, 2, 2), atol=1e-5)
    gaze = torch.softmax(torch.randn(3, 2, TINY_GRID * TINY_GRID), -1)
    gaze_kl(gaze, attn, torch.ones(3, 2, dtype=torch.bool), per_head=heads == "each").backward()
    d = model.cfg.dim
    for q in model.q_lang:
        assert q.weight.grad is not None and q.weight.grad.abs().sum() > 0
    for block in model.blocks if layers == "mean" else model.blocks[-1:]:
        assert block.qkv.weight.grad[d : 2 * d].abs().sum() > 0  # the key rows of the fused qkv
    # S does not depend on the action head or the readout values: the KL leaves them untouched
    assert all(p.grad is None for p in model.head.parameters())
    assert model.value.weight.grad is None


@pytest.mark.parametrize("layers", ["last", "mean"])
def test_self_attention_kl_reaches_the_blocks_own_queries_and_keys(layers):
    model = tiny_model(attention="self", attention_layers=layers)
    assert not hasattr(model, "q_lang") and not hasattr(model, "value")  # no readout in this form
    images, state = torch.rand(3, 2, 3, 16, 16), torch.randn(3, 3)
    tasks = ["pick cube", "pick", "cube cube"]
    _, attn = model.encode(images, state, tasks)
    assert attn.shape == (3, 2, 2, TINY_GRID * TINY_GRID)
    assert torch.allclose(attn.sum(-1), torch.ones(3, 2, 2), atol=1e-5)
    gaze = torch.softmax(torch.randn(3, 2, TINY_GRID * TINY_GRID), -1)
    gaze_kl(gaze, attn, torch.ones(3, 2, dtype=torch.bool)).backward()
    d, last = model.cfg.dim, model.blocks[-1]
    g = last.qkv.weight.grad
    assert g[:d].abs().sum() > 0 and g[d : 2 * d].abs().sum() > 0  # the final block's queries and keys
    assert g[2 * d :].abs().sum() == 0  # not its values: S is its attention pattern, not what it mixes
    assert all(p.grad is None for p in [*last.proj.parameters(), *last.mlp.parameters()])
    assert all(p.grad is None for p in model.head.parameters())
    # S is the block's real attention: its softmax over all tokens, restricted to a view, renormalised
    model.zero_grad()
    with torch.no_grad():
        captured = {}
        last.register_forward_hook(lambda m, inp, out: captured.update(q=out[2], k=out[3]))
        _, attn = model.encode(images, state, tasks)
        lang, keep = model.language(tasks)
        n_lang = lang.shape[1]
        q, k = captured["q"], captured["k"]
        full = torch.softmax(q @ k.transpose(-2, -1) / q.shape[-1] ** 0.5, -1)  # [B, H, T, T]
        n = TINY_GRID * TINY_GRID
        view1 = full[:, :, :n_lang, n_lang + 1 + n : n_lang + 1 + 2 * n]  # language rows -> view 1
        view1 = view1 / view1.sum(-1, keepdim=True)
        w = keep.float()[:, None, :, None]
        expected = (view1 * w).sum(2) / w.sum(2)
    if layers == "last":
        assert torch.allclose(attn[:, 1], expected, atol=1e-5)


@pytest.mark.parametrize("attention", ["readout", "self"])
def test_attention_drives_the_action_pathway(attention):
    """Changing S alone changes the actions: S is not a side branch."""
    model = tiny_model(attention=attention).eval()
    images, state = torch.rand(2, 2, 3, 16, 16), torch.randn(2, 3)
    before, attn_before = model.predict_chunk(images, state, ["pick cube"] * 2)
    with torch.no_grad():
        if attention == "readout":
            model.q_lang[0].weight.mul_(-5.0)
        else:  # the final block's query rows
            model.blocks[-1].qkv.weight[: model.cfg.dim].mul_(-5.0)
    after, attn_after = model.predict_chunk(images, state, ["pick cube"] * 2)
    assert not torch.allclose(attn_before, attn_after)
    assert not torch.allclose(before, after)


def test_kl_masks_invalid_views_and_is_zero_at_the_target():
    g = torch.softmax(torch.randn(2, 2, 9), -1)
    valid = torch.tensor([[True, False], [True, True]])
    assert gaze_kl(g, g, valid).item() == pytest.approx(0.0, abs=1e-6)
    other = torch.softmax(torch.randn(2, 2, 9), -1)
    mixed = other.clone()
    mixed[0, 1] = torch.softmax(torch.randn(9) * 10, -1)  # a wild attention on the invalid view
    assert gaze_kl(g, other, valid).item() > 0
    assert gaze_kl(g, mixed, valid).item() == pytest.approx(gaze_kl(g, other, valid).item(), rel=1e-6)
    assert gaze_kl(g, other, torch.zeros(2, 2, dtype=torch.bool)).item() == 0.0


def test_topk_overlap_hand_computed():
    attn = torch.tensor([0.5, 0.3, 0.1, 0.1])
    gaze = torch.tensor([0.0, 0.6, 0.4, 0.0])
    assert topk_overlap(attn, gaze, k=1).item() == pytest.approx(0.0)
    assert topk_overlap(attn, gaze, k=2).item() == pytest.approx(0.6)
    assert topk_overlap(attn, torch.full((4,), 0.25), k=2).item() == pytest.approx(0.5)
    # k=3: tokens 2 and 3 tie for the last slot and share it: 0.6 + 0.5 * (0.4 + 0.0)
    assert topk_overlap(attn, gaze, k=3).item() == pytest.approx(0.8)


def test_flat_attention_is_not_attention_on_the_top_left():
    gaze = torch.zeros(2, 16)
    gaze[0, 0] = 1.0  # all gaze on the top-left token
    gaze[1, 15] = 1.0  # all gaze on the bottom-right token
    flat = torch.full((2, 16), 1 / 16)
    # plain topk would give 1.0 and 0.0: ties went to the lowest (top-left) indices
    assert torch.allclose(topk_overlap(flat, gaze, k=4), torch.full((2,), 4 / 16))


def test_foveate_keeps_the_gaze_peak_sharp():
    images = torch.zeros(1, 2, 3, 32, 32)
    images[..., ::2, :] = 1.0  # stripes: blurring moves every pixel toward 0.5
    gaze = torch.zeros(1, 2, 16)
    gaze[0, :, 0] = 1.0  # peak in the top-left patch
    out = foveate(images, gaze, torch.tensor([[True, False]]), grid=4, sigma=0.1)
    assert torch.allclose(out[0, 0, :, 2:4, 2:4], images[0, 0, :, 2:4, 2:4], atol=0.1)
    assert (out[0, 0, :, 24:28, 24:28] - 0.5).abs().max() < 0.2
    assert torch.equal(out[0, 1], images[0, 1])  # no valid gaze: left as it is


def test_foveate_keeps_a_view_with_flat_gaze_sharp():
    images = torch.rand(1, 2, 3, 32, 32)
    gaze = torch.full((1, 2, 16), 1 / 16)  # uniform: no peak (argmax would say the top-left patch)
    gaze[0, 1] = torch.tensor([0.0, 0.0] + [1 / 14] * 14)  # flat on the tokens that see the frame
    out = foveate(images, gaze, torch.tensor([[True, True]]), grid=4, sigma=0.1)
    assert torch.equal(out, images)
    gaze[0, 0, 5] += 0.1  # a real peak is foveated
    assert not torch.equal(
        foveate(images, gaze, torch.tensor([[True, True]]), grid=4, sigma=0.1)[0, 0], images[0, 0]
    )


@pytest.mark.parametrize("head", ["l1", "flow"])
def test_select_action_needs_no_gaze(tiny_dataset, sidecar, tmp_path, head):
    run = fit(
        tiny_fit(tiny_dataset, tmp_path / "run", str(sidecar), steps=4, policy={"action_head": head}),
        progress=False,
    )
    shutil.rmtree(sidecar)
    policy = load_policy(run)
    obs = {
        "observation.images.front": np.random.randint(0, 255, (48, 64, 3), np.uint8),
        "observation.images.wrist": np.random.randint(0, 255, (32, 32, 3), np.uint8),
        "observation.state": np.zeros(2, np.float32),
        "task": "a paraphrase with unknown words",
    }
    policy.reset()
    first = policy.select_action(obs)
    assert first.shape == (2,) and np.isfinite(first).all()
    assert len(policy._queue) == policy.cfg.n_action_steps - 1
    assert policy.last_attention.shape == (2, TINY_GRID * TINY_GRID)


# --- training ---------------------------------------------------------------------------------------------


def test_tiny_policy_overfits_tiny_dataset(tiny_dataset, tmp_path):
    # Two episodes (19 frames) to memorise. The fixture's state is constant, so the actions can only be
    # read from the images: a policy blind to them cannot go below ~0.85 (the per-task median's L1).
    cfg = tiny_fit(tiny_dataset, tmp_path / "run", steps=150, warmup_steps=10)
    cfg.train_episodes_list, cfg.val_episodes_list = [0, 1], []
    run = fit(cfg, progress=False)
    losses = [m["action_loss"] for m in metrics(run)]
    assert losses[-1] < 0.5 * losses[0], losses
    # the fit comes from the images: another frame's images make the same policy's loss much worse
    policy = load_policy(run)
    cfg = load_run_config(run)
    items = TrainSet(item_spec(cfg, cfg.train_episodes_list), read_dataset(tiny_dataset).reader, True)
    batch = torch.utils.data.default_collate([items[i] for i in range(len(items))])
    with torch.no_grad():
        args = (batch["state"], batch["task"], batch["action"], batch["action_is_pad"])
        own = policy(batch["images"], *args)[0].item()
        other = policy(batch["images"].roll(7, dims=0), *args)[0].item()
    assert own < 0.5 * other and own < 0.4, (own, other)
    assert (run / "checkpoints" / "last").read_text().strip() == "step-000150"
    assert list((run / "logs").rglob("events.out.tfevents.*"))  # TensorBoard


@pytest.mark.parametrize(("attention", "kl_heads"), [("readout", "mean"), ("self", "each")])
def test_gaze_kl_raises_topk_overlap(tiny_dataset, sidecar, tmp_path, attention, kl_heads):
    overlaps = {}
    for lam in (0.0, 1.0):
        cfg = tiny_fit(
            tiny_dataset,
            tmp_path / f"run-{lam}",
            str(sidecar),
            lambda_=lam,
            steps=60,
            kl_heads=kl_heads,
            policy={"attention": attention},
        )
        run = fit(cfg, progress=False)
        overlaps[lam] = measure_overlap(run, tiny_dataset, sidecar, k=2, episodes="val").mean
        logged = metrics(run)
        assert {"kl", "overlap", "action_loss"} <= set(logged[-1])
        assert metrics(run, "val")  # held-out episode metrics
    # held-out episode; chance level for k=2 of 16 tokens is 0.125; the KL pulls the top-2 attention
    # onto the square
    assert overlaps[1.0] > 0.6 and overlaps[1.0] > overlaps[0.0] + 0.4, overlaps


def test_resume_continues_exactly(tiny_dataset, sidecar, tmp_path):
    common = dict(steps=12, save_every=6, policy={"action_head": "flow"}, lambda_=0.5)
    whole = fit(tiny_fit(tiny_dataset, tmp_path / "whole", str(sidecar), **common), progress=False)
    parted = tmp_path / "parted"
    fit(tiny_fit(tiny_dataset, parted, str(sidecar), **common), progress=False, stop_after=6)
    assert resolve_checkpoint(parted).name == "step-000006"
    fit(tiny_fit(tiny_dataset, parted, str(sidecar), **common), resume=True, progress=False)
    a = load_file(resolve_checkpoint(whole) / "model.safetensors")
    b = load_file(resolve_checkpoint(parted) / "model.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_mismatched_sidecar_is_refused(tiny_dataset, sidecar, tmp_path):
    with pytest.raises(GazeMismatchError, match="--patch-grid 8"):
        fit(
            tiny_fit(tiny_dataset, tmp_path / "r1", str(sidecar), policy={"grid": 8, "patch_px": 2}),
            progress=False,
        )
    with pytest.raises(GazeMismatchError, match="geometry"):
        fit(
            tiny_fit(tiny_dataset, tmp_path / "r2", str(sidecar), policy={"geometry": "pad-center"}),
            progress=False,
        )
    redeclare_camera_size(tiny_dataset)
    result = train_cli(
        "fit", tiny_dataset, "--gaze", sidecar, "--grid", TINY_GRID, "--output", tmp_path / "r3", expect=2
    )
    assert "sidecar does not match the dataset: cameras or frame sizes differ" in result.stderr
    assert not (tmp_path / "r3").exists()


def test_overlap_split_of_the_run_is_refused_on_another_dataset(tiny_dataset, tmp_path):
    cfg = tiny_fit(tmp_path / "recorded-elsewhere", tmp_path / "run", val_episodes_list=[1])
    with pytest.raises(ConfigError, match="the run's split of"):
        select_episodes("val", [0, 1, 2, 3], cfg, tiny_dataset)
    assert select_episodes("all", [0, 1, 2, 3], cfg, tiny_dataset) == [0, 1, 2, 3]
    same = tiny_fit(tiny_dataset, tmp_path / "run", val_episodes_list=[1])
    assert select_episodes("val", [0, 1, 2, 3], same, tiny_dataset) == [1]


def test_uniform_gaze_and_foveate_variants_train(tiny_dataset, sidecar, tmp_path):
    run = fit(tiny_fit(tiny_dataset, tmp_path / "u", "uniform", steps=5, log_every=1), progress=False)
    logged = metrics(run)
    assert logged[-1]["lambda"] == pytest.approx(0.1)
    # G is uniform on the 16 tokens: the top-10 overlap is 10/16 whatever the attention
    assert all(m["overlap"] == pytest.approx(10 / 16, abs=1e-5) for m in logged)
    run = fit(
        tiny_fit(tiny_dataset, tmp_path / "f", str(sidecar), steps=5, foveate=True, log_every=1),
        progress=False,
    )
    assert metrics(run)[-1]["lambda"] == 0.0
    with pytest.raises(ConfigError, match="--foveate needs gaze"):
        fit(tiny_fit(tiny_dataset, tmp_path / "n", "none", foveate=True), progress=False)
    with pytest.raises(ConfigError, match="no peak"):
        fit(tiny_fit(tiny_dataset, tmp_path / "n", "uniform", foveate=True), progress=False)


def test_minilm_language_is_frozen_and_not_saved():
    model = tiny_model(language="minilm")
    _, attn = model.encode(torch.rand(2, 2, 3, 16, 16), torch.randn(2, 3), ["pick up the cube", "grab it"])
    assert attn.shape == (2, 2, 2, TINY_GRID * TINY_GRID)  # per head
    assert not any(k.startswith("language._encoder") for k in model.state_dict())
    assert {k for k in model.state_dict() if k.startswith("language.")} == {
        "language.proj.weight",
        "language.proj.bias",
    }


def test_resnet_trunk_loads_local_weights_and_keeps_the_grid(tmp_path):
    import torchvision

    weights = tmp_path / "resnet18.pt"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), weights)
    model = tiny_model(vision="resnet18", vision_weights=str(weights), patch_px=16)  # 64 px -> layer3 is 4x4
    _, attn = model.encode(torch.rand(2, 2, 3, 64, 64), torch.randn(2, 3), ["pick", "cube"])
    assert attn.shape == (2, 2, 2, TINY_GRID * TINY_GRID)  # per head
    with pytest.raises(ConfigError, match=r"missing\.pt: no such file \(a ResNet-18 state dict"):
        tiny_model(vision="resnet18", vision_weights=str(tmp_path / "missing.pt"))


@pytest.mark.slow
def test_spawned_loader_workers_train_like_the_main_process(tiny_dataset, tmp_path):
    """Streaming items through 2 spawned DataLoader workers gives the same run as reading in-process."""
    runs = [
        fit(
            tiny_fit(tiny_dataset, tmp_path / f"w{n}", steps=3, cache_frames=False, num_workers=n),
            progress=False,
        )
        for n in (0, 2)
    ]
    a, b = (load_file(resolve_checkpoint(r) / "model.safetensors") for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_help_texts_keep_their_defaults():
    """Rich reads `[...]` in help text as markup and drops it; defaults are written in parentheses."""
    from gaze_prep.cli import app as prep_app

    def shown(cli, command):  # CliRunner wraps help at 80 columns: compare with the lines joined
        return " ".join(CliRunner().invoke(cli, [command, "--help"]).stdout.split())

    assert "(default: runs/DATASET-GAZE)" in shown(app, "fit")
    assert "(LIBERO: 0 = init state 0; robosuite: 100000)" in shown(app, "eval")
    assert "(default: DATASET/gaze/NAME)" in shown(prep_app, "annotate")


def test_minilm_run_reloads_and_reads_new_instructions(tiny_dataset, tmp_path):
    run = fit(
        tiny_fit(tiny_dataset, tmp_path / "run", steps=2, policy={"language": "minilm"}), progress=False
    )
    policy = load_policy(run)
    obs = {
        "observation.images.front": np.zeros((48, 64, 3), np.uint8),
        "observation.images.wrist": np.zeros((32, 32, 3), np.uint8),
        "observation.state": np.zeros(2, np.float32),
    }
    a = policy.predict_chunk(torch.zeros(1, 2, 3, 16, 16), torch.zeros(1, 2), ["move the square (0)"])[0]
    b = policy.predict_chunk(torch.zeros(1, 2, 3, 16, 16), torch.zeros(1, 2), ["slide the block away"])[0]
    assert not torch.allclose(a, b)  # a sentence encoder: unseen words still mean something
    assert np.isfinite(policy.select_action({**obs, "task": "slide the block away"})).all()


@pytest.mark.slow
def test_torchrun_two_cpu_processes_share_one_run(tiny_dataset, tmp_path):
    """DDP over gloo: both processes train, one writes config, metrics and checkpoints."""
    import os
    import subprocess
    import sys

    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "-m",
        "gaze_train.cli",
        "fit",
        str(tiny_dataset),
        "--output",
        str(out),
        "--steps",
        "4",
        "--batch-size",
        "4",
        "--grid",
        "4",
        "--cache-frames",
        "--no-progress",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count(f"run: {out}") == 2  # both ranks finished
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["split"], r["step"]) for r in rows] == [("train", 4), ("val", 4)]  # one writer
    assert resolve_checkpoint(out).name == "step-000004"


def test_missing_video_is_one_line_before_anything_is_written(tiny_dataset, tmp_path):
    video = next((tiny_dataset / "videos" / "observation.images.wrist").rglob("*.mp4"))
    video.unlink()
    result = train_cli("fit", tiny_dataset, "--grid", TINY_GRID, "--output", tmp_path / "run", expect=2)
    assert result.stderr.strip().splitlines() == [
        f"error: episode 0: video file {video.relative_to(tiny_dataset)} is missing"
    ]
    assert not (tmp_path / "run").exists()
