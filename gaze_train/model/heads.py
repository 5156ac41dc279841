"""Action heads: a chunk of H actions from the policy's context vector, in normalised action units.

- `L1Head` regresses the chunk directly (ACT-style L1).
- `FlowHead` learns a velocity field from noise to the chunk (flow matching, as Pi-0 does) and
  integrates it with `steps` Euler steps at inference.
Both mask padded steps past an episode's end (`action_is_pad`).
"""

from __future__ import annotations

import math

import torch
from torch import nn


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(inp, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, out)
    )


def masked_mean(per_step: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
    """per_step `[B, H]`, pad `[B, H]` (True = past the episode's end) -> scalar."""
    keep = (~pad).to(per_step.dtype)
    return (per_step * keep).sum() / keep.sum().clamp_min(1.0)


class L1Head(nn.Module):
    def __init__(self, context: int, hidden: int, chunk: int, action_dim: int):
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.net = _mlp(context, hidden, chunk * action_dim)

    def loss(self, context: torch.Tensor, target: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        pred = self.net(context).view(-1, self.chunk, self.action_dim)
        return masked_mean((pred.float() - target).abs().mean(-1), pad)

    def sample(self, context: torch.Tensor) -> torch.Tensor:
        return self.net(context).view(-1, self.chunk, self.action_dim)


def time_embedding(t: torch.Tensor, dim: int = 32) -> torch.Tensor:
    freq = torch.exp(-math.log(1000.0) * torch.arange(dim // 2, device=t.device) / (dim // 2))
    angle = t[:, None] * freq[None, :] * 100.0
    return torch.cat([angle.sin(), angle.cos()], dim=1)


class FlowHead(nn.Module):
    def __init__(self, context: int, hidden: int, chunk: int, action_dim: int, steps: int):
        super().__init__()
        self.chunk, self.action_dim, self.steps = chunk, action_dim, steps
        self.net = _mlp(context + chunk * action_dim + 32, hidden, chunk * action_dim)

    def velocity(self, context: torch.Tensor, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        inp = torch.cat([context, x.flatten(1).to(context.dtype), time_embedding(t).to(context.dtype)], dim=1)
        return self.net(inp).view(-1, self.chunk, self.action_dim)

    def loss(self, context: torch.Tensor, target: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        # x_t moves on the straight line from noise (t=0) to the data (t=1); its velocity is a - eps.
        noise = torch.randn_like(target)
        t = torch.rand(target.shape[0], device=target.device)
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * target
        pred = self.velocity(context, x_t, t)
        return masked_mean(((pred.float() - (target - noise)) ** 2).mean(-1), pad)

    def sample(self, context: torch.Tensor) -> torch.Tensor:
        x = torch.randn(context.shape[0], self.chunk, self.action_dim, device=context.device)
        for i in range(self.steps):
            t = torch.full((context.shape[0],), i / self.steps, device=context.device)
            x = x + self.velocity(context, x, t).float() / self.steps
        return x
