"""The settings of `gaze-prep finetune-glc`, apart from the trainer so that `--help` needs no torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

from gaze_common.settings_cli import Range, bounded, flag, integer


class GLCArchitecture(StrEnum):
    """GLC's architecture when fine-tuning starts from random weights."""

    full = "full"  # the paper's network (what official checkpoints hold)
    small = "small"  # a tiny network for tests and smoke runs


@dataclass
class FinetuneSettings:
    """`gaze-prep finetune-glc`'s settings, each field with its flag (`gaze_common.settings_cli`).

    Args:
        out: `<out>.state.pt` beside it holds the training state.
        weight_decay: AdamW weight decay.
        span: seconds covered by one clip, as in `--source glc`.
        stop_after: stop (with a checkpoint) once this step is reached, e.g. to split a run across job
            time limits; the schedule still runs to `steps`. None runs to the end.
    """

    dataset: Path = field(metadata=flag("LeRobot v3.0 dataset whose video GLC learns from.", argument=True))
    labels: Path = field(metadata=flag("Sidecar with stored heatmaps (annotate --heatmap-size 64)."))
    out: Path = field(metadata=flag("Fine-tuned weights (.safetensors); STATE beside it for --resume."))
    checkpoint: Path | None = field(default=None, metadata=flag("Initial GLC weights (official .pyth)."))
    config: GLCArchitecture = field(
        default=GLCArchitecture.full,
        metadata=flag("Architecture without --checkpoint (small: tests, smoke runs)."),
    )
    steps: int = field(default=100, metadata=flag("Optimiser steps.", range=integer(1)))
    batch_size: int = field(default=2, metadata=flag("Clips per step.", range=integer(1)))
    lr: float = field(
        default=1e-4,
        metadata=flag("AdamW learning rate (cosine decay).", range=Range(0, above=True)),
    )
    weight_decay: float = field(default=0.05, metadata=bounded(Range(0)))
    span: float = field(default=64 / 30, metadata=bounded(Range(0, above=True)))
    seed: int = field(default=0, metadata=flag("Seed for sampling and initialisation.", range=integer(0)))
    save_every: int = field(default=50, metadata=flag("Checkpoint every N steps.", range=integer(1)))
    device: str = field(default="cpu", metadata=flag("cpu, cuda, ..."))
    stop_after: int | None = field(
        default=None,
        metadata=flag("Stop at this step (resume later); schedule unchanged.", range=integer(1)),
    )
    resume: bool = field(default=False, metadata=flag("Continue from --out and its state file."))
