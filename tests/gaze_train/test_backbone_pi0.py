"""The Pi0 / Pi0.5 gaze adapter on lerobot's own PI0Policy / PI05Policy (tiny offline build, CPU)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from gaze_common.patches import Geometry, project
from gaze_train.backbone_registry import kl_fix
from gaze_train.backbones.pi0 import TASK_ROWS, PiAttention
from gaze_train.kl import NoKLGradient, check_kl_reaches, gaze_kl, head_mean
from tests.support.pi import raw_batch, tiny_pi, tiny_processors, tiny_tokenizer

CAMERAS = {"observation.images.front": (48, 64), "observation.images.wrist": (32, 32)}
TASKS = ["pick up the red cube", "move the square"]


@pytest.fixture(scope="module")
def pi0():
    return tiny_pi("pi0", CAMERAS)


@pytest.fixture(scope="module")
def pi05():
    return tiny_pi("pi05", CAMERAS)


def batch_for(policy, tasks=TASKS, seed=0, images=None):
    pre, _ = tiny_processors(policy.config)
    return pre(raw_batch(CAMERAS, tasks, seed=seed, images=images))


def captured(policy, batch, layer="last", per_head=False, rows="task-text"):
    """(adapter, loss, S): S per head `[B, V, H, N]` with `per_head`, else the head mean `[B, V, N]`."""
    adapter = PiAttention(policy, list(CAMERAS), layer, rows)
    torch.manual_seed(1)
    with adapter.capturing(batch):
        loss, _ = policy.forward(batch)
    s = adapter.attention()
    return adapter, loss, s if per_head else head_mean(s)


def independent_attention(policy, batch, layer_idx: int, rows: torch.Tensor, expert: bool) -> torch.Tensor:
    """S from the layer's own q_proj / k_proj outputs (forward hooks) with RoPE and the softmax by hand.

    Per camera the renormalised attention is the softmax over that camera's columns alone, whatever the
    other keys and the mask (images are visible to language and action queries alike).
    """
    from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

    pwe = policy.model.paligemma_with_expert
    vlm_attn = pwe.paligemma.model.language_model.layers[layer_idx].self_attn
    exp_attn = pwe.gemma_expert.model.layers[layer_idx].self_attn
    seen: dict[str, torch.Tensor] = {}
    hooks = [
        mod.register_forward_hook(lambda m, i, o, name=name: seen.setdefault(name, o))
        for name, mod in [
            ("q0", vlm_attn.q_proj),
            ("k0", vlm_attn.k_proj),
            ("q1", exp_attn.q_proj),
            ("k1", exp_attn.k_proj),
        ]
    ]
    torch.manual_seed(1)
    policy.forward(batch)
    for h in hooks:
        h.remove()
    hd = vlm_attn.head_dim
    q = torch.cat([seen["q0"], seen["q1"]], 1)
    k = torch.cat([seen["k0"], seen["k1"]], 1)
    b, length = q.shape[:2]
    q, k = q.view(b, length, -1, hd).transpose(1, 2), k.view(b, length, -1, hd).transpose(1, 2)
    lang = batch["observation.language.attention_mask"].bool()
    n_img = 256 * len(CAMERAS)
    pad = torch.cat([torch.ones(b, n_img, dtype=torch.bool), lang], 1)
    pad = torch.cat([pad, torch.ones(b, length - pad.shape[1], dtype=torch.bool)], 1)
    cos, sin = pwe.paligemma.model.language_model.rotary_emb(q, pad.long().cumsum(1) - 1)
    q, k = apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    if expert:
        q_rows = q[:, :, -policy.config.chunk_size :]
    else:
        q_rows = q[:, :, n_img : n_img + lang.shape[1]]
    w = rows.float() / rows.float().sum(1, keepdim=True)
    views = []
    for c in range(len(CAMERAS)):
        logits = q_rows.float() @ k[:, :, c * 256 : (c + 1) * 256].float().transpose(-1, -2) / hd**0.5
        views.append(torch.einsum("bhqn,bq->bhn", logits.softmax(-1), w))
    return torch.stack(views, 1)  # [B, V, H, N]


def instruction_rows(batch) -> torch.Tensor:
    """The tokens of the instruction words, found from the ids alone (the test vocabulary is words)."""
    tok = tiny_tokenizer()
    rows = torch.zeros_like(batch["observation.language.attention_mask"], dtype=torch.bool)
    for i, task in enumerate(TASKS):
        ids = tok(task, add_special_tokens=False)["input_ids"]
        seq = batch["observation.language.tokens"][i].tolist()
        start = next(s for s in range(len(seq)) if seq[s : s + len(ids)] == ids)
        rows[i, start : start + len(ids)] = True
    return rows


@pytest.mark.parametrize("layer", ["last", "penultimate", "expert"])
def test_captured_attention_is_softmax_of_the_layers_own_q_and_k(pi0, layer):
    batch = batch_for(pi0)
    assert not batch["observation.language.attention_mask"].all()  # padding rows exist and must go
    adapter, _, s = captured(pi0, batch, layer, per_head=True)
    assert s.shape == (2, 2, 8, 256) and s.dtype == torch.float32
    assert torch.allclose(s.sum(-1), torch.ones(2, 2, 8), atol=1e-5)
    expert = layer == "expert"
    rows = torch.ones(2, pi0.config.chunk_size, dtype=torch.bool) if expert else instruction_rows(batch)
    expected = independent_attention(pi0, batch, adapter.layer_index, rows, expert)
    assert torch.allclose(s, expected, atol=1e-5)


def test_pi05_keeps_only_the_instruction_rows(pi05):
    batch = batch_for(pi05)
    prompts = batch["task"]
    assert prompts[0].startswith("Task: pick up the red cube, State: ")  # lerobot's own prompt
    rows = instruction_rows(batch)
    assert torch.equal(batch[TASK_ROWS], rows)  # words only: no "Task :", no state digits, no padding
    state_digits = torch.tensor(
        [
            [t.isdigit() for t in tiny_tokenizer().convert_ids_to_tokens(seq)]
            for seq in batch["observation.language.tokens"].tolist()
        ]
    )
    assert state_digits.any(1).all() and not (rows & state_digits).any()
    adapter, _, s = captured(pi05, batch, "last")  # heads averaged
    expected = independent_attention(pi05, batch, adapter.layer_index, rows, expert=False).mean(2)
    assert torch.allclose(s, expected, atol=1e-5)
    _, _, all_lang = captured(pi05, batch, "last", rows="all-lang")
    assert not torch.allclose(s, all_lang, atol=1e-4)  # the dropped rows did carry other attention


def test_a_marker_lands_on_the_token_the_pad_center_sidecar_gives_the_mass(pi0):
    """A bright pixel in a 48x64 frame, through lerobot's `_preprocess_images` (resize_with_pad_torch) and
    SigLIP's own patch embedding, changes exactly the token where gaze-prep's pad-center projection puts
    the mass of a gaze point on that pixel."""
    h, w = CAMERAS["observation.images.front"]
    marker = (5, 42)  # row, col in frame pixels
    plain = {key: torch.full((1, 3, *hw), 0.2) for key, hw in CAMERAS.items()}
    lit = {key: v.clone() for key, v in plain.items()}
    lit["observation.images.front"][0, :, marker[0], marker[1]] = 1.0
    embeddings = pi0.model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings
    tokens = []
    for images in (plain, lit):
        canvases, _ = pi0._preprocess_images(images)
        assert canvases[0].shape == (1, 3, 224, 224)
        with torch.no_grad():
            tokens.append(embeddings(canvases[0])[0])  # [256, width], row-major as SigLIP flattens
    changed = ((tokens[1] - tokens[0]).abs().amax(-1) > 1e-6).nonzero().flatten().tolist()
    heat = np.zeros((1, h, w), np.float32)
    heat[0, marker[0], marker[1]] = 1.0
    gaze = project(heat, (h, w), 16, Geometry.pad_center)[0]
    assert changed == [int(gaze.argmax())] and gaze.max() == pytest.approx(1.0)
    # 48x64 -> 168x224 with 28 px of padding on top: row (28 + 5.5 * 3.5) // 14 = 3, col 42.5 * 3.5 // 14 = 10.
    assert changed == [3 * 16 + 10]
    # Stretching (no padding) would put it two token rows higher: the geometry matters.
    assert int(project(heat, (h, w), 16, Geometry.stretch)[0].argmax()) != changed[0]


def test_kl_gradient_reaches_the_layers_it_should(pi0):
    batch = batch_for(pi0)
    gaze = torch.full((2, 2, 256), 1 / 256)
    valid = torch.ones(2, 2, dtype=torch.bool)
    last = len(pi0.model.paligemma_with_expert.paligemma.model.language_model.layers) - 1
    _, _, s = captured(pi0, batch, "last")
    reached = check_kl_reaches(gaze_kl(gaze, s, valid), pi0.named_parameters(), kl_fix("pi0", "last"))
    assert any(f"language_model.layers.{last}.self_attn.q_proj" in n for n in reached)
    assert any(f"language_model.layers.{last}.self_attn.k_proj" in n for n in reached)
    assert any("vision_tower" in n for n in reached)
    # Layer L's output and the expert are downstream of its attention: no KL gradient there.
    assert not any(f"layers.{last}.mlp" in n or "gemma_expert" in n for n in reached)
    _, _, s = captured(pi0, batch, "expert")
    reached = check_kl_reaches(gaze_kl(gaze, s, valid), pi0.named_parameters(), kl_fix("pi0", "expert"))
    assert any(f"gemma_expert.model.layers.{last}.self_attn.q_proj" in n for n in reached)


def test_refused_when_the_vlm_is_frozen():
    """lerobot's train_expert_only=True freezes the whole PaliGemma; so does PEFT's default target set."""
    frozen = tiny_pi("pi0", CAMERAS, train_expert_only=True)
    batch = batch_for(frozen)
    gaze, valid = torch.full((2, 2, 256), 1 / 256), torch.ones(2, 2, dtype=torch.bool)
    _, _, s = captured(frozen, batch, "last")
    with pytest.raises(NoKLGradient, match="train_expert_only=false"):
        check_kl_reaches(gaze_kl(gaze, s, valid), frozen.named_parameters(), kl_fix("pi0", "last"))
    # The expert's own queries still train under train_expert_only: gaze_layer=expert is accepted.
    _, _, s = captured(frozen, batch, "expert")
    check_kl_reaches(gaze_kl(gaze, s, valid), frozen.named_parameters(), kl_fix("pi0", "expert"))

    # Only the modules of Pi0's default PEFT targets trainable (what LoRA with those targets trains).
    targets = re.compile(frozen._get_default_peft_targets()["target_modules"])
    for name, p in frozen.named_parameters():
        p.requires_grad = bool(targets.fullmatch(name.rsplit(".", 1)[0]))
    assert any(p.requires_grad for p in frozen.parameters())
    _, _, s = captured(frozen, batch, "last")
    with pytest.raises(NoKLGradient, match=r"\(q\|k\)_proj"):
        check_kl_reaches(gaze_kl(gaze, s, valid), frozen.named_parameters(), kl_fix("pi0", "last"))


def test_gradient_checkpointing_captures_once_and_backpropagates(pi0, monkeypatch):
    """Checkpointing re-runs the layer (and its attention) in backward: the capture keeps the first
    call, and the KL backpropagates through the recomputed layer."""
    from transformers.models.gemma import modeling_gemma

    batch = batch_for(pi0)
    _, _, plain = captured(pi0, batch, "last")
    adapter = PiAttention(pi0, list(CAMERAS), "last")
    calls, offers = [], []
    gemma_attention = modeling_gemma.eager_attention_forward

    def counting(module, *args, **kwargs):
        calls.append(module is adapter.target)
        return gemma_attention(module, *args, **kwargs)

    monkeypatch.setattr(modeling_gemma, "eager_attention_forward", counting)
    offer = adapter.capture.offer
    monkeypatch.setattr(adapter.capture, "offer", lambda v: (offers.append(v), offer(v)))
    pi0.model.gradient_checkpointing_enable()
    try:
        pi0.train()
        pi0.zero_grad()
        torch.manual_seed(1)
        with adapter.capturing(batch):  # backward inside: the wrapper sees the recomputation too
            loss, _ = pi0.forward(batch)
            s = head_mean(adapter.attention())
            kl = gaze_kl(torch.full_like(s, 1 / 256), s, torch.ones(2, 2, dtype=torch.bool))
            (loss + kl).backward()
    finally:
        pi0.model.gradient_checkpointing_disable()
    # The forward call, then backward's recomputations (lerobot nests checkpoints: the whole pass and
    # each layer); one capture.
    assert sum(calls) > 1 and len(offers) == 1
    assert torch.allclose(s, plain, atol=1e-6)
    q = pi0.model.paligemma_with_expert.paligemma.model.language_model.layers[-1].self_attn.q_proj
    assert q.weight.grad is not None and q.weight.grad.abs().sum() > 0


def test_bf16_policy_gets_float32_attention_from_its_own_q_and_k():
    """Under bf16 Gemma returns bf16 probabilities; S is recomputed in float32 from the layer's q and k."""
    policy = tiny_pi("pi0", CAMERAS, dtype="bfloat16")
    q_proj = policy.model.paligemma_with_expert.paligemma.model.language_model.layers[-1].self_attn.q_proj
    assert q_proj.weight.dtype == torch.bfloat16
    batch = batch_for(policy)
    adapter, loss, s = captured(policy, batch, "last", per_head=True)
    assert s.dtype == torch.float32 and torch.allclose(s.sum(-1), torch.ones(2, 2, 8), atol=1e-6)
    expected = independent_attention(policy, batch, adapter.layer_index, instruction_rows(batch), False)
    assert torch.allclose(s, expected, atol=1e-5)


@pytest.mark.parametrize("kind", ["pi0", "pi05"])
def test_bf16_autocast_step_gets_float32_attention_from_the_same_q_and_k(kind, monkeypatch):
    """A float32 policy under CPU bf16 autocast (lerobot-train's use_amp, gaze-train's bf16): the layer's
    q and k are bf16, the recompute is real float32 (equal to a float64 softmax of the same q and k, where
    a bf16 matmul puts probabilities up to ~1e-2 off), and one training step goes through."""
    from gaze_train.backbones import pi0 as pi0_module
    from gaze_train.backbones.base import camera_attention
    from tests.support.precision import ProbsSpy, float64_probs

    spy = ProbsSpy()
    monkeypatch.setattr(pi0_module, "attention_probs", spy)
    policy = tiny_pi(kind, CAMERAS)
    batch = batch_for(policy)
    adapter = PiAttention(policy, list(CAMERAS), "last")
    optimizer = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with adapter.capturing(batch):
            loss, _ = policy.forward(batch)
        s = head_mean(adapter.attention())
    kl = gaze_kl(torch.full_like(s, 1 / 256), s, torch.ones(2, 2, dtype=torch.bool))
    (loss + 0.1 * kl).backward()
    optimizer.step()
    (call,) = spy.calls
    assert call.autocast and call.q.dtype == torch.bfloat16
    assert s.dtype == torch.float32 and torch.allclose(s.sum(-1), torch.ones(2, 2), atol=1e-5)
    expected = head_mean(
        camera_attention(float64_probs(call), adapter.query_rows(batch), adapter.layout(batch))
    )
    assert (s - expected).abs().max() <= 1e-5
    assert torch.isfinite(loss) and torch.isfinite(kl) and kl > 0
