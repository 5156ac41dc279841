"""The lean VLA: views + instruction + state -> an action chunk, with a language->view attention S.

    images [B, V, 3, S, S] --ViewEncoder--> V x P*P tokens --+
    task strings ----------Language-------> L tokens --------+--> fusion transformer (depth blocks)
    state [B, D] ----------Linear---------> 1 token ---------+            |
                                                                          v
`attention="readout"` (default):
      S_i = softmax(Q_lang K_i^T / sqrt(d))  with K_i the final block's keys of view i's tokens
      readout_i = S_i . V_i                   (V_i: the final block's output tokens of view i)
      context = [state token; language token; readout_1 .. readout_V] --> action head (L1 or flow)
  Vision reaches the head on two paths: the readouts (through S, which the KL regularises) and the
  fused state and language tokens, which attend to every visual token in every block (not regularised).

`attention="self"` (the paper's form):
      S_i = the final block's own attention rows from the language tokens to view i's tokens
            (its real queries and keys, renormalised over view i, averaged over language tokens)
      context = [state token; language token] --> action head
  Vision reaches the head only through the fused state and language tokens. The KL constrains the
  language tokens' attention over each view in the regularised block(s); the state token's attention,
  and how much attention the language tokens give to vision versus words, stay free.

`attention_layers="mean"` averages S over every block (readout: each block with its own Q_lang). S is
returned per head `[B, V, H, N]`; the KL takes the head mean or every head (`FitConfig.kl_heads`).

Normalisation (mean/std of state and action from the dataset's stats) lives in buffers, so a checkpoint
is self-contained and `select_action` takes raw observations.
"""

from __future__ import annotations

import functools
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gaze_train.attention import language_query, language_self_attention, readout, spatial_attention
from gaze_train.config import PolicyConfig
from gaze_train.model.heads import FlowHead, L1Head
from gaze_train.model.language import LearnedLanguage, MiniLMLanguage
from gaze_train.model.vision import ViewEncoder, to_canvas


class Block(nn.Module):
    """Pre-norm transformer block that also returns its keys (the ones its own attention used)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.dropout = dropout

    def forward(
        self, x: torch.Tensor, keep: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """x `[B, T, d]`, keep `[B, T]` -> (x out, normed input `[B, T, d]`, queries and keys
        `[B, H, T, dh]`: the ones its own attention used)."""
        b, t, d = x.shape
        h = self.norm1(x)
        q, k, v = self.qkv(h).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        p = self.dropout if self.training else 0.0
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=keep[:, None, None, :], dropout_p=p)
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, d))
        x = x + self.mlp(self.norm2(x))
        return x, h, q, k


class GazePolicy(nn.Module):
    head: FlowHead | L1Head
    state_mean: torch.Tensor  # buffers (registered by name below)
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor

    def __init__(self, cfg: PolicyConfig, stats: dict[str, dict[str, np.ndarray]] | None = None):
        super().__init__()
        cfg.check()
        self.cfg = cfg
        d, n_views = cfg.dim, len(cfg.cameras)
        self.vision = ViewEncoder(
            n_views, d, cfg.grid, cfg.patch_px, cfg.vision, cfg.vision_weights, cfg.freeze_vision_encoder
        )
        if cfg.language == "minilm":
            self.language: nn.Module = MiniLMLanguage(d, cfg.max_words)
        else:
            self.language = LearnedLanguage(cfg.vocab, d, cfg.max_words)
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.type_embed = nn.Parameter(torch.zeros(3, d))  # language, state, vision
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        if cfg.attention == "readout":  # the self form has no readout: nothing here exists for it
            n_queries = cfg.depth if cfg.attention_layers == "mean" else 1
            self.q_lang = nn.ModuleList(nn.Linear(d, d) for _ in range(n_queries))
            self.value = nn.Linear(d, d)
            self.read_proj = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d)
        context = d * (2 + n_views) if cfg.attention == "readout" else 2 * d
        if cfg.action_head == "flow":
            self.head = FlowHead(context, 2 * d, cfg.chunk, cfg.action_dim, cfg.flow_steps)
        else:
            self.head = L1Head(context, 2 * d, cfg.chunk, cfg.action_dim)
        for name, dim in (("state", cfg.state_dim), ("action", cfg.action_dim)):
            s = (stats or {}).get(f"observation.{name}" if name == "state" else name, {})
            mean = torch.as_tensor(np.asarray(s.get("mean", np.zeros(dim)), np.float32)).reshape(dim)
            std = torch.as_tensor(np.asarray(s.get("std", np.ones(dim)), np.float32)).reshape(dim)
            self.register_buffer(f"{name}_mean", mean)
            self.register_buffer(f"{name}_std", std.clamp_min(1e-3))
        self._queue: deque[torch.Tensor] = deque()
        self.last_attention: torch.Tensor | None = None

    # --- training path --------------------------------------------------------------------------------

    def encode(
        self, images: torch.Tensor, state: torch.Tensor, tasks: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(context `[B, C]`, attention S per head `[B, V, H, P*P]`) for canvas images in [0, 1]."""
        cfg = self.cfg
        lang, lang_keep = self.language(tasks)
        b, n_lang = lang.shape[:2]
        n_views, n_tok = images.shape[1], cfg.tokens_per_view
        vis = self.vision(images).flatten(1, 2)  # [B, V*N, d]
        st = self.state_proj((state - self.state_mean) / self.state_std)[:, None]
        x = torch.cat([lang + self.type_embed[0], st + self.type_embed[1], vis + self.type_embed[2]], dim=1)
        keep = torch.cat(
            [lang_keep, torch.ones(b, 1 + n_views * n_tok, dtype=torch.bool, device=x.device)], 1
        )

        first_vis = n_lang + 1
        used = range(cfg.depth) if cfg.attention_layers == "mean" else [cfg.depth - 1]
        maps: list[torch.Tensor] = []
        for i, block in enumerate(self.blocks):
            x, h, q, k = block(x, keep)
            if i in used:
                keys = k[:, :, first_vis:].unflatten(2, (n_views, n_tok))  # [B, H, V, N, dh]
                if cfg.attention == "self":
                    s = language_self_attention(q[:, :, :n_lang], keys, lang_keep)
                else:
                    q_proj = self.q_lang[i if cfg.attention_layers == "mean" else 0]
                    ql = q_proj(language_query(h[:, :n_lang], lang_keep))
                    s = spatial_attention(ql.view(b, cfg.heads, -1), keys)
                maps.append(s)
        attn = functools.reduce(torch.add, maps) / len(used)  # [B, V, H, N]

        x = self.norm(x)
        lang_out = language_query(x[:, :n_lang], lang_keep)
        parts = [x[:, n_lang], lang_out]
        if cfg.attention == "readout":
            values = (
                self.value(x[:, first_vis:]).view(b, n_views, n_tok, cfg.heads, -1).permute(0, 3, 1, 2, 4)
            )
            parts.append(self.read_proj(readout(attn, values)).flatten(1))  # [B, V * d]
        return torch.cat(parts, dim=1), attn

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_mean) / self.action_std

    def forward(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        tasks: list[str],
        action: torch.Tensor,
        action_is_pad: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The training path: (action loss in normalised units, attention S per head `[B, V, H, P*P]`).

        It is `forward` (not a helper) so that DistributedDataParallel sees the call and syncs gradients.
        """
        context, attn = self.encode(images, state, tasks)
        return self.head.loss(context, self.normalize_action(action).float(), action_is_pad), attn

    # --- inference --------------------------------------------------------------------------------------

    @torch.no_grad()
    def predict_chunk(
        self, images: torch.Tensor, state: torch.Tensor, tasks: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(actions `[B, H, A]` in dataset units, head-mean attention `[B, V, P*P]`) for canvas images."""
        context, attn = self.encode(images, state, tasks)
        actions = self.head.sample(context).float() * self.action_std + self.action_mean
        return actions, attn.mean(2)

    def reset(self) -> None:
        """Forget queued actions (call at the start of every episode)."""
        self._queue.clear()

    @torch.no_grad()
    def select_action(self, observation: dict) -> np.ndarray:
        """One action for one raw observation: `{camera key: HxWx3 uint8 or 3xHxW float, "observation.state": [D],
        "task": str}`. No gaze is needed or computed. Re-plans every `n_action_steps` steps."""
        if not self._queue:
            device = self.state_mean.device
            size, geometry = self.cfg.image_size, self.cfg.geometry
            views = [
                to_canvas(image_tensor(observation[key]).to(device), size, geometry)
                for key in self.cfg.cameras
            ]
            images = torch.stack(views)[None]
            state = torch.as_tensor(np.asarray(observation["observation.state"], np.float32), device=device)
            actions, attn = self.predict_chunk(images, state[None], [observation["task"]])
            self.last_attention = attn[0].cpu()
            self._queue.extend(actions[0, : self.cfg.n_action_steps].cpu())
        return self._queue.popleft().numpy()


def image_tensor(image: np.ndarray | torch.Tensor) -> torch.Tensor:
    """HxWx3 uint8 (numpy or torch) or 3xHxW float in [0, 1] -> 3xHxW float."""
    t = torch.as_tensor(np.asarray(image)) if not isinstance(image, torch.Tensor) else image
    if t.dtype == torch.uint8:
        return t.permute(2, 0, 1).float() / 255.0 if t.shape[-1] == 3 else t.float() / 255.0
    return t.float()
