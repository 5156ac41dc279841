"""An exponential moving average of a policy's weights (Polyak averaging), evaluated in place of the last
iterate.

Why: the last weights of a short run depend on the last few batches, which the training seed draws; an
average over the final stretch of training is a smoother endpoint, and a smoother endpoint lowers the
seed-to-seed spread of a recipe's success (robomimic found the stopping point a major source of
variation). With `--ema-decay d` each step moves the average by (1 - d) toward the current weights, so it
spans about 1 / (1 - d) steps. The checkpoint's weights are then the average (what `eval`, `overlap` and
`export` read); the weights the optimiser trains go into the training state, so a resumed run continues
both.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

# The training state's key for the optimiser's own weights when the checkpoint holds the average.
TRAINED_WEIGHTS = "trained_weights"


class WeightAverage[M: nn.Module]:
    """The average of `policy`'s parameters and floating buffers; other buffers follow the policy."""

    def __init__(self, policy: M, decay: float) -> None:
        if not 0 < decay < 1:
            raise ValueError(f"decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.policy: M = copy.deepcopy(policy).eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, policy: nn.Module) -> None:
        current = policy.state_dict()
        for name, value in self.policy.state_dict().items():
            if value.is_floating_point():
                value.lerp_(current[name].to(value.dtype), 1.0 - self.decay)
            else:
                value.copy_(current[name])
