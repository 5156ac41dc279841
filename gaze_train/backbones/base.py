"""What every gaze adapter shares: the attention S it must produce and its capture.

Every backbone (the lean VLA, lerobot's SmolVLA, Pi0, Pi0.5) turns one training forward pass into the
attention S `[B, V, H, N]` of its language queries over each camera's N = P*P image tokens, per head, laid
out row-major like the sidecar's patches, and is pulled toward gaze by the one KL of `gaze_train.kl`
(which also decides, by `kl_heads`, whether the KL pulls the head mean or every head). What differs per
backbone (where its attention is computed, which rows are language, which columns belong to which camera,
its token geometry) lives in its own module; what they share is here:

- `GazeLayer` (gaze_train.choices): which attention is regularised (`last`, `penultimate` VLM layer,
  or `expert`: the action expert's queries over the image keys);
- `attention_probs`: softmax(Q K^T * scale) recomputed in float32 (autocast off) from the layer's own q
  and k (so bf16 training keeps S a distribution to KL precision), masked the way the backbones mask;
- `AttentionCapture`: holds the FIRST capture of a step. Under gradient checkpointing the attention
  function runs again during backward; those re-runs are ignored;
- `TokenLayout` + `camera_attention`: real query rows kept (padding, Pi0.5's state digits dropped), each
  (row, head) renormalised over each camera's image columns, then averaged over rows (per head, as the
  lean policy's S);
- `CameraAdapter`: what a lerobot backbone's adapter offers (capture S during the base forward);
- `BackboneModule`: what a backbone's module offers the trainer (`prepare_config`, `build_policy`);
- `TrainablePolicy`: what the trainer needs of the policy `build_policy(cfg, stats)` returns.

The backbones themselves are listed in `registry.py` (`BACKBONES`, `Backbone`), which imports none of
them, so `--help` never imports lerobot's policies; `loader.backbone_module` imports one when it is used.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from gaze_train.errors import ConfigError, GazeTrainError
from gaze_train.kl import EPS

if TYPE_CHECKING:
    from gaze_train.config import PolicyConfig


# --- attention ------------------------------------------------------------------------------------------


def attention_probs(q: torch.Tensor, k: torch.Tensor, keep: torch.Tensor, scale: float) -> torch.Tensor:
    """float32 softmax(q k^T * scale) over the keys: q `[B, H, Lq, d]`, k `[B, H, Lk, d]` (GQA already
    expanded), keep `[B, Lq, Lk]` bool -> `[B, H, Lq, Lk]`.

    Autocast is switched off for it: under bf16 / fp16 autocast a matmul of float32 tensors still runs in
    the low precision (and float32's lowest value then overflows it). Masked keys get float32's lowest
    value, as SmolVLA and Gemma do, so a fully masked row comes out uniform rather than NaN: such rows are
    dropped by `camera_attention`, never trusted.
    """
    with torch.autocast(q.device.type, enabled=False):
        logits = torch.matmul(q.float(), k.float().transpose(-1, -2)) * scale
        logits = logits.masked_fill(~keep[:, None], torch.finfo(torch.float32).min)
        return logits.softmax(dim=-1)


class AttentionCapture:
    """One step's attention, captured once.

    `arm()` before the forward pass, the backbone's wrapped attention function asks `should_compute` and
    calls `offer()` at the chosen layer, `take()` after the forward returns. Only the first offer after
    `arm()` is kept. With gradient checkpointing the attention re-runs during backward: the adapter must
    compute its capture again there (non-reentrant checkpointing checks that the re-run saves the same
    tensors), so `should_compute` stays true while gradients are on until the next `arm()` or `close()`,
    and those offers are dropped: a capture from the re-run would belong to no loss.
    """

    def __init__(self, where: str):
        self.where = where
        self._armed = False
        self._open = False
        self._value: Any = None

    def arm(self) -> None:
        self._armed, self._open, self._value = True, True, None

    @property
    def wants(self) -> bool:
        """True until the first offer of an armed step."""
        return self._armed and self._value is None

    @property
    def should_compute(self) -> bool:
        """Compute (and offer) the capture now: the first call of a step, or a checkpointing re-run."""
        return self.wants or (self._open and torch.is_grad_enabled())

    def offer(self, value: Any) -> None:
        if self.wants:
            self._value = value

    def take(self) -> Any:
        value, self._armed, self._value = self._value, False, None
        if value is None:
            raise GazeTrainError(
                f"no attention was captured at {self.where} during the forward pass "
                "(is the layer outside the model, or the capture not armed?)"
            )
        return value

    def close(self) -> None:
        """No capture until the next `arm()` (inference, or a forward that failed)."""
        self._armed, self._open, self._value = False, False, None


@dataclass(frozen=True)
class TokenLayout:
    """Where each camera's image tokens sit among the captured keys, in the sidecar's camera order.

    `image_cols[c]` is the `(start, stop)` key range of camera c, `stop - start == grid * grid`, the
    tokens row-major over the canvas (what gaze-prep's patches are).
    """

    image_cols: tuple[tuple[int, int], ...]
    grid: int

    def __post_init__(self) -> None:
        for start, stop in self.image_cols:
            if stop - start != self.grid * self.grid:
                raise ConfigError(
                    f"image columns {start}:{stop} are not a {self.grid}x{self.grid} grid of tokens"
                )


def camera_attention(probs: torch.Tensor, rows: torch.Tensor, layout: TokenLayout) -> torch.Tensor:
    """S per camera from captured attention probabilities.

    probs `[B, H, Lq, Lk]` (float32, each row a distribution over all Lk keys); rows `[B, Lq]` bool, the
    query rows to keep (real language tokens, or the expert's action tokens). Each kept (row, head) is
    restricted to a camera's columns and renormalised there, then averaged over the kept rows ->
    `[B, V, H, N]`, per head like the lean policy's S (`gaze_train.kl` decides what the KL pulls).
    """
    with torch.autocast(probs.device.type, enabled=False):  # the einsum would run in bf16 under autocast
        w = rows.to(probs.dtype)
        w = w / w.sum(dim=1, keepdim=True).clamp_min(1.0)  # a sample with no kept row gives all zeros
        views = []
        for start, stop in layout.image_cols:
            cam = probs[..., start:stop]  # [B, H, Lq, N]
            cam = cam / cam.sum(dim=-1, keepdim=True).clamp_min(EPS)
            views.append(torch.einsum("bhqn,bq->bhn", cam, w))
        return torch.stack(views, dim=1)  # [B, V, H, N]


# --- what the trainer needs of a backbone ---------------------------------------------------------------


# A dataset's statistics as the trainer reads them (feature -> mean / std / q01... -> values).
Stats = dict[str, dict[str, np.ndarray]]
# lerobot's processor pipelines (batch dict in, batch dict or action tensor out); lerobot is untyped.
Processor = Callable[[Any], Any]


class CameraAdapter(Protocol):
    """A backbone's attention adapter (SmolVLA's, Pi0's): what its trainer and the lerobot plugin use.

    `with adapter.capturing(batch):` around the base policy's forward, then `attention()` -> S of the
    `cameras` (in that order), each a `grid x grid` token grid placed by `geometry`."""

    cameras: list[str]
    grid: int
    geometry: Any  # a gaze_common.patches.Geometry (lerobot's config decides which)
    capture: AttentionCapture

    def capturing(self, batch: dict[str, Any]) -> AbstractContextManager[None]: ...
    def attention(self) -> torch.Tensor: ...


class BackboneModule(Protocol):
    """What each backbone's module (`registry.BackboneEntry.module`) offers `gaze-train fit`.

    The modules are checked against it by mypy (`registry`'s TYPE_CHECKING block)."""

    def prepare_config(self, p: PolicyConfig) -> None:
        """Fix the policy fields the backbone decides (a lerobot VLA's token grid, geometry, canvas)."""
        ...

    def build_policy(self, cfg: PolicyConfig, stats: Stats | None = None) -> TrainablePolicy: ...


class TrainablePolicy(Protocol):
    """The contract of `gaze-train fit`, `overlap` and `eval` with a policy (the lean `GazePolicy` is one).

    forward(images `[B, V, 3, S, S]` canvases in [0, 1], state `[B, D]`, tasks, action `[B, H, A]`,
    action_is_pad `[B, H]`) -> (action loss, S per head `[B, V, H, N]`); `predict_chunk` and
    `select_action` as `GazePolicy`'s; `cfg` is the `PolicyConfig` saved in checkpoints.
    """

    cfg: Any

    def __call__(self, *args: Any) -> tuple[torch.Tensor, torch.Tensor]: ...
    def predict_chunk(
        self, images: torch.Tensor, state: torch.Tensor, tasks: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor]: ...
    def select_action(self, observation: dict) -> Any: ...
    def reset(self) -> None: ...
    # It is a torch module: what the trainer and checkpoints use of nn.Module's interface.
    def to(self, *args: Any, **kwargs: Any) -> Any: ...
    def load_state_dict(self, *args: Any, **kwargs: Any) -> Any: ...
