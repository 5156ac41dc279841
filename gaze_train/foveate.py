"""The paper's foveated comparison: gaze shapes the input instead of the attention.

Each view is blurred except for a Gaussian region around its gaze peak, so the policy sees detail only
where the gaze source looked. The peak is the centroid of the tokens tied at the gaze's maximum (one
token, unless the row has ties: an argmax would pick the lowest, top-left, index). Views without a valid
gaze estimate stay sharp, and so do views whose gaze is flat (the same mass on every token that has any,
e.g. uniform gaze): a flat row has no peak. Gaze exists only in training data, so this is a
training-time input transform; inference sees the plain images.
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
    # the peak: the centroid of the tokens tied at the maximum (one token unless the gaze has ties)
    at_max = torch.isclose(gaze, gaze.amax(-1, keepdim=True), rtol=1e-3, atol=0.0).float()
    token = torch.arange(gaze.shape[-1], device=gaze.device)
    n_max = at_max.sum(-1)
    cy = ((at_max * (token // grid + 0.5)).sum(-1) / n_max) * s / grid
    cx = ((at_max * (token % grid + 0.5)).sum(-1) / n_max) * s / grid
    # a flat row (every token with mass tied at the maximum) has no peak: the view stays sharp
    valid = valid & ((n_max < (gaze > 0).sum(-1)) | (n_max == 1))
    coords = torch.arange(s, device=images.device, dtype=torch.float32) + 0.5
    dy = (coords[None, None, :] - cy[..., None]) ** 2  # [B, V, S]
    dx = (coords[None, None, :] - cx[..., None]) ** 2
    mask = torch.exp(-(dy[..., :, None] + dx[..., None, :]) / (2 * (sigma * s) ** 2))  # [B, V, S, S]
    mask = torch.where(valid[..., None, None], mask, torch.ones_like(mask))[:, :, None]
    kernel = max(3, (s // 8) | 1)
    blurred = gaussian_blur(images.flatten(0, 1), [kernel, kernel], [s / 32.0, s / 32.0]).view_as(images)
    return mask * images + (1 - mask) * blurred
