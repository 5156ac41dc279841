"""L = L_action + lambda * mean over valid views KL(G_i || S_i)   (lambda = 0 is the baseline)."""

from __future__ import annotations

import torch

EPS = 1e-8


def gaze_kl(gaze: torch.Tensor, attn: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over valid (sample, view) pairs of KL(G || S).

    gaze: `[B, V, N]`, attn: `[B, V, N]` or per head `[B, V, H, N]` (then the KL of each head, averaged
    over heads); valid: `[B, V]` bool. Views without a gaze estimate (off screen, no eye-tracking sample)
    do not pull the attention anywhere. Zero when no view is valid.
    """
    g = gaze.float()
    if attn.dim() == 4:
        g = g[:, :, None]
    kl = (g * (torch.log(g + EPS) - torch.log(attn.float() + EPS))).sum(-1)
    if attn.dim() == 4:
        kl = kl.mean(-1)
    w = valid.to(kl.dtype)
    return (kl * w).sum() / w.sum().clamp_min(1.0)
