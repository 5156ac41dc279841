"""Per-view visual tokens on exactly the sidecar's P x P grid.

`to_canvas` places a camera frame on the square image the tokens tile, by the same rule gaze-prep used
to project gaze onto patches (`gaze_common.patches.canvas_box`): token (r, c) of the policy sees the pixels
whose gaze mass is `G[r * P + c]`. Training batches and `select_action` both go through it.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from gaze_common.errors import load_refusal
from gaze_common.patches import Geometry, canvas_box
from gaze_train.choices import VisionTrunk
from gaze_train.errors import ConfigError


def to_canvas(
    images: torch.Tensor, size: int, geometry: Geometry | str, antialias: bool = True
) -> torch.Tensor:
    """Float images `[..., 3, h, w]` in [0, 1] -> `[..., 3, size, size]` by the token geometry.

    `antialias=False` is plain bilinear, the filter of lerobot's `resize_with_pad` (SmolVLA) and
    `resize_with_pad_torch` (Pi0 / Pi0.5): a lerobot backbone trains on the pixels lerobot's own
    preprocessing gives it at deployment (the tests check they are the same pixels)."""
    *lead, c, h, w = images.shape
    x = images.reshape(-1, c, h, w).float()
    box = canvas_box((h, w), size, geometry)
    x = _resize(x, box.height, box.width, antialias)
    out = F.pad(x, (box.left, size - box.width - box.left, box.top, size - box.height - box.top))
    return out.reshape(*lead, c, size, size)


def _resize(x: torch.Tensor, h: int, w: int, antialias: bool) -> torch.Tensor:
    if x.shape[-2:] == (h, w):
        return x
    return F.interpolate(x, size=(h, w), mode="bilinear", antialias=antialias, align_corners=False)


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine positions `[grid * grid, dim]` (row-major, like the sidecar's patches)."""
    quarter = dim // 4
    freq = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float32) / quarter))
    ys, xs = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    parts = []
    for coord in (ys.flatten(), xs.flatten()):
        angle = coord[:, None].float() * freq[None, :]
        parts += [angle.sin(), angle.cos()]
    pos = torch.cat(parts, dim=1)
    return F.pad(pos, (0, dim - pos.shape[1]))


class PatchTrunk(nn.Module):
    """One token per `patch_px` square: a stride-2 conv stem, then a patchifying conv. Cheap enough to
    train on CPU: a full-resolution stem made a demo-sized training step about 7x slower."""

    def __init__(self, dim: int, patch_px: int):
        super().__init__()
        width = min(32, dim)
        stride = 2 if patch_px % 2 == 0 else 1
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, stride=stride, padding=1), nn.GELU())
        self.patchify = nn.Conv2d(width, dim, patch_px // stride, stride=patch_px // stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.patchify(self.stem(x))


class ResNetTrunk(nn.Module):
    """torchvision ResNet-18 up to layer3 (stride 16), pooled to the grid; weights from a local file."""

    mean: torch.Tensor  # ImageNet's normalisation (buffers)
    std: torch.Tensor

    def __init__(self, dim: int, grid: int, weights: str | None, frozen: bool = False):
        super().__init__()
        import torchvision

        net = torchvision.models.resnet18(weights=None)
        if weights:
            path = Path(weights)
            if not path.is_file():
                raise ConfigError(f"{path}: no such ResNet-18 weights file")
            try:
                state = torch.load(path, map_location="cpu", weights_only=True)
            except Exception as exc:  # unpickling errors come in many types
                raise ConfigError(f"{path}: not loadable ResNet-18 weights: {load_refusal(exc)}")
            net.load_state_dict(state)
        self.body = nn.Sequential(
            net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3
        )
        self.body.requires_grad_(not (frozen and weights))  # random weights are never frozen
        self.grid = grid
        self.proj = nn.Conv2d(256, dim, 1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = self.body((x - self.mean) / self.std)
        return self.proj(F.adaptive_avg_pool2d(feats, self.grid))


class ViewEncoder(nn.Module):
    """Images `[B, V, 3, S, S]` -> tokens `[B, V, P*P, dim]`: shared trunk, 2-D positions, view embedding."""

    def __init__(
        self,
        n_views: int,
        dim: int,
        grid: int,
        patch_px: int,
        trunk: VisionTrunk,
        weights: str | None,
        frozen: bool = False,
    ):
        """`frozen` keeps a pretrained trunk's weights fixed (the patch trunk is never pretrained)."""
        super().__init__()
        if trunk is VisionTrunk.resnet18:
            self.trunk: nn.Module = ResNetTrunk(dim, grid, weights, frozen)
        elif trunk is VisionTrunk.efficientnet_lite0:
            from gaze_train.model.efficientnet import EfficientNetLiteTrunk

            self.trunk = EfficientNetLiteTrunk(dim, grid, frozen)
        else:
            self.trunk = PatchTrunk(dim, patch_px)
        self.grid = grid
        self.norm = nn.LayerNorm(dim)
        self.view_embed = nn.Parameter(torch.randn(n_views, dim) / math.sqrt(dim))
        self.register_buffer("pos", sincos_2d(grid, dim), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, v = images.shape[:2]
        fmap = self.trunk(images.flatten(0, 1))  # [B*V, dim, P, P]
        if fmap.shape[-2:] != (self.grid, self.grid):
            raise ConfigError(f"vision trunk gave a {tuple(fmap.shape[-2:])} grid, expected {self.grid}")
        tokens = self.norm(fmap.flatten(2).transpose(1, 2)) + self.pos
        return tokens.view(b, v, self.grid * self.grid, -1) + self.view_embed[None, :, None, :]
