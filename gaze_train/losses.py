"""L = L_action + lambda * mean over valid views KL(G_i || S_i)   (lambda = 0 is the baseline)."""

from __future__ import annotations

import torch

EPS = 1e-8


def gaze_kl(gaze: torch.Tensor, attn: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over valid (sample, view) pairs of KL(G || S).

    gaze, attn: `[B, V, N]` distributions; valid: `[B, V]` bool. Views without a gaze estimate (off screen,
    no eye-tracking sample) do not pull the attention anywhere. Zero when no view is valid.
    """
    g = gaze.float()
    kl = (g * (torch.log(g + EPS) - torch.log(attn.float() + EPS))).sum(-1)
    w = valid.to(kl.dtype)
    return (kl * w).sum() / w.sum().clamp_min(1.0)
