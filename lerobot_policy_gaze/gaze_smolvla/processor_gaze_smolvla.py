"""`gaze_smolvla`'s processors are SmolVLA's: the gaze term reads the batch's `index`, which they pass."""

from __future__ import annotations

from typing import Any

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

from gaze_train.backbones.base import Processor


def make_gaze_smolvla_pre_post_processors(
    config: Any, dataset_stats: dict[str, Any] | None = None
) -> tuple[Processor, Processor]:
    return make_smolvla_pre_post_processors(config, dataset_stats)
