"""The project's own lean VLA as a backbone: its attention S is built for the KL (`gaze_train.attention`)."""

from __future__ import annotations

import numpy as np

from gaze_train.config import PolicyConfig
from gaze_train.model.policy import GazePolicy


def prepare_config(p: PolicyConfig) -> None:
    """Nothing to fix: the lean VLA tokenises on the grid and geometry its config asks for (`--grid`)."""


def build_policy(cfg: PolicyConfig, stats: dict[str, dict[str, np.ndarray]] | None = None) -> GazePolicy:
    return GazePolicy(cfg, stats)
