"""The gaze term, one home: L = L_action + lambda * KL(G || S), its top-k overlap and its reachability check.

Every trainer reads it: the lean policy's (`gaze-train fit`, `trainer.step_losses`), the lerobot VLAs'
through `gaze-train fit --policy smolvla|pi0|pi05`, and the lerobot plugin's `GazeTerm`. Every policy and
adapter returns S per head, `[B, V, H, N]` (the lean policy, `backbones.base.camera_attention`); what the
KL pulls is decided here only, by the `kl_heads` setting (`GazeSettings.per_head`):

- mean (the default): KL(G_i || mean_h S_ih), so single heads may attend anywhere as long as their mean
  matches gaze;
- each: the mean over heads of KL(G_i || S_ih), every head its own view.

Views without a gaze estimate (off screen, no eye-tracking sample) pull the attention nowhere. The overlap
and figures always use the head mean.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import nn

from gaze_train.errors import GazeTrainError
from gaze_train.gaze_settings import GazeSettings

EPS = 1e-8


class NoKLGradient(GazeTrainError):
    """The set-up leaves no trainable parameter that the gaze KL reaches."""


def head_mean(attn: torch.Tensor) -> torch.Tensor:
    """Per-head attention `[B, V, H, N]` -> `[B, V, N]` (a head-less `[B, V, N]` passes through)."""
    return attn.mean(2) if attn.dim() == 4 else attn


def gaze_kl(
    gaze: torch.Tensor, attn: torch.Tensor, valid: torch.Tensor, per_head: bool = False
) -> torch.Tensor:
    """Mean over valid (sample, view) pairs of KL(G || S); zero when no view is valid.

    gaze: `[B, V, N]`; valid: `[B, V]` bool; attn: `[B, V, N]` or per head `[B, V, H, N]`. Per head,
    `per_head` gives the mean of the per-head KLs (every head counts as its own view), else the KL of
    the head-averaged S.
    """
    if attn.dim() == 4:
        if per_head:
            h = attn.shape[2]
            gaze = gaze[:, :, None].expand(-1, -1, h, -1).flatten(1, 2)
            valid = valid[:, :, None].expand(-1, -1, h).flatten(1, 2)
            attn = attn.flatten(1, 2)
        else:
            attn = head_mean(attn)
    g = gaze.float()
    kl = (g * (torch.log(g + EPS) - torch.log(attn.float() + EPS))).sum(-1)
    w = valid.to(kl.dtype)
    return (kl * w).sum() / w.sum().clamp_min(1.0)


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


def gaze_overlap(gaze: torch.Tensor, attn: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """Mean top-k overlap over valid views (the logged metric); per-head S is head-averaged."""
    s = head_mean(attn.detach().float())
    overlap = topk_overlap(s, gaze, k)
    v = valid.to(overlap.dtype)
    return (overlap * v).sum() / v.sum().clamp_min(1.0)


def gaze_term(
    gaze: torch.Tensor, attn: torch.Tensor, valid: torch.Tensor, settings: GazeSettings, trains: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The KL and the top-k overlap of one forward, as every trainer logs and adds them.

    `trains`: lambda > 0 at this step; otherwise the KL is only logged (computed on a detached S, so
    no gradient flows from it). -> (KL, overlap), scalars.
    """
    kl = gaze_kl(gaze, attn if trains else attn.detach(), valid, settings.per_head)
    return kl, gaze_overlap(gaze, attn, valid, settings.overlap_k)


def check_kl_reaches(kl: torch.Tensor, named: Iterable[tuple[str, nn.Parameter]], fix: str) -> list[str]:
    """Names of the trainable parameters with a non-zero KL gradient; refuses when there is none.

    Run once, on the first step with lambda > 0 (it costs one extra backward of the KL alone). It keeps
    no gradient: a hook on each trainable parameter notes whether its gradient is non-zero and hands
    autograd a one-element stand-in, so the check holds a gradient only while autograd computes it (for
    a multi-GB VLM, not a second copy of its weights on top of step 1). A parameter merely connected to
    the KL (e.g. the state token's key, masked out for the language rows) has a zero gradient and does
    not count. `fix` says what to change, e.g. "pass --policy.train_expert_only=false".
    """
    trainable = [(n, p) for n, p in named if p.requires_grad]
    nonzero: dict[str, torch.Tensor] = {}  # one-element flags, read once at the end (no sync per parameter)

    def noting(name: str) -> Callable[[torch.Tensor], torch.Tensor]:
        def hook(grad: torch.Tensor) -> torch.Tensor:
            flag = grad.any()
            nonzero[name] = nonzero[name] | flag if name in nonzero else flag
            return grad.new_zeros(()).expand_as(grad)  # shape-compatible, no storage of the gradient's size

        return hook

    if kl.requires_grad and trainable:
        handles = [p.register_hook(noting(n)) for n, p in trainable]
        try:
            torch.autograd.grad(kl, [p for _, p in trainable], retain_graph=True, allow_unused=True)
        finally:
            for h in handles:
                h.remove()
    reached = [n for n, _ in trainable if n in nonzero and bool(nonzero[n])]
    if not reached:
        raise NoKLGradient(
            f"the gaze KL reaches no trainable parameter (the attention it regularises is frozen): {fix}"
        )
    return reached
