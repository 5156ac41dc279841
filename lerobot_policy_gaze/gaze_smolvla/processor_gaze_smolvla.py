"""`gaze_smolvla`'s processors are SmolVLA's: the gaze term reads the batch's `index`, which they pass."""

from __future__ import annotations

from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors


def make_gaze_smolvla_pre_post_processors(config, dataset_stats=None):
    return make_smolvla_pre_post_processors(config, dataset_stats)
