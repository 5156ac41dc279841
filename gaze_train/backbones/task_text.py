"""Which of the prompt tokens lerobot tokenises are the instruction itself (`gaze_rows=task-text`).

Shared by the SmolVLA and Pi0 / Pi0.5 adapters and the plugin's Pi tokenizer step, so it lives below
them all: it imports no backbone (`smolvla` and `pi0` both read it; neither reads the other for it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from gaze_train.errors import ConfigError

PI05_TASK_PREFIX = "Task: "
PI05_STATE_MARK = ", State: "


def task_span(prompt: str, kind: str) -> tuple[int, int]:
    """Character range of the instruction inside the prompt lerobot tokenises.

    Pi0 and SmolVLA: `task + "\\n"` (`Pi0NewLineProcessor`, `NewLineTaskProcessorStep`). Pi0.5:
    `"Task: " + task + ", State: <digits>;\\nAction: "` (`Pi05PrepareStateTokenizerProcessorStep`); the
    state digits follow the last ", State: ".
    """
    if kind in ("pi0", "smolvla"):
        return 0, len(prompt.rstrip("\n"))
    start, stop = len(PI05_TASK_PREFIX), prompt.rfind(PI05_STATE_MARK)
    if not prompt.startswith(PI05_TASK_PREFIX) or stop < start:
        raise ConfigError(
            f"Pi0.5 prompt {prompt[:60]!r} is not lerobot's 'Task: ..., State: ...;' format: "
            "build the preprocessor with gaze_train.backbones.pi0.make_pi_processors"
        )
    return start, stop


def task_rows(
    tokenizer: Any, prompts: Sequence[str], kind: str, ids: torch.Tensor | None = None, **encode: Any
) -> torch.Tensor:
    """bool `[B, L]`: tokens whose characters overlap the instruction (special and padding tokens have
    empty offsets and are never kept). `encode` are the tokenizer arguments the ids were made with;
    `ids`, when given, the ids the batch holds, which the re-tokenised prompts must reproduce."""
    try:
        enc = tokenizer(list(prompts), return_offsets_mapping=True, return_tensors="pt", **encode)
    except NotImplementedError:
        raise ConfigError("gaze_rows=task-text needs a fast tokenizer (offsets); pass gaze_rows=all-lang")
    if ids is not None and not torch.equal(enc["input_ids"], ids.cpu()):
        raise ConfigError(
            "gaze_rows=task-text: the batch's language tokens are not the policy tokenizer's for its "
            "'task' prompts (another tokenizer or settings in the preprocessor?); pass gaze_rows=all-lang"
        )
    offsets = enc["offset_mapping"]  # [B, L, 2]
    spans = torch.tensor([task_span(p, kind) for p in prompts])  # [B, 2]
    start, stop = offsets[..., 0], offsets[..., 1]
    inside = (start < spans[:, 1:]) & (stop > spans[:, :1]) & (stop > start)
    return inside & enc["attention_mask"].bool()
