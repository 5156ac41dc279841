"""The lean policy's spatial attention S over each view's tokens.

Two forms (`PolicyConfig.attention`):
- `readout`: S_i = softmax(Q_lang K_i^T / sqrt(d)) per head, where Q_lang is a learned projection of
  the pooled language tokens and K_i the fusion layer's own key projections of view i's tokens. The
  policy reads each view through S_i (`readout`), so pulling S toward gaze changes what the head sees.
- `self`: S_i is the block's own self-attention from the language tokens, restricted to view i's tokens
  and renormalised (softmax of the block's real queries and keys over those tokens), averaged over the
  language tokens (`language_self_attention`).

Both give S per head `[B, V, H, N]`; the KL against gaze and the top-k overlap are `gaze_train.kl`'s.
"""

from __future__ import annotations

import math

import torch


def language_query(lang: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Masked mean of language tokens `[B, L, d]` -> `[B, d]`."""
    m = mask.to(lang.dtype).unsqueeze(-1)
    return (lang * m).sum(1) / m.sum(1).clamp_min(1.0)


def spatial_attention(q: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
    """Per-view, per-head attention of one query over each view's tokens.

    q: `[B, H, dh]`; keys: `[B, H, V, N, dh]` -> S `[B, V, H, N]`, each row a distribution over N.
    The softmax runs in float32 so that bf16 training keeps S a distribution to KL precision.
    """
    logits = torch.einsum("bhd,bhvnd->bvhn", q.float(), keys.float()) / math.sqrt(q.shape[-1])
    return logits.softmax(dim=-1)


def language_self_attention(q: torch.Tensor, keys: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """A block's own attention rows from its language tokens to each view, per head.

    q: the block's queries of the language tokens `[B, H, L, dh]`; keys: its keys of the views' tokens
    `[B, H, V, N, dh]`; keep: `[B, L]` (padding words drop out). The block's softmax over all tokens,
    restricted to view i and renormalised, is the softmax over view i's tokens alone; the rows are
    averaged over the language tokens -> S `[B, V, H, N]`, each row a distribution over N.
    """
    logits = torch.einsum("bhld,bhvnd->bvhln", q.float(), keys.float()) / math.sqrt(q.shape[-1])
    rows = logits.softmax(dim=-1)
    w = keep.to(rows.dtype)[:, None, None, :, None]
    return (rows * w).sum(3) / w.sum(3).clamp_min(1.0)


def readout(attn: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """attn `[B, V, H, N]`, values `[B, H, V, N, dh]` -> one vector per view `[B, V, H * dh]`."""
    out = torch.einsum("bvhn,bhvnd->bvhd", attn.to(values.dtype), values)
    return out.flatten(2)
