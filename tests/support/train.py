"""Helpers for the trainer tests: a policy small enough to train in seconds on the tiny dataset."""

from __future__ import annotations

from pathlib import Path

from gaze_train.config import FitConfig, PolicyConfig

TINY_GRID = 4


def tiny_policy(**changes) -> PolicyConfig:
    base = dict(grid=TINY_GRID, patch_px=4, dim=32, depth=2, heads=2, chunk=4, n_action_steps=2)
    return PolicyConfig(**{**base, **changes})


def tiny_fit(
    dataset: Path, out: Path, gaze: str = "none", policy: dict | None = None, **changes
) -> FitConfig:
    base = dict(
        dataset=str(dataset),
        gaze=gaze,
        output=str(out),
        steps=40,
        batch_size=16,
        lr=3e-3,
        warmup_steps=5,
        log_every=5,
        eval_every=20,
        save_every=20,
        cache_frames=True,
        val_episodes=1,
    )
    return FitConfig(**{**base, **changes}, policy=tiny_policy(**(policy or {})))
