"""The SmolVLA gaze adapter on lerobot's own SmolVLAPolicy (tiny local SmolVLM, random weights, CPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gaze_common.patches import Geometry, project
from gaze_train.kl import NoKLGradient, check_kl_reaches, gaze_kl, head_mean
from tests.support.smolvla import CAMERAS, preprocessed_batch, smolvla_policy, tiny_vlm_dir

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")


@pytest.fixture(scope="module")
def vlm(tmp_path_factory):
    return tiny_vlm_dir(tmp_path_factory.mktemp("vlm"))


def captured(policy, batch, layer="last", per_head=False):
    """(adapter, loss, S): S per head `[B, V, H, N]` with `per_head`, else the head mean `[B, V, N]`."""
    from gaze_train.backbones.smolvla import SmolVLAAttention

    adapter = SmolVLAAttention(policy, CAMERAS, layer)
    with adapter.capturing(batch):
        loss, _ = policy.forward(batch)
    s = adapter.attention()
    return adapter, loss, s if per_head else head_mean(s)


def independent_attention(policy, batch, layer_idx: int, n_tok: int = 64, rows=None) -> torch.Tensor:
    """S recomputed from the layer's own q_proj / k_proj outputs (forward hooks), by hand: `n_tok` image
    tokens per camera, averaged over the language `rows` (default: every real language token)."""
    from lerobot.policies.smolvla.smolvlm_with_expert import apply_rope

    vlm = policy.model.vlm_with_expert
    attn = vlm.get_vlm_model().text_model.layers[layer_idx].self_attn
    seen = {}
    hooks = [
        attn.q_proj.register_forward_hook(lambda m, i, o: seen.setdefault("q", o)),
        attn.k_proj.register_forward_hook(lambda m, i, o: seen.setdefault("k", o)),
    ]
    torch.manual_seed(1)
    policy.forward(batch)
    for h in hooks:
        h.remove()
    lang = batch["observation.language.attention_mask"].bool()
    b, n_lang = lang.shape
    n_img = n_tok * len(CAMERAS)
    pad = torch.cat([torch.ones(b, n_img, dtype=torch.bool), lang, torch.ones(b, 1, dtype=torch.bool)], 1)
    pos = pad.long().cumsum(1) - 1
    hd = vlm.config.text_config.head_dim
    q = apply_rope(seen["q"].view(b, pad.shape[1], -1, hd), pos)
    k = apply_rope(seen["k"].view(b, pad.shape[1], -1, hd), pos)
    k = k.repeat_interleave(q.shape[2] // k.shape[2], dim=2)
    logits = torch.einsum("bqhd,bkhd->bhqk", q.float(), k.float()) / hd**0.5
    # Language queries see the images and the real language tokens (not the state, not padding).
    keys = pad.clone()
    keys[:, -1] = False
    logits = logits.masked_fill(~keys[:, None, None, :], float("-inf"))
    p = logits.softmax(-1)[:, :, n_img : n_img + n_lang]  # [B, H, lang, keys]
    views = []
    for c in range(len(CAMERAS)):
        cam = p[..., c * n_tok : (c + 1) * n_tok]
        cam = cam / cam.sum(-1, keepdim=True)
        keep = lang if rows is None else rows
        w = keep.float() / keep.float().sum(1, keepdim=True)
        views.append(torch.einsum("bhqn,bq->bn", cam, w) / cam.shape[1])
    return torch.stack(views, 1)


@pytest.mark.parametrize("layer", ["last", "penultimate"])
def test_captured_attention_is_softmax_of_the_layers_own_q_and_k(vlm, layer):
    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    assert not batch["observation.language.attention_mask"].all()  # padded rows exist and must be dropped
    torch.manual_seed(1)
    adapter, _, s = captured(policy, batch, layer)
    assert s.shape == (2, 2, 64) and torch.allclose(s.sum(-1), torch.ones(2, 2))
    expected = independent_attention(policy, batch, adapter.layer_idx)
    assert torch.allclose(s, expected, atol=1e-5)
    _, _, per_head = captured(smolvla_policy(vlm, train_expert_only=False), batch, layer, per_head=True)
    assert per_head.shape == (2, 2, 4, 64) and torch.allclose(per_head.mean(2), expected, atol=1e-5)


def test_capture_keeps_the_first_call_under_gradient_checkpointing(vlm):
    from gaze_train.backbones.smolvla import SmolVLAAttention

    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    adapter = SmolVLAAttention(policy, CAMERAS, "last")
    calls = []
    offer = adapter.capture.offer
    adapter.capture.offer = lambda v: (calls.append(adapter.capture.wants), offer(v))
    with adapter.capturing(batch):
        loss, _ = torch.utils.checkpoint.checkpoint(policy.forward, batch, use_reentrant=False)
    s = head_mean(adapter.attention())
    (loss + gaze_kl(torch.full_like(s, 1 / 64), s, torch.ones(2, 2, dtype=torch.bool))).backward()
    # The backward re-ran the layer and its capture (as checkpointing requires); the capture dropped it.
    assert calls == [True, False] and not adapter.capture.wants


def marker_token(policy, key: str, frame: torch.Tensor, y: int, x: int) -> int:
    """The image token of camera `key` whose embedding the marker pixel changes most, through lerobot's
    own preprocessing (`prepare_images` -> resize_with_pad) and SigLIP + connector."""
    vlm = policy.model.vlm_with_expert
    marked = frame.clone()
    marked[:, y, x] = torch.tensor([1.0, 0.0, 1.0])
    embs = []
    for img in (frame, marked):
        batch = {k: (img if k == key else frame)[None] for k in CAMERAS}
        images, _ = policy.prepare_images(batch)
        with torch.no_grad():
            embs.append(vlm.embed_image(images[CAMERAS.index(key)])[0])
    return int((embs[1] - embs[0]).norm(dim=-1).argmax())


def test_marker_pixel_lands_on_the_token_the_pad_bottomright_sidecar_gives_mass(vlm):
    policy = smolvla_policy(vlm)
    h, w = 96, 128  # 4:3: resize_with_pad puts 128 rows of padding on top of a 512 canvas
    frame = torch.full((3, h, w), 0.2)
    moved = 0
    for y, x in [(5, 7), (40, 100), (90, 60), (20, 125)]:
        heat = np.zeros((1, h, w))
        heat[0, y, x] = 1.0
        token = marker_token(policy, CAMERAS[0], frame, y, x)
        g = project(heat, (h, w), 8, Geometry.pad_bottomright)[0]
        assert token == int(g.argmax()), (y, x)
        moved += token != int(project(heat, (h, w), 8, Geometry.pad_topleft)[0].argmax())
    assert moved == 4  # the old "SmolVLA" geometry (content top-left) puts each of them 2 rows off


def test_kl_gradient_reaches_the_vlm_below_the_last_layer_and_the_frozen_default_is_refused(vlm):
    gaze = torch.zeros(2, 2, 64)
    gaze[..., 10] = 1.0
    valid = torch.tensor([[True, True], [True, False]])
    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    _, _, s = captured(policy, batch, "last")
    reached = check_kl_reaches(gaze_kl(gaze, s, valid), policy.named_parameters(), "fix")
    assert any("text_model.layers.0." in n for n in reached)
    assert any("connector" in n for n in reached)
    # lerobot freezes the last VLM layer itself, and the expert is not upstream of the VLM's attention.
    assert not any("text_model.layers.1." in n or "lm_expert" in n for n in reached)

    expert = smolvla_policy(vlm, train_expert_only=False)
    _, _, s = captured(expert, batch, "expert")
    reached = check_kl_reaches(gaze_kl(gaze, s, valid), expert.named_parameters(), "fix")
    assert any("lm_expert.layers.1.self_attn.q_proj" in n for n in reached)

    frozen = smolvla_policy(vlm)  # lerobot's defaults: train_expert_only=True, frozen vision
    _, _, s = captured(frozen, batch, "last")
    with pytest.raises(NoKLGradient, match="train_expert_only=false"):
        check_kl_reaches(
            gaze_kl(gaze, s, valid), frozen.named_parameters(), "pass --policy.train_expert_only=false"
        )


def test_bf16_autocast_step_gets_float32_attention_from_the_same_q_and_k(vlm, monkeypatch):
    """Under CPU bf16 autocast (what lerobot's use_amp and gaze-train's bf16 run) the recompute is real
    float32: equal to a float64 softmax of the very q and k the layer passed, and the step trains."""
    from gaze_train.backbones import smolvla
    from gaze_train.backbones.base import camera_attention
    from tests.support.precision import ProbsSpy, float64_probs

    spy = ProbsSpy()
    monkeypatch.setattr(smolvla, "attention_probs", spy)
    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    adapter = smolvla.SmolVLAAttention(policy, CAMERAS, "last")
    optimizer = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with adapter.capturing(batch):
            loss, _ = policy.forward(batch)
        s = head_mean(adapter.attention())
    gaze = torch.full_like(s, 1 / 64)
    kl = gaze_kl(gaze, s, torch.ones(2, 2, dtype=torch.bool))
    (loss + 0.1 * kl).backward()
    optimizer.step()
    (call,) = spy.calls
    assert call.autocast and call.q.dtype == torch.bfloat16  # the layer really ran in bf16
    assert s.dtype == torch.float32 and call.out.dtype == torch.float32
    assert torch.allclose(s.sum(-1), torch.ones(2, 2), atol=1e-5)
    expected = head_mean(
        camera_attention(float64_probs(call), adapter.query_rows(batch), adapter.layout_of(batch)[0])
    )
    assert (s - expected).abs().max() <= 1e-5
    assert torch.isfinite(loss) and torch.isfinite(kl) and kl > 0


def test_tokens_per_camera_follow_resize_imgs_with_padding(vlm):
    """At 640 px a camera is 10 x 10 = 100 tokens (40 patches / pixel shuffle 4): S has 100 columns per
    camera, the right ones; a layout the prefix contradicts, or a size SmolVLM cannot tile, is refused."""
    from gaze_train.backbones.smolvla import SmolVLAAttention
    from gaze_train.errors import ConfigError

    policy = smolvla_policy(vlm, train_expert_only=False, resize_imgs_with_padding=(640, 640))
    images, _ = policy.prepare_images(preprocessed_batch(policy))
    with torch.no_grad():  # lerobot's own count, from its own preprocessing and connector
        assert policy.model.vlm_with_expert.embed_image(images[0]).shape[1] == 100
    batch = preprocessed_batch(policy)
    torch.manual_seed(1)
    adapter, _, s = captured(policy, batch)
    assert adapter.grid == 10 and s.shape == (2, 2, 100)
    assert torch.allclose(s, independent_attention(policy, batch, adapter.layer_idx, n_tok=100), atol=1e-5)

    with pytest.raises(ConfigError, match=r"resize_imgs_with_padding=\(640, 512\) is not square"):
        SmolVLAAttention(smolvla_policy(vlm, resize_imgs_with_padding=(640, 512)), CAMERAS)
    with pytest.raises(ConfigError, match="resize_imgs_with_padding=600 px is not a multiple of 64"):
        SmolVLAAttention(smolvla_policy(vlm, resize_imgs_with_padding=(600, 600)), CAMERAS)
    # Without resizing SigLIP sees the frames as they come: 640 px frames where the features say 512.
    unresized = smolvla_policy(vlm, frame_hw=(512, 512), resize_imgs_with_padding=None)
    batch = preprocessed_batch(unresized, frame_hw=(640, 640))
    with pytest.raises(ConfigError, match="the prefix has .* tokens, the gaze layout expects"):
        captured(unresized, batch)


def test_task_text_rows_drop_lerobots_newline_token(tmp_path):
    """SmolVLM's tokenizer gives the `\\n` lerobot appends its own token: `task-text` (the default)
    leaves it and the padding out of S's query rows; `all-lang` keeps it."""
    from tests.support.smolvla import newline_vlm_dir

    vlm = newline_vlm_dir(tmp_path / "vlm")
    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    newline = policy.model.vlm_with_expert.processor.tokenizer.convert_tokens_to_ids("\n")
    tokens, real = batch["observation.language.tokens"], batch["observation.language.attention_mask"].bool()
    is_newline = (tokens == newline) & real
    assert is_newline.sum(1).tolist() == [1, 1]  # one per prompt, the last real token
    torch.manual_seed(1)
    adapter, _, s = captured(policy, batch)
    assert adapter.rows == "task-text" and torch.equal(adapter.query_rows(batch), real & ~is_newline)
    expected = independent_attention(policy, batch, adapter.layer_idx, rows=real & ~is_newline)
    assert torch.allclose(s, expected, atol=1e-5)

    from gaze_train.backbones.smolvla import SmolVLAAttention

    same = smolvla_policy(vlm, train_expert_only=False)  # seeded: the same weights
    all_lang = SmolVLAAttention(same, CAMERAS, "last", "all-lang")
    torch.manual_seed(1)
    with all_lang.capturing(batch):
        same.forward(batch)
    assert torch.equal(all_lang.query_rows(batch), real)
    assert not torch.allclose(head_mean(all_lang.attention()), s, atol=1e-4)


def test_kl_check_holds_no_gradient_of_the_parameters_size(vlm):
    """The first-step check used to hold a gradient for every trainable parameter at once, on top of the
    step's graph (for Pi0's PaliGemma, GBs). Measured here against that way, on the same retained graph:
    the check's peak is lower by about the size of those gradients."""
    from tests.support.precision import LivePeak

    policy = smolvla_policy(vlm, train_expert_only=False)
    batch = preprocessed_batch(policy)
    _, _, s = captured(policy, batch, "last")
    kl = gaze_kl(torch.full_like(s, 1 / 64), s, torch.ones(2, 2, dtype=torch.bool))
    with LivePeak() as check:
        reached = check_kl_reaches(kl, policy.named_parameters(), "fix")
    trainable = [p for p in policy.parameters() if p.requires_grad]
    with LivePeak() as every:  # the old check: every trainable parameter's gradient, all held at once
        grads = torch.autograd.grad(kl, trainable, retain_graph=True, allow_unused=True)
        held = sum(g.numel() * g.element_size() for g in grads if g is not None)
        del grads
    largest = max(p.numel() * p.element_size() for p in trainable)
    print(f"kl check peak {check.peak} B; all gradients at once {every.peak} B ({held} B of gradients)")
    assert reached and every.peak - check.peak >= held - 2 * largest > 0
