"""The policy's spatial attention S over each view's tokens, and how it is compared with gaze.

S_i = softmax(Q_lang K_i^T / sqrt(d)) per head, where Q_lang is a learned projection of the pooled
language tokens and K_i the fusion layer's own key projections of view i's tokens. The policy reads each
view through S_i (`readout`), so pulling S toward gaze changes what the action head sees.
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


def readout(attn: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """attn `[B, V, H, N]`, values `[B, H, V, N, dh]` -> one vector per view `[B, V, H * dh]`."""
    out = torch.einsum("bvhn,bhvnd->bvhd", attn.to(values.dtype), values)
    return out.flatten(2)


def topk_overlap(attn: torch.Tensor, gaze: torch.Tensor, k: int = 10) -> torch.Tensor:
    """Gaze mass inside the k most attended tokens (paper, Appendix C.1).

    attn, gaze: `[..., N]` -> `[...]` in [0, 1]. 1 means the model's k most attended patches hold all of
    the gaze; a uniform gaze gives k / N whatever the attention. Tokens tied with the k-th largest
    attention share the slots left (the expectation over random tie breaking), so a flat attention
    scores k / N of the gaze, not the gaze on the k lowest (top-left) tokens.
    """
    k = min(k, attn.shape[-1])
    kth = attn.topk(k, dim=-1).values[..., -1:]
    tied = torch.isclose(attn, kth, rtol=1e-5, atol=0.0)
    above = (attn > kth) & ~tied
    share = (k - above.sum(-1)).to(gaze.dtype) / tied.sum(-1).to(gaze.dtype)
    return (gaze * above).sum(-1) + share * (gaze * tied).sum(-1)
