"""The GLC network (Lai et al., BMVC 2022): an MViT-B 16x4 encoder with a global token, a Global-Local
Correlation block, and a transformer decoder that upsamples back to one gaze map per input frame.

Written from the paper's architecture description so that the official checkpoints load with strict key
matching. Module and parameter names are the checkpoint's (`blocks.0.attn.qkv`, `global_embed.bn_0`,
`decode_block1.attn.upsample_q`, ...). Token sequences always carry the global token first.

Shapes for the released config (input `(B, 3, 8, 256, 256)`):
    patch_embed            -> 4 x 64 x 64 tokens of 96
    blocks 0..15           -> 4 x 8 x 8 tokens of 768 (q pooled at blocks 1, 3, 14)
    global_fuse + concat   -> 1536
    decode_block1..4       -> 8 x 64 x 64 tokens of 96
    classifier             -> logits (B, 1, 8, 64, 64)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

Triple = tuple[int, int, int]


@dataclass(frozen=True)
class GLCConfig:
    """Architecture of a GLC network. The defaults are the released Ego4D / EGTEA Gaze+ model.

    Args:
        frames: input frames per clip (the output has one map per frame).
        size: input height and width after the short-side resize and centre crop.
        embed_dim: channels of the patch embedding.
        heads: attention heads of block 0.
        depth: number of encoder blocks.
        stage_starts: blocks that pool q by (1, 2, 2) and double channels and heads. The encoder
            features just before each of them feed the decoder's skip connections.
        kv_stride: key/value pooling stride of block 0; divided by the q stride at every stage start.
        decoder_heads: heads of decode_block1..4.
        mlp_ratio: hidden width of the MLPs relative to their reference width.
    """

    frames: int = 8
    size: int = 256
    embed_dim: int = 96
    heads: int = 1
    depth: int = 16
    stage_starts: tuple[int, ...] = (1, 3, 14)
    kv_stride: Triple = (1, 8, 8)
    decoder_heads: tuple[int, ...] = (8, 4, 4, 2)  # one per stage start, plus the last block
    mlp_ratio: float = 4.0
    patch_kernel: Triple = (3, 7, 7)
    patch_stride: Triple = (2, 4, 4)
    patch_padding: Triple = (1, 3, 3)

    @classmethod
    def small(cls) -> GLCConfig:
        """Same code, 5 narrow blocks and 64 px input: for tests and CPU fine-tuning."""
        return cls(
            size=64, embed_dim=16, heads=1, depth=5, stage_starts=(1, 3, 4), decoder_heads=(2, 2, 2, 1)
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GLCConfig:
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**values)

    def block_dims(self) -> list[tuple[int, int, int]]:
        """(dim_in, dim_out, heads) per encoder block: channels double at the block *before* a stage start
        (its MLP and skip projection widen), heads double at the stage start itself."""
        dims, dim, heads = [], self.embed_dim, self.heads
        for i in range(self.depth):
            if i in self.stage_starts:
                heads *= 2
            dim_out = dim * 2 if i + 1 in self.stage_starts else dim
            dims.append((dim, dim_out, heads))
            dim = dim_out
        return dims


def _grid(tokens: torch.Tensor, thw: Triple) -> torch.Tensor:
    """Local tokens `(B, T*H*W, C)` (any strides) -> `(B, C, T, H, W)` stored channels-last, the layout
    in which oneDNN's depthwise convolutions, pooling and trilinear upsampling run fastest; a token
    sequence is already that layout, so this is a view or at most one copy."""
    grid = tokens.unflatten(1, thw).permute(0, 4, 1, 2, 3)
    return grid.contiguous(memory_format=torch.channels_last_3d)


def _tokens(grid: torch.Tensor) -> tuple[torch.Tensor, Triple]:
    """The inverse of `_grid`: `(B, C, T, H, W)` channels-last -> `(B, T*H*W, C)` (a view) and its grid."""
    b, c, t, h, w = grid.shape
    return grid.permute(0, 2, 3, 4, 1).reshape(b, t * h * w, c), (t, h, w)


def _local_op(x: torch.Tensor, op: nn.Module, thw: Triple) -> tuple[torch.Tensor, Triple]:
    """Apply a 3-D op to the local tokens of `x` `(B, 1 + T*H*W, C)`; the global token passes by."""
    local, new_thw = _tokens(op(_grid(x[:, 1:], thw)))
    return torch.cat([x[:, :1], local], dim=1), new_thw


class Mlp(nn.Module):
    def __init__(self, dim_in: int, hidden: int, dim_out: int):
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class PooledAttention(nn.Module):
    """Multi-head attention whose q, k, v are depthwise-conv pooled per head (MViT v1), at width `dim`.

    `q_op` pools (encoder) or upsamples with a transposed conv (decoder, `upsample_q`); `q_stride=None`
    means q is not resampled. `mask="glc"` is the Global-Local Correlation: each local token attends only
    to itself and the global token, the global token only to itself.
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        q_stride: Triple | None,
        kv_stride: Triple,
        upsample_q: bool = False,
        mask: str | None = None,
    ):
        super().__init__()
        self.heads = heads
        head_dim = dim // heads
        self.mask = mask
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        self.q_stride = q_stride
        if q_stride is not None:
            if upsample_q:
                out_pad = (q_stride[0] - 1, q_stride[1] - 1, q_stride[2] - 1)
                self.upsample_q = nn.ConvTranspose3d(
                    head_dim,
                    head_dim,
                    3,
                    stride=q_stride,
                    padding=1,
                    output_padding=out_pad,
                    groups=head_dim,
                    bias=False,
                )
            else:
                self.pool_q = nn.Conv3d(
                    head_dim, head_dim, 3, stride=q_stride, padding=1, groups=head_dim, bias=False
                )
            self.norm_q = nn.LayerNorm(head_dim)
        self.pool_k = nn.Conv3d(
            head_dim, head_dim, 3, stride=kv_stride, padding=1, groups=head_dim, bias=False
        )
        self.norm_k = nn.LayerNorm(head_dim)
        self.pool_v = nn.Conv3d(
            head_dim, head_dim, 3, stride=kv_stride, padding=1, groups=head_dim, bias=False
        )
        self.norm_v = nn.LayerNorm(head_dim)

    def forward(self, x: torch.Tensor, thw: Triple) -> tuple[torch.Tensor, Triple]:
        b, n, c = x.shape
        qkv = self.qkv(x)  # (B, N, 3C): q, k, v, each heads x head_dim
        q_op = getattr(self, "upsample_q", None) or getattr(self, "pool_q", None)
        if q_op is None:
            q, q_thw = qkv[..., :c].unflatten(-1, (self.heads, -1)), thw
            k, v = self._pool(qkv[..., c:], [self.pool_k, self.pool_v], [self.norm_k, self.norm_v], thw)[0]
        elif q_op.stride == self.pool_k.stride and isinstance(q_op, nn.Conv3d):  # global_fuse: one conv
            ops, norms = [q_op, self.pool_k, self.pool_v], [self.norm_q, self.norm_k, self.norm_v]
            (q, k, v), q_thw = self._pool(qkv, ops, norms, thw)
        else:
            (q,), q_thw = self._pool(qkv[..., :c], [q_op], [self.norm_q], thw)
            k, v = self._pool(qkv[..., c:], [self.pool_k, self.pool_v], [self.norm_k, self.norm_v], thw)[0]
        # (B, N, heads, head_dim) -> (B, heads, N, head_dim) views: the fused kernel reads any strides
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        if self.mask == "glc":
            out = glc_attention(q, k, v)
        else:
            out = F.scaled_dot_product_attention(q, k, v)  # fused kernel; scale 1/sqrt(head_dim) as MViT
        # the fused kernel writes (B, N, heads, head_dim): transposing back and merging heads is a view
        out = out.transpose(1, 2).reshape(b, q.shape[2], c)
        return self.proj(out), q_thw

    def _pool(
        self,
        tokens: torch.Tensor,
        ops: Sequence[nn.Conv3d | nn.ConvTranspose3d],
        norms: Sequence[nn.Module],
        thw: Triple,
    ) -> tuple[list[torch.Tensor], Triple]:
        """Pool several of q, k, v (consecutive channel blocks of `tokens`, same stride) in ONE depthwise
        conv over all their heads, then layer-norm each: `[(B, 1 + L, heads, head_dim)]`.

        A head's conv is the same kernel for every head, so tiling the kernel over the heads and running
        one conv with a group per channel is the per-head conv of MViT with the heads in the channels:
        no per-head reshape copies, and channels-last in and out."""
        weight = torch.cat([op.weight.repeat(self.heads, 1, 1, 1, 1) for op in ops])
        op, grid = ops[0], _grid(tokens[:, 1:], thw)
        if isinstance(op, nn.ConvTranspose3d):
            pooled = F.conv_transpose3d(
                grid,
                weight,
                None,
                op.stride,
                cast(tuple[int, ...], op.padding),
                op.output_padding,
                weight.shape[0],
            )  # a transposed conv's padding is always a tuple (typed as a conv's, which may be a string)
        else:
            pooled = F.conv3d(grid, weight, None, op.stride, op.padding, groups=weight.shape[0])
        local, new_thw = _tokens(pooled)
        parts = torch.cat([tokens[:, :1], local], dim=1).unflatten(-1, (len(ops), self.heads, -1))
        return [norm(parts[:, :, i]) for i, norm in enumerate(norms)], new_thw


def glc_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Global-Local Correlation attention in O(N): for local token i a softmax over two logits,
    (q_i . k_i, q_i . k_global); the global token keeps its own value.

    Equal to the full softmax with every other logit masked out (tests/gaze_prep/test_glc.py checks it against
    that explicit form), without building the N x N matrix.
    """
    scale = q.shape[-1] ** -0.5
    self_logit = (q * k).sum(-1, keepdim=True) * scale  # (B, h, N, 1)
    global_logit = (q * k[:, :, :1]).sum(-1, keepdim=True) * scale
    w = torch.softmax(torch.cat([self_logit, global_logit], dim=-1), dim=-1)
    out = w[..., :1] * v + w[..., 1:] * v[:, :, :1]
    return torch.cat([v[:, :, :1], out[:, :, 1:]], dim=2)  # the global token attends only to itself


class EncoderBlock(nn.Module):
    """Pre-norm MViT block: attention at `dim_in`; the MLP and the skip projection widen to `dim_out`."""

    def __init__(
        self,
        dim_in: int,
        dim_out: int,
        heads: int,
        q_stride: Triple | None,
        kv_stride: Triple,
        mlp_ratio: float,
        mask: str | None = None,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim_in, eps=1e-6)
        self.attn = PooledAttention(dim_in, heads, q_stride, kv_stride, mask=mask)
        self.norm2 = nn.LayerNorm(dim_in, eps=1e-6)
        self.mlp = Mlp(dim_in, int(dim_in * mlp_ratio), dim_out)
        if dim_in != dim_out:
            self.proj = nn.Linear(dim_in, dim_out)
        # The residual follows q: max-pooled where q is pooled.
        self.pool_skip = nn.MaxPool3d((1, 3, 3), q_stride, (0, 1, 1)) if q_stride is not None else None

    def forward(self, x: torch.Tensor, thw: Triple) -> tuple[torch.Tensor, Triple]:
        attended, new_thw = self.attn(self.norm1(x), thw)
        skip = x if self.pool_skip is None else _local_op(x, self.pool_skip, thw)[0]
        x = skip + attended
        x_norm = self.norm2(x)
        if hasattr(self, "proj"):
            x = self.proj(x_norm)
        return x + self.mlp(x_norm), new_thw


class DecoderBlock(nn.Module):
    """Like EncoderBlock but q is upsampled (transposed conv) and the residual trilinearly."""

    def __init__(
        self, dim_in: int, dim_out: int, heads: int, q_stride: Triple, kv_stride: Triple, mlp_ratio: float
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim_in, eps=1e-6)
        self.attn = PooledAttention(dim_in, heads, q_stride, kv_stride, upsample_q=True)
        self.norm2 = nn.LayerNorm(dim_in, eps=1e-6)
        self.mlp = Mlp(dim_in, int(dim_out * mlp_ratio), dim_out)
        self.proj = nn.Linear(dim_in, dim_out)
        self.upsample_skip = nn.Upsample(scale_factor=q_stride, mode="trilinear")

    def forward(self, x: torch.Tensor, thw: Triple) -> tuple[torch.Tensor, Triple]:
        attended, new_thw = self.attn(self.norm1(x), thw)
        skip = _local_op(x, self.upsample_skip, thw)[0]
        x = skip + attended
        x_norm = self.norm2(x)
        return self.proj(x_norm) + self.mlp(x_norm), new_thw


class GlobalEmbed(nn.Module):
    """The global token, from the patch embedding before positional embedding: BN, ReLU, three strided
    3-D convs (BN + ReLU between), flattened in (C, T, H, W) order, one linear layer."""

    def __init__(self, dim: int, flat: int):
        super().__init__()
        self.relu = nn.ReLU()
        self.bn_0 = nn.BatchNorm3d(dim)
        self.proj_1 = nn.Conv3d(dim, dim, 3, stride=(1, 2, 2), padding=1)
        self.bn_1 = nn.BatchNorm3d(dim)
        self.proj_2 = nn.Conv3d(dim, dim, 3, stride=(1, 2, 2), padding=1)
        self.bn_2 = nn.BatchNorm3d(dim)
        self.proj_3 = nn.Conv3d(dim, dim, 3, stride=(1, 2, 2), padding=1)
        self.linear = nn.Linear(flat, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.bn_0(x))
        x = self.relu(self.bn_1(self.proj_1(x)))
        x = self.relu(self.bn_2(self.proj_2(x)))
        x = self.proj_3(x)
        return self.linear(x.flatten(1)).unsqueeze(1)


class PatchEmbed(nn.Module):
    def __init__(self, config: GLCConfig):
        super().__init__()
        self.proj = nn.Conv3d(
            3, config.embed_dim, config.patch_kernel, config.patch_stride, config.patch_padding
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class GLC(nn.Module):
    """`forward(x)` with x `(B, 3, T, S, S)` normalised frames returns logits `(B, 1, T, S/4, S/4)`.

    In eval mode on the CPU a batch runs as micro-batches of `cpu_micro_batch` clips (0: the batch in
    one pass). Which is faster depends on the CPU and its load: a clip's activations (16,384 tokens x 96
    channels at the first stage) already fill the caches, so on a quiet Xeon micro-batches of one clip
    were 1.23x faster at batch 4, while on a loaded EPYC the whole batch was. `annotate --source glc`
    therefore times both on the job's first batches and keeps the faster (`batch_shape.BatchShapePicker`).
    Each clip is computed on its own in eval mode (batch norm uses its running statistics), so the
    output is the same either way; on a GPU, and while training, the batch runs whole.
    """

    cpu_micro_batch: int = 1

    def __init__(self, config: GLCConfig | None = None):
        super().__init__()
        c = self.config = config or GLCConfig()
        t, h = c.frames // c.patch_stride[0], c.size // c.patch_stride[1]
        self.patch_thw: Triple = (t, h, h)
        self.patch_embed = PatchEmbed(c)
        flat = c.embed_dim * t * (h // 8) * (h // 8)
        self.global_embed = GlobalEmbed(c.embed_dim, flat)
        self.pos_embed_spatial = nn.Parameter(torch.zeros(1, h * h, c.embed_dim))
        self.pos_embed_temporal = nn.Parameter(torch.zeros(1, t, c.embed_dim))

        kv = list(c.kv_stride)
        self.blocks = nn.ModuleList()
        for i, (dim_in, dim_out, heads) in enumerate(c.block_dims()):
            q_stride = (1, 2, 2) if i in c.stage_starts else None
            if q_stride:
                kv = [max(s // q, 1) for s, q in zip(kv, q_stride, strict=True)]
            self.blocks.append(
                EncoderBlock(dim_in, dim_out, heads, q_stride, (kv[0], kv[1], kv[2]), c.mlp_ratio)
            )
        final_dim, final_heads = c.block_dims()[-1][1], c.block_dims()[-1][2]
        self.global_fuse = EncoderBlock(
            final_dim, final_dim, final_heads, (1, 1, 1), (1, 1, 1), c.mlp_ratio, mask="glc"
        )
        # GlobalLocalBlock keeps the residual unpooled even though q is conv-pooled at stride 1.
        self.global_fuse.pool_skip = None
        self.norm = nn.LayerNorm(final_dim * 2, eps=1e-6)

        # Decoder: back through the stages; each output is added to the encoder feature of that size.
        self.skip_blocks = [s - 1 for s in c.stage_starts]  # encoder outputs kept for the skips
        skip_dims = [c.block_dims()[i][1] for i in reversed(self.skip_blocks)]  # e.g. 768, 384, 192
        dims_out = [*skip_dims, c.embed_dim]
        dims_in = [final_dim * 2, *dims_out[:-1]]
        q_strides = [(1, 2, 2)] * len(c.stage_starts) + [(c.patch_stride[0], 1, 1)]
        for j, (d_in, d_out) in enumerate(zip(dims_in, dims_out, strict=True)):
            kv_j = (1, 2 ** (j + 1), 2 ** (j + 1))  # keys pooled to the same coarse grid at every block
            setattr(
                self,
                f"decode_block{j + 1}",
                DecoderBlock(d_in, d_out, c.decoder_heads[j], q_strides[j], kv_j, c.mlp_ratio),
            )
        self.classifier = nn.Conv3d(c.embed_dim, 1, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        micro = self.cpu_micro_batch
        if micro and not self.training and x.device.type == "cpu" and x.shape[0] > micro:
            return torch.cat([self._forward(part) for part in x.split(micro)])
        return self._forward(x)

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        # channels-last from the first conv on: its output then is already a token sequence
        patches = self.patch_embed(x.contiguous(memory_format=torch.channels_last_3d))  # (B, C, T, H, W)
        glob = self.global_embed(patches)  # built before the positional embedding
        tokens, thw = _tokens(patches)
        t, h, w = thw
        pos = self.pos_embed_spatial.repeat(1, t, 1) + torch.repeat_interleave(
            self.pos_embed_temporal, h * w, dim=1
        )
        x = torch.cat([glob, tokens + pos], dim=1)
        skips = [(x, thw)]
        for i, block in enumerate(self.blocks):
            x, thw = block(x, thw)
            if i in self.skip_blocks:
                skips.append((x, thw))
        fused, _ = self.global_fuse(x, thw)
        x = self.norm(torch.cat([x, fused], dim=2))
        for j in range(len(self.skip_blocks)):
            x, thw = getattr(self, f"decode_block{j + 1}")(x, thw)
            x = x + skips[-1 - j][0]
        x, thw = getattr(self, f"decode_block{len(self.skip_blocks) + 1}")(x, thw)
        first = F.interpolate(_grid(skips[0][0][:, 1:], skips[0][1]), size=thw, mode="trilinear")
        return self.classifier(_grid(x[:, 1:], thw) + first)


def heatmaps_from_logits(logits: torch.Tensor, temperature: float = 2.0) -> torch.Tensor:
    """Per-frame spatial softmax of `(B, 1, T, H, W)` logits -> `(B, T, H, W)` maps summing to 1."""
    b, _, t, h, w = logits.shape
    return torch.softmax(logits.reshape(b, t, h * w).float() / temperature, dim=-1).reshape(b, t, h, w)
