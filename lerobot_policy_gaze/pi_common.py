"""What `gaze_pi0` and `gaze_pi05` share: their extra config fields, the refusal, the gaze forward.

Pi0 and Pi0.5 run the same PaliGemma + expert layer loop, so one adapter (`gaze_train.backbones.pi0`)
serves both; only the prompt (which language rows are the instruction) and the suffix differ.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from gaze_train.backbone_registry import Backbone, kl_fix
from gaze_train.backbones.pi0 import (
    OBS_LANGUAGE_TOKENS,
    TASK_ROWS,
    PiAttention,
    gaze_tokenizer_step_class,
)
from gaze_train.backbones.task_text import task_rows
from gaze_train.choices import GazeLayer, GazeRows
from gaze_train.errors import ConfigError
from lerobot_policy_gaze.common import GazeTerm, RunContext, forward_with_gaze, refuse_frozen


class PiGazePolicy:
    """The gaze term of `gaze_pi0` / `gaze_pi05`, mixed in before lerobot's PI0Policy / PI05Policy
    (`class GazePI0Policy(PiGazePolicy, PI0Policy)`): refuses a frozen VLM before building, reads the run's
    context (dataset, sidecar) and adds the KL to the training forward. `backbone` names the registry
    entry."""

    backbone: Backbone
    config: Any

    def __init__(self, config: Any, **kwargs: Any) -> None:
        refuse_frozen(config, self.backbone)
        context = RunContext(kwargs.get("dataset_meta"))
        super().__init__(config, **kwargs)  # type: ignore[call-arg]  # lerobot's policy, next in the MRO
        self._gaze_context = context
        self._gaze: GazeTerm | None = None
        self._task_rows = TaskRowMarker(config)

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[torch.Tensor, dict[str, Any]]:
        return gaze_forward(self, super().forward, batch, reduction)  # type: ignore[misc]


def gaze_forward(
    policy: Any,
    parent_forward: Callable[..., tuple[torch.Tensor, dict[str, Any]]],
    batch: dict[str, Any],
    reduction: str,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """The base policy's forward inside the capture, plus lambda * KL and the logged gaze statistics."""
    if not policy.config.gaze_sidecar:
        return parent_forward(batch, reduction=reduction)
    cfg = policy.config
    if policy._gaze is None:
        settings = cfg.gaze_settings
        policy._gaze = GazeTerm(
            cfg,
            policy._gaze_context,
            lambda cameras: PiAttention(policy, cameras, settings.layer, settings.rows),
            kl_fix(cfg.type.removeprefix("gaze_"), settings.layer),
        )
    if policy._task_rows.wanted(batch):
        batch = {**batch, TASK_ROWS: policy._task_rows(batch)}
    return forward_with_gaze(policy, policy._gaze, batch, lambda: parent_forward(batch, reduction=reduction))


class TaskRowMarker:
    """The instruction-token mask for batches from a stock Pi0 / Pi0.5 preprocessor: a pretrained start
    (`--policy.pretrained_path=CKPT`) loads the checkpoint's own pipeline, whose tokenizer step is
    lerobot's, not the gaze one. This runs the gaze step's marking on the prompts the batch carries, after
    checking once that its tokenizer gives the tokens the pipeline gave."""

    def __init__(self, config: Any):
        self.config = config
        self.kind = config.type.removeprefix("gaze_")
        self.step: Any = None  # the gaze tokenizer step, built on first use (it loads the tokenizer)
        self.checked = False

    def wanted(self, batch: dict) -> bool:
        settings = self.config.gaze_settings
        return (
            TASK_ROWS not in batch
            and settings.rows is GazeRows.task_text
            and settings.layer is not GazeLayer.expert
        )

    def __call__(self, batch: dict) -> torch.Tensor:
        cfg = self.config
        if "task" not in batch:
            raise ConfigError(
                f"the batch has no prompts ('task') to find the instruction's tokens in: pass "
                f"--policy.gaze_rows=all-lang, or build the preprocessor with gaze_{self.kind}'s processors"
            )
        if self.step is None:
            self.step = gaze_tokenizer_step_class()(
                tokenizer_name=str(cfg.gaze_tokenizer),
                max_length=cfg.tokenizer_max_length,
                prompt_kind=self.kind,
            )
        step, prompts, tokens = self.step, list(batch["task"]), batch[OBS_LANGUAGE_TOKENS]
        encode = dict(
            max_length=step.max_length,
            truncation=step.truncation,
            padding=step.padding,
            padding_side=step.padding_side,
        )
        if not self.checked:
            ids = step.input_tokenizer(prompts, return_tensors="pt", **encode)["input_ids"]
            if ids.shape != tokens.shape or not bool((ids == tokens.cpu()).all()):
                raise ConfigError(
                    f"--policy.gaze_tokenizer={cfg.gaze_tokenizer} does not tokenise the prompts as the "
                    "preprocessor did: pass the checkpoint's tokenizer (its policy_preprocessor.json names it)"
                )
            self.checked = True
        return task_rows(step.input_tokenizer, prompts, self.kind, **encode).to(tokens.device)
