"""Gaze adapter for lerobot 0.6.1's Pi0 and Pi0.5 (`PI0Policy`, `PI05Policy`), unmodified.

Where the attention is. Both policies run one joint pass over [prefix; suffix] per layer in
`modeling_pi0(5).compute_layer_complete`: layer i's PaliGemma q/k/v for the prefix (per camera 256 SigLIP
tokens = 16 x 16 from 224 px / 14 px patches, then the language tokens) are concatenated with the action
expert's layer-i q/k/v for the suffix (Pi0: state token + action tokens; Pi0.5: action tokens), and
transformers' Gemma `eager_attention_forward(module, q, k, v, mask, scaling)` is called with the PaliGemma
layer's `self_attn` as `module`. lerobot looks that function up on the `modeling_gemma` module at call time,
so `capturing()` swaps in a wrapper for the forward pass that, for the target layer's module only,
keeps that call's q, k and mask in the shared first-capture `AttentionCapture` (gradient checkpointing
re-runs the layer in backward; those calls are ignored). `attention()` then recomputes softmax(q k^T *
scaling) in float32 for the query rows the KL needs (Gemma returns its probabilities in the query dtype,
bf16 under bf16).

What each `gaze_layer` regularises (see `base.GazeLayer`):
- `last`: the language queries of the last PaliGemma layer L over the image keys. The expert reads layer
  L's image keys and values, computed from layer L-1's output; layer L's own prefix output only reaches
  the final norm, which nothing uses. So the KL trains layer L's q/k projections and every layer below
  (through the image keys the expert reads), not the action path's readout itself.
- `penultimate`: the same at layer L-1, whose output is on the action path (it makes layer L's K/V).
- `expert`: the action tokens' queries (the expert's last-layer q_proj) over layer L's image keys: the
  attention the action prediction actually reads the images through.

Rows. Language rows are the real (non-padding) tokens of the prompt; with `gaze_rows=task-text` only the
tokens of the instruction itself: Pi0 drops BOS and the `\\n` lerobot appends, Pi0.5 also drops its
`State: <digits>;\\nAction: ` part. Which tokens those are is known only to the tokenizer, so the
preprocessor's tokenizer step (`GazeTokenizerProcessorStep`, a `TokenizerProcessorStep` that also writes
`TASK_ROWS` from the tokenizer's character offsets) marks them; `make_pi_processors` builds lerobot's own
pipeline with it. Columns: each sidecar camera's 256 image tokens, row-major like the sidecar's 16 x 16
grid, at the camera's place in the order `PI0Policy._preprocess_images` stacks them (cameras present in
the batch in `config.image_features` order, then the missing ones). Frames are letterboxed centred by
`resize_with_pad_torch`: annotate with `--patch-grid 16 --geometry pad-center`.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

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
from gaze_train.errors import ConfigError, GazeTrainError

if TYPE_CHECKING:
    from gaze_train.config import PolicyConfig

# The facts of the backbone (gaze_train.backbone_registry); Pi0.5's are the same.
_FACTS = BACKBONES[Backbone.pi0]
assert _FACTS.canvas is not None
GEOMETRY, GRID, CANVAS = _FACTS.geometry, _FACTS.grid, _FACTS.canvas
KINDS = ("pi0", "pi05")
OBS_LANGUAGE_TOKENS = "observation.language.tokens"
OBS_LANGUAGE_ATTENTION_MASK = "observation.language.attention_mask"
# Written by GazeTokenizerProcessorStep: bool [B, L], True on the tokens of the instruction text.
TASK_ROWS = "observation.language.task_rows"
GAZE_TOKENIZER_STEP = "gaze_pi_tokenizer_processor"  # its registry name in saved pipelines


def gaze_tokenizer_step_class() -> type[Any]:
    """`TokenizerProcessorStep` that also writes TASK_ROWS (a class built on first use: lerobot imports
    transformers, which `--help` paths must not pay for)."""
    global _GAZE_STEP
    if _GAZE_STEP is not None:
        return _GAZE_STEP
    from dataclasses import dataclass as _dataclass

    from lerobot.processor import ProcessorStepRegistry, TokenizerProcessorStep

    @ProcessorStepRegistry.register(name=GAZE_TOKENIZER_STEP)
    @_dataclass
    class GazeTokenizerProcessorStep(TokenizerProcessorStep):
        """lerobot's tokenizer step, plus the instruction-token mask the gaze adapter keeps rows by."""

        prompt_kind: str = "pi0"

        def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
            new = super().observation(observation)
            prompts = self.get_task(self.transition)
            rows = task_rows(
                self.input_tokenizer,
                prompts,
                self.prompt_kind,
                max_length=self.max_length,
                truncation=self.truncation,
                padding=self.padding,
                padding_side=self.padding_side,
            )
            new[TASK_ROWS] = rows.to(new[OBS_LANGUAGE_TOKENS].device)
            return new

        def get_config(self) -> dict[str, Any]:
            return {**super().get_config(), "prompt_kind": self.prompt_kind}

    _GAZE_STEP = GazeTokenizerProcessorStep
    return _GAZE_STEP


_GAZE_STEP: Any = None


def make_pi_processors(
    config: Any, dataset_stats: dict[str, Any] | None, tokenizer: Any
) -> tuple[Processor, Processor]:
    """lerobot's own Pi0 / Pi0.5 pre/post-processor factory with the PaliGemma tokenizer named by the caller
    and the tokenizer step writing TASK_ROWS; every other step is lerobot's.

    `tokenizer`: a local tokenizer directory or hub id (recorded in the saved pipeline, so it reloads), or
    a tokenizer object (tests). lerobot hard-codes `google/paligemma-3b-pt-224`, a download when not cached.
    """
    kind = config.type.removeprefix("gaze_")
    if kind == "pi0":
        from lerobot.policies.pi0 import processor_pi0 as module

        factory = module.make_pi0_pre_post_processors
    elif kind == "pi05":
        from lerobot.policies.pi05 import processor_pi05 as module

        factory = module.make_pi05_pre_post_processors
    else:
        raise ConfigError(f"make_pi_processors: a pi0 or pi05 config expected, got {config.type!r}")
    step_cls = gaze_tokenizer_step_class()
    source = (
        {"tokenizer_name": str(tokenizer)}
        if isinstance(tokenizer, str | os.PathLike)
        else {"tokenizer": tokenizer}
    )

    def tokenizer_step(tokenizer_name: str | None = None, **kwargs: Any) -> Any:
        return step_cls(prompt_kind=kind, **source, **kwargs)

    saved = module.TokenizerProcessorStep
    module.TokenizerProcessorStep = tokenizer_step
    try:
        return factory(config, dataset_stats)
    finally:
        module.TokenizerProcessorStep = saved


# --- capture ------------------------------------------------------------------------------------------


@dataclass
class _Captured:
    """The target layer's own inputs to Gemma's attention, as lerobot passed them (post-RoPE)."""

    module: Any
    query: torch.Tensor  # [B, H, L, d]
    key: torch.Tensor  # [B, kv_heads, L, d]
    mask: torch.Tensor  # [B, 1, L, L], 0 where attending is allowed
    scaling: float


class PiAttention:
    """Attention S of a lerobot Pi0 / Pi0.5 over each sidecar camera's 16 x 16 image tokens.

    `cameras`: the policy's image keys in the sidecar's order. Use: `with adapter.capturing(batch):
    loss, info = policy.forward(batch)` (a preprocessed batch), then `adapter.attention()` -> per head
    `[B, V, H, N]`, float32, each row a distribution over one camera's tokens.
    """

    def __init__(
        self,
        policy: Any,
        cameras: Sequence[str],
        layer: GazeLayer | str = GazeLayer.last,
        rows: GazeRows | str = GazeRows.task_text,
    ):
        kind = policy.config.type.removeprefix("gaze_")
        if kind not in KINDS:
            raise ConfigError(f"PiAttention: a pi0 or pi05 policy expected, got {kind!r}")
        self.policy, self.kind = policy, kind
        self.cameras = list(cameras)
        self.layer, self.rows = GazeLayer(layer), GazeRows(rows)
        missing = [c for c in self.cameras if c not in policy.config.image_features]
        self._layout: TokenLayout | None = None
        self._rows: torch.Tensor | None = None
        if missing:
            raise ConfigError(
                f"sidecar cameras {missing} are not image inputs of the {kind} policy "
                f"({', '.join(policy.config.image_features)})"
            )
        pwe = policy.model.paligemma_with_expert
        layers = pwe.paligemma.model.language_model.layers
        if len(layers) < 2 and self.layer is GazeLayer.penultimate:
            raise ConfigError("gaze_layer=penultimate needs a VLM of at least 2 layers")
        index = len(layers) - 2 if self.layer is GazeLayer.penultimate else len(layers) - 1
        self.layer_index = index
        self.target = layers[index].self_attn
        vision = pwe.paligemma.config.vision_config
        self.grid = vision.image_size // vision.patch_size
        self.geometry = (
            GEOMETRY  # resize_with_pad_torch; square frames at the resolution are left as they are
        )
        self.capture = AttentionCapture(f"{kind} PaliGemma layer {index} ({self.layer})")
        self._prefix_len: int | None = None

    # The query rows S is made of: language rows for last/penultimate, action rows for expert (the prefix is
    # images then language; the suffix ends with the chunk of action tokens). Only these rows of the
    # float32 softmax are computed.
    def _query_range(self, length: int) -> tuple[int, int]:
        if self.layer is GazeLayer.expert:
            chunk = self.policy.config.chunk_size
            return length - chunk, length
        assert self._prefix_len is not None
        return self._prefix_len - self._lang_len, self._prefix_len

    @contextlib.contextmanager
    def capturing(self, batch: dict[str, Any]) -> Iterator[None]:
        """Run the policy's forward pass inside this to capture the target layer's attention once.

        The wrapper only keeps references to the layer's q, k and mask: it adds no operation inside the
        layer, so gradient checkpointing's recomputation in backward (which saves tensors by creation
        order) sees exactly lerobot's operations. The float32 probabilities are computed in `attention()`,
        after the pass, and backpropagate into the layer's q/k projections like any use of them.
        """
        from transformers.models.gemma import modeling_gemma

        self._lang_len = batch[OBS_LANGUAGE_TOKENS].shape[1]
        self._n_images = len(self.policy.config.image_features)
        self._prefix_len = self._n_images * self.grid * self.grid + self._lang_len
        self._layout, self._rows = self.layout(batch), self.query_rows(batch)
        original = modeling_gemma.eager_attention_forward

        def eager_attention_forward(
            module: Any,
            query: torch.Tensor,
            key: torch.Tensor,
            value: torch.Tensor,
            attention_mask: torch.Tensor,
            scaling: float,
            *args: Any,
            **kwargs: Any,
        ) -> Any:
            if module is self.target and self.capture.wants:
                self.capture.offer(_Captured(module, query, key, attention_mask, scaling))
            return original(module, query, key, value, attention_mask, scaling, *args, **kwargs)

        self.capture.arm()
        # transformers' signature spells out its keyword arguments; this wrapper passes them all on.
        modeling_gemma.eager_attention_forward = eager_attention_forward  # type: ignore[assignment]
        try:
            yield
        except BaseException:
            self.capture.close()
            raise
        finally:
            modeling_gemma.eager_attention_forward = original

    def layout(self, batch: dict[str, Any]) -> TokenLayout:
        """Each sidecar camera's key columns, in `_preprocess_images`' order (present, then missing)."""
        features = list(self.policy.config.image_features)
        order = [k for k in features if k in batch] + [k for k in features if k not in batch]
        n = self.grid * self.grid
        cols = tuple((order.index(c) * n, (order.index(c) + 1) * n) for c in self.cameras)
        return TokenLayout(cols, self.grid)

    def query_rows(self, batch: dict[str, Any]) -> torch.Tensor:
        """bool `[B, R]` over the recomputed rows: the language rows to keep, or every action row."""
        if self.layer is GazeLayer.expert:
            b = batch[OBS_LANGUAGE_TOKENS].shape[0]
            return torch.ones(b, self.policy.config.chunk_size, dtype=torch.bool)
        if self.rows is GazeRows.all_lang:
            return batch[OBS_LANGUAGE_ATTENTION_MASK].bool()
        if TASK_ROWS not in batch:
            raise ConfigError(
                f"the batch has no {TASK_ROWS}: build the {self.kind} preprocessor with "
                "gaze_train.backbones.pi0.make_pi_processors (or pass gaze_rows=all-lang)"
            )
        return batch[TASK_ROWS].bool() & batch[OBS_LANGUAGE_ATTENTION_MASK].bool()

    def attention(self) -> torch.Tensor:
        """S per head `[B, V, H, N]` of the last `capturing()` pass."""
        c: _Captured = self.capture.take()
        length = c.key.shape[2]
        expected = self._prefix_len + self.policy.config.chunk_size + (1 if self.kind == "pi0" else 0)
        if length != expected:
            raise ConfigError(
                f"{self.kind}: {length} tokens in the joint pass, expected {expected} "
                f"({self._n_images} cameras x {self.grid * self.grid} image tokens + "
                f"{self._lang_len} language + suffix): is image_resolution not {self.grid * 14}?"
            )
        r0, r1 = self._query_range(length)
        k = modeling_repeat_kv(c.key, c.module.num_key_value_groups)
        keep = c.mask[:, 0, r0:r1, :] == 0  # lerobot's 4-D mask: 0 where allowed, a large negative else
        probs = attention_probs(c.query[:, :, r0:r1], k, keep, c.scaling)  # [B, H, R, L] float32
        rows, layout = self._rows, self._layout
        if rows is None or layout is None:
            raise GazeTrainError(f"{self.kind}: attention() outside capturing(batch)")
        return camera_attention(probs, rows.to(probs.device), layout)


def modeling_repeat_kv(key: torch.Tensor, groups: int) -> torch.Tensor:
    """Gemma's grouped keys expanded to one per query head (transformers' own `repeat_kv`)."""
    from transformers.models.gemma.modeling_gemma import repeat_kv

    return repeat_kv(key, groups)


# --- gaze-train fit --policy pi0 | pi05 ------------------------------------------------------------------

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"  # what lerobot's Pi0 / Pi0.5 processors load
STAT_KEYS = ("mean", "std", "q01", "q99")  # what lerobot's MEAN_STD (Pi0) / QUANTILES (Pi0.5) read


def prepare_config(p: PolicyConfig) -> None:
    """The token geometry a Pi0 / Pi0.5 run tokenises with: 16 x 16 per camera of a 224 px canvas, frames
    letterboxed centred (what resize_with_pad_torch gives; at 224 px it is then a no-op)."""
    p.grid, p.patch_px, p.geometry = GRID, CANVAS // GRID, GEOMETRY


class PiTrainable(LerobotTrainable):
    """lerobot's PI0Policy / PI05Policy behind the trainer's policy contract (`trainable.LerobotTrainable`).
    Batches go through lerobot's own Pi0 / Pi0.5 pre-processor (`make_pi_processors`: PaliGemma tokenizer
    from `--vlm`, default google/paligemma-3b-pt-224 from the local cache) and chunks back through its
    post-processor (Pi0.5 unnormalises by quantiles)."""

    STAT_KEYS = STAT_KEYS

    def lerobot_classes(self) -> tuple[Any, Any]:
        from lerobot.policies.pi0.configuration_pi0 import PI0Config
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy
        from lerobot.policies.pi05.configuration_pi05 import PI05Config
        from lerobot.policies.pi05.modeling_pi05 import PI05Policy

        return {"pi0": (PI0Config, PI0Policy), "pi05": (PI05Config, PI05Policy)}[self.cfg.backbone]

    def config_fields(self, size: int) -> dict[str, Any]:
        return dict(image_resolution=(size, size))

    def make_adapter(self) -> PiAttention:
        return PiAttention(self.policy, self.cfg.cameras, self.cfg.attention_layer)

    def stats_of(self, s: dict[str, Any]) -> dict[str, Any]:
        # Pi0.5 normalises by the 1st/99th percentiles; a dataset without them falls back to its range.
        fallback = {q: s[m] for q, m in (("q01", "min"), ("q99", "max")) if m in s and q not in s}
        return {**s, **fallback}

    def _build_processors(self) -> tuple[Processor, Processor]:
        tokenizer = self.cfg.vlm or PALIGEMMA_TOKENIZER
        return make_pi_processors(self.policy.config, self.buffered_stats(), tokenizer)

    def unnormalise(self, actions: torch.Tensor) -> torch.Tensor:
        return self.processors()[1](actions).float()  # lerobot's own unnormaliser


def build_policy(cfg: PolicyConfig, stats: Stats | None = None) -> PiTrainable:
    """`gaze-train fit --policy pi0 | pi05`: lerobot's policy behind the trainer contract."""
    return PiTrainable(cfg, stats)


# --- what the plugin's gaze_pi0 / gaze_pi05 configs add, and their stock form (`gaze-train export`) -----


@dataclass
class PiGazeFields:
    # The PaliGemma tokenizer: a hub id (from the local cache when offline) or a local directory.
    gaze_tokenizer: str = PALIGEMMA_TOKENIZER


# What `gaze-train export` (gaze_train.export) drops beyond the shared gaze fields.
PI_GAZE_FIELDS = tuple(f.name for f in fields(PiGazeFields))


def stock_pipeline_file(path: Path) -> None:
    """Rewrite a saved gaze_pi0 / gaze_pi05 processor pipeline as lerobot's own Pi0 / Pi0.5 one: the gaze
    tokenizer step becomes `tokenizer_processor` with the same settings (the instruction-row mask it also
    writes is read only in training), so stock lerobot loads it without this plugin."""
    pipeline = json.loads(path.read_text())
    for step in pipeline.get("steps", []):
        if step.get("registry_name") == GAZE_TOKENIZER_STEP:
            step["registry_name"] = "tokenizer_processor"
            step["config"].pop("prompt_kind", None)
    path.write_text(json.dumps(pipeline, indent=2))
