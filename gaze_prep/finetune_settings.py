"""The settings of `gaze-prep finetune-glc`, apart from the trainer so that `--help` needs no torch."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path


class GLCArchitecture(StrEnum):
    """GLC's architecture when fine-tuning starts from random weights."""

    full = "full"  # the paper's network (what official checkpoints hold)
    small = "small"  # a tiny network for tests and smoke runs


@dataclass
class FinetuneSettings:
    """Args:
    dataset: the LeRobot dataset whose video GLC learns from.
    labels: a sidecar of that dataset with stored heatmaps (annotate with --heatmap-size).
    out: where the fine-tuned weights go (.safetensors); `<out>.state.pt` holds the training state.
    checkpoint: initial weights (an official GLC checkpoint); None starts from random weights.
    config: architecture when starting from random weights: `full` or `small`.
    steps: optimiser steps; batch_size: clips per step; lr: AdamW learning rate (cosine decay).
    weight_decay: AdamW weight decay.
    span: seconds covered by one clip, as in `--source glc`.
    seed: sampling and initialisation seed.
    save_every: checkpoint period in steps.
    device: where to train: cpu, cuda, cuda:1, ...
    stop_after: stop (with a checkpoint) once this step is reached, e.g. to split a run across job time
        limits; the schedule still runs to `steps`. None runs to the end.
    resume: continue from `out` and its state file.
    """

    dataset: Path
    labels: Path
    out: Path
    checkpoint: Path | None = None
    config: GLCArchitecture = GLCArchitecture.full
    steps: int = 100
    batch_size: int = 2
    lr: float = 1e-4
    weight_decay: float = 0.05
    span: float = 64 / 30
    seed: int = 0
    save_every: int = 50
    device: str = "cpu"
    stop_after: int | None = None
    resume: bool = False
