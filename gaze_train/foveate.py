"""The paper's foveated comparison: gaze shapes the input instead of the attention.

Each view is blurred except for a Gaussian region around its gaze peak, so the policy sees detail only
where the gaze source looked. Views without a valid gaze estimate stay sharp. Gaze exists only in
training data, so this is a training-time input transform; inference sees the plain images.
"""

from __future__ import annotations

import torch
from torchvision.transforms.functional import gaussian_blur


def foveate(
    images: torch.Tensor, gaze: torch.Tensor, valid: torch.Tensor, grid: int, sigma: float
) -> torch.Tensor:
    """images `[B, V, 3, S, S]`, gaze `[B, V, P*P]`, valid `[B, V]` -> foveated images.

    sigma: radius of the sharp region as a fraction of the image side.
    """
    b, v, c, s, _ = images.shape
    peak = gaze.argmax(-1)
    cy = ((peak // grid).float() + 0.5) * s / grid
    cx = ((peak % grid).float() + 0.5) * s / grid
    coords = torch.arange(s, device=images.device, dtype=torch.float32) + 0.5
    dy = (coords[None, None, :] - cy[..., None]) ** 2  # [B, V, S]
    dx = (coords[None, None, :] - cx[..., None]) ** 2
    mask = torch.exp(-(dy[..., :, None] + dx[..., None, :]) / (2 * (sigma * s) ** 2))  # [B, V, S, S]
    mask = torch.where(valid[..., None, None], mask, torch.ones_like(mask))[:, :, None]
    kernel = max(3, (s // 8) | 1)
    blurred = gaussian_blur(images.flatten(0, 1), [kernel, kernel], [s / 32.0, s / 32.0]).view_as(images)
    return mask * images + (1 - mask) * blurred
