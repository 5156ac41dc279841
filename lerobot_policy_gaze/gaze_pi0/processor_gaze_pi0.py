"""`gaze_pi0`'s processors: lerobot's own Pi0 factory, with the tokenizer from `--policy.gaze_tokenizer`
and a tokenizer step that also marks the instruction's tokens (`gaze_train.backbones.pi0.TASK_ROWS`)."""

from __future__ import annotations

from typing import Any

from gaze_train.backbones.base import Processor
from gaze_train.backbones.pi0 import make_pi_processors


def make_gaze_pi0_pre_post_processors(
    config: Any, dataset_stats: dict[str, Any] | None = None
) -> tuple[Processor, Processor]:
    return make_pi_processors(config, dataset_stats, config.gaze_tokenizer)
