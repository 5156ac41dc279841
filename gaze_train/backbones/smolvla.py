"""Gaze adapter for lerobot 0.6.1's SmolVLA (`lerobot.policies.smolvla`), used unmodified.

Where SmolVLA computes attention: `SmolVLMWithExpertModel.eager_attention_forward(mask, B, head_dim, q,
k, v)`, a bound method its layer loop looks up on every call (`get_attention_interface`); it does not
return the probabilities and is not told the layer. So the adapter shadows, on the one instance, that
method and the two per-layer methods that call it (`forward_attn_layer`, `forward_cross_attn_layer`, which
do receive `layer_idx`), and recomputes softmax(Q K^T / sqrt(d)) in float32 for the rows it needs from the
very q and k the layer passes. The original functions still compute the layer's output.

Prefix token layout (`VLAFlowMatching.embed_prefix`): per camera, in `config.image_features` order,
[2 special tokens if `add_image_special_tokens`] P x P image tokens (row-major after the connector's
pixel shuffle) [1 special token], then the language tokens (right-padded), then one state token; the
action expert's chunk follows in training. Images reach SigLIP through `resize_with_pad`, which pads left
and top (geometry `pad-bottomright`) onto a `resize_imgs_with_padding` square of side W, so P = W / patch
/ scale: 8 at lerobot's 512 px, 10 at 640 px. The adapter derives P from that setting and checks the
prefix length the layer sees against the layout, refusing a mismatch rather than reading wrong columns.

Rows: with `gaze_rows=task-text` (the default) only the instruction's own tokens, not the `\\n` lerobot's
`NewLineTaskProcessorStep` appends (SmolVLM's tokenizer gives it a token) nor padding; the adapter finds
them by re-tokenising the batch's `task` prompts with offsets (`task_text.task_rows`), so the stock
preprocessor serves. `all-lang` keeps every real language token.

What each `gaze_layer` touches (see docs/design-notes.md): the expert reads each VLM layer's keys and
values, computed from the previous layer's output, so the last layer's own output is unused; `last` trains
the keys the expert reads (and the layers below), `penultimate` a layer whose output is on the action
path, `expert` the expert's own queries over the image keys.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from gaze_common.patches import Geometry
from gaze_train.backbone_registry import BACKBONES, Backbone
from gaze_train.backbones.base import (
    AttentionCapture,
    Processor,
    Stats,
    TokenLayout,
    attention_probs,
    camera_attention,
)
from gaze_train.backbones.task_text import task_rows
from gaze_train.backbones.trainable import LerobotTrainable
from gaze_train.choices import GazeLayer, GazeRows
from gaze_train.errors import ConfigError

if TYPE_CHECKING:
    from gaze_train.config import PolicyConfig

GEOMETRY = BACKBONES[Backbone.smolvla].geometry  # lerobot's resize_with_pad pads left and top
LANG_TOKENS = "observation.language.tokens"
LANG_MASK = "observation.language.attention_mask"


def tokens_per_side(side: int, patch_size: int, scale_factor: int) -> int:
    """Image tokens per side of a camera's `side` px square: SigLIP's patch grid shrunk by the connector's
    pixel shuffle. A side that is not a multiple of patch x scale is refused: SigLIP would drop the edge
    pixels (or the shuffle fail), and the gaze grid would no longer tile the canvas."""
    unit = patch_size * scale_factor
    if side % unit:
        raise ConfigError(
            f"SmolVLA: resize_imgs_with_padding={side} px is not a multiple of {unit} px (SigLIP's "
            f"{patch_size} px patches x the pixel shuffle's {scale_factor}); use e.g. {max(1, side // unit) * unit}"
        )
    return side // unit


def image_side(config: Any) -> int:
    """The side of the square images SigLIP gets: `resize_imgs_with_padding` (lerobot's (width, height)),
    or, without it, the frames as they are, which must then be one square size."""
    size = config.resize_imgs_with_padding
    if size is not None:
        width, height = size
        if width != height:
            raise ConfigError(
                f"SmolVLA: resize_imgs_with_padding={tuple(size)} is not square; SmolVLM's pixel shuffle "
                f"needs square images, e.g. ({width}, {width})"
            )
        return int(width)
    shapes = {tuple(f.shape[-2:]) for f in config.image_features.values()}
    if len(shapes) != 1 or len({*next(iter(shapes))}) != 1:
        raise ConfigError(
            f"SmolVLA: resize_imgs_with_padding=None passes frames as they are, and these are not one square "
            f"size ({', '.join(f'{h}x{w}' for h, w in sorted(shapes))}); set resize_imgs_with_padding"
        )
    return int(next(iter(shapes))[0])


def policy_tokens_per_side(policy: Any) -> int:
    vlm_cfg = policy.model.vlm_with_expert.config
    side = image_side(policy.config)
    return tokens_per_side(side, vlm_cfg.vision_config.patch_size, vlm_cfg.scale_factor)


def geometry_of(policy: Any) -> Geometry:
    """`resize_with_pad` places frames bottom-right; without it SigLIP gets frames as they are (square)."""
    return GEOMETRY if policy.config.resize_imgs_with_padding is not None else Geometry.stretch


class SmolVLAAttention:
    """Captures S `[B, V, H, N]` (per head) of one SmolVLAPolicy at `layer` during its forward.

    `cameras`: the policy's image keys (e.g. "observation.images.front") in the sidecar's order.
    Use: `with adapter.capturing(batch): loss, out = policy.forward(batch)`, then `adapter.attention()`.
    """

    def __init__(
        self,
        policy: Any,
        cameras: list[str],
        layer: GazeLayer | str = BACKBONES[Backbone.smolvla].gaze_layer,
        rows: GazeRows | str = GazeRows.task_text,
    ) -> None:
        self.policy = policy
        self.vlm = policy.model.vlm_with_expert
        self.layer = GazeLayer(layer)
        self.rows = GazeRows(rows)
        self.cameras = list(cameras)
        self.grid = policy_tokens_per_side(policy)
        self.geometry = geometry_of(policy)
        n = self.vlm.num_vlm_layers
        if self.layer is GazeLayer.penultimate and n < 2:
            raise ConfigError("gaze_layer=penultimate needs a VLM of at least 2 layers")
        if self.layer is GazeLayer.expert:
            models = [self.vlm.get_vlm_model().text_model, self.vlm.lm_expert]
            expert_layers = self.vlm.get_model_layers(models)[1]
            self.layer_idx = max(i for i, e in enumerate(expert_layers) if e is not None)
        else:
            self.layer_idx = n - 1 if self.layer is GazeLayer.last else n - 2
        self.capture = AttentionCapture(f"SmolVLA layer {self.layer_idx} ({self.layer})")
        self._call: dict[str, Any] | None = None  # the layer call in progress
        self._rows: torch.Tensor | None = None
        self._layout: TokenLayout | None = None
        self._prefix_len = 0  # what the layout expects the layer's prefix to be
        self._install()

    # --- wrapping ---------------------------------------------------------------------------------------

    def _install(self) -> None:
        vlm = self.vlm
        if getattr(vlm, "_gaze_adapter", None) is not None:
            raise ConfigError("this SmolVLA already has a gaze adapter")
        vlm._gaze_adapter = self
        attn_layer, cross_layer = vlm.forward_attn_layer, vlm.forward_cross_attn_layer
        eager = vlm.eager_attention_forward

        def forward_attn_layer(
            model_layers: Any, inputs_embeds: list[Any], layer_idx: int, *args: Any, **kwargs: Any
        ) -> Any:
            prefix = inputs_embeds[0].shape[1] if inputs_embeds[0] is not None else 0
            with self._in_layer(layer_idx, "self", prefix):
                return attn_layer(model_layers, inputs_embeds, layer_idx, *args, **kwargs)

        def forward_cross_attn_layer(
            model_layers: Any, inputs_embeds: list[Any], layer_idx: int, *args: Any, **kwargs: Any
        ) -> Any:
            prefix = inputs_embeds[0].shape[1] if inputs_embeds[0] is not None else 0
            with self._in_layer(layer_idx, "cross", prefix):
                return cross_layer(model_layers, inputs_embeds, layer_idx, *args, **kwargs)

        def eager_attention_forward(
            attention_mask: torch.Tensor,
            batch_size: int,
            head_dim: int,
            q: torch.Tensor,
            k: torch.Tensor,
            v: torch.Tensor,
        ) -> Any:
            if (
                self.capture.should_compute
                and self._call is not None
                and self._call["layer"] == self.layer_idx
            ):
                self._offer(attention_mask, head_dim, q, k)
            if self._call is not None:
                self._call["n"] += 1
            return eager(attention_mask, batch_size, head_dim, q, k, v)

        vlm.forward_attn_layer = forward_attn_layer
        vlm.forward_cross_attn_layer = forward_cross_attn_layer
        vlm.eager_attention_forward = eager_attention_forward

    @contextmanager
    def _in_layer(self, layer_idx: int, kind: str, prefix: int) -> Iterator[None]:
        self._call = {"layer": layer_idx, "kind": kind, "prefix": prefix, "n": 0}
        try:
            yield
        finally:
            self._call = None

    def _offer(self, mask: torch.Tensor, head_dim: int, q: torch.Tensor, k: torch.Tensor) -> None:
        """q `[B, Lq, H, d]`, k `[B, Lk, Hkv, d]` as the layer passes them (RoPE applied)."""
        call, layout, rows = self._call, self._layout, self._rows
        if call is None or layout is None or rows is None or call["prefix"] == 0:
            return  # the inference passes (cached prefix or suffix only) are not regularised
        prefix = call["prefix"]
        if prefix != self._prefix_len:
            raise ConfigError(
                f"SmolVLA: the prefix has {prefix} tokens, the gaze layout expects {self._prefix_len} "
                f"({self.grid}x{self.grid} image tokens per camera, from resize_imgs_with_padding="
                f"{self.policy.config.resize_imgs_with_padding}): S would read the wrong columns; check "
                "resize_imgs_with_padding against the frames and the VLM's vision config"
            )
        if self.layer is GazeLayer.expert:
            if call["kind"] == "cross":
                if call["n"] != 1:  # the first call of a cross layer is the prefix's self-attention
                    return
                q_rows, sel = q, torch.ones(q.shape[:2], dtype=torch.bool, device=q.device)
                keep = mask
            else:  # a self-attention layer: the expert's rows follow the prefix
                q_rows = q[:, prefix:]
                sel = torch.ones(q_rows.shape[:2], dtype=torch.bool, device=q.device)
                keep = mask[:, prefix:]
        else:
            if call["kind"] == "cross" and call["n"] != 0:  # the second call is the expert's
                return
            start, stop = self._lang_span
            q_rows, sel, keep = q[:, start:stop], rows, mask[:, start:stop]
        groups = q.shape[2] // k.shape[2]
        k_full = k.repeat_interleave(groups, dim=2)
        probs = attention_probs(
            q_rows.transpose(1, 2), k_full.transpose(1, 2), keep[:, :, : k.shape[1]], head_dim**-0.5
        )
        self.capture.offer((probs, sel))

    # --- one step ---------------------------------------------------------------------------------------

    def layout_of(self, batch: dict[str, torch.Tensor]) -> tuple[TokenLayout, tuple[int, int]]:
        """Image key columns per camera (sidecar order) and the language rows' span, for this batch."""
        cfg = self.policy.config
        present = [key for key in cfg.image_features if key in batch]
        missing = [c for c in self.cameras if c not in present]
        if missing:
            raise ConfigError(f"the batch has no image {missing[0]!r} (images: {', '.join(present)})")
        n_tok = self.grid * self.grid
        before, after = (2, 1) if cfg.add_image_special_tokens else (0, 0)
        per_image = before + n_tok + after
        n_empty = min(cfg.empty_cameras, len(cfg.image_features) - len(present))
        starts = {key: i * per_image + before for i, key in enumerate(present)}
        cols = tuple((starts[c], starts[c] + n_tok) for c in self.cameras)
        lang_start = (len(present) + n_empty) * per_image
        return TokenLayout(cols, self.grid), (lang_start, lang_start + batch[LANG_TOKENS].shape[1])

    def prefix_length(self, batch: dict[str, torch.Tensor]) -> int:
        """The prefix `embed_prefix` builds: images, language, the state token(s), padded to
        `prefix_length` when that is longer."""
        state = batch["observation.state"]
        n_state = 1 if state.dim() == 2 else state.shape[1]
        return max(self._lang_span[1] + n_state, self.policy.config.prefix_length)

    def query_rows(self, batch: dict[str, Any]) -> torch.Tensor:
        """bool `[B, L]` over the language tokens: the instruction's (`task-text`) or every real one."""
        real = batch[LANG_MASK].bool()
        if self.rows is GazeRows.all_lang:
            return real
        prompts = batch.get("task")
        if prompts is None:
            raise ConfigError(
                "gaze_rows=task-text needs the batch's 'task' prompts (lerobot's preprocessor keeps them); "
                "pass gaze_rows=all-lang"
            )
        cfg = self.policy.config
        rows = task_rows(
            self.vlm.processor.tokenizer,
            [prompts] if isinstance(prompts, str) else prompts,
            "smolvla",
            ids=batch[LANG_TOKENS],
            max_length=cfg.tokenizer_max_length,
            truncation=True,
            padding=cfg.pad_language_to,
            padding_side="right",
        )
        return rows.to(real.device) & real

    @contextmanager
    def capturing(self, batch: dict[str, Any]) -> Iterator[None]:
        """Arm the capture for one forward pass of `policy.forward(batch)` (a preprocessed batch)."""
        self._layout, self._lang_span = self.layout_of(batch)
        self._prefix_len = self.prefix_length(batch)
        self._rows = self.query_rows(batch)
        self.capture.arm()
        try:
            yield
        except BaseException:
            self.capture.close()
            raise

    def attention(self) -> torch.Tensor:
        """S of the armed forward pass per head, `[B, V, H, N]`, float32."""
        probs, rows = self.capture.take()
        assert self._layout is not None
        return camera_attention(probs, rows, self._layout)


# --- `gaze-train fit --policy smolvla` -----------------------------------------------------------------


def prepare_config(p: PolicyConfig) -> None:
    """Fix the token geometry a SmolVLA run tokenises with: P x P per camera of a square canvas placed
    bottom-right (what lerobot's resize_with_pad gives; at that size it is then a no-op). The side is the
    VLM's image size (512 px: 8 x 8), or `resize_imgs_with_padding` when the run's lerobot fields set it."""
    if not p.vlm:
        raise ConfigError("--policy smolvla needs --vlm DIR (a local SmolVLM directory: config + processor)")
    if not (Path(p.vlm) / "config.json").is_file():  # else transformers' hub lookup, a traceback offline
        raise ConfigError(f"--vlm {p.vlm}: not a local SmolVLM directory (no config.json there)")
    from types import SimpleNamespace

    from transformers import AutoConfig

    vlm_cfg = AutoConfig.from_pretrained(p.vlm)
    v = vlm_cfg.vision_config
    resize = p.lerobot.get("resize_imgs_with_padding") or (v.image_size, v.image_size)
    side = image_side(SimpleNamespace(resize_imgs_with_padding=resize))
    p.grid = tokens_per_side(side, v.patch_size, vlm_cfg.scale_factor)
    p.patch_px = side // p.grid
    p.geometry = GEOMETRY


class SmolVLATrainable(LerobotTrainable):
    """lerobot's SmolVLAPolicy behind the trainer's policy contract (`trainable.LerobotTrainable`), its
    batches through SmolVLA's own preprocessor (tokeniser, mean/std normaliser)."""

    def lerobot_classes(self) -> tuple[Any, Any]:
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

        return SmolVLAConfig, SmolVLAPolicy

    def config_fields(self, size: int) -> dict[str, Any]:
        return dict(
            vlm_model_name=self.cfg.vlm, load_vlm_weights=False, resize_imgs_with_padding=(size, size)
        )

    def make_adapter(self) -> SmolVLAAttention:
        return SmolVLAAttention(self.policy, self.cfg.cameras, self.cfg.attention_layer)

    def _build_processors(self) -> tuple[Processor, Processor]:
        from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

        return make_smolvla_pre_post_processors(self.policy.config, dataset_stats=self.buffered_stats())


def build_policy(cfg: PolicyConfig, stats: Stats | None = None) -> SmolVLATrainable:
    return SmolVLATrainable(cfg, stats)
