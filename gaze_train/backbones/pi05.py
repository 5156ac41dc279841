"""lerobot's Pi0.5 as a gaze backbone: the Pi0 adapter (`gaze_train.backbones.pi0`) with Pi0.5's prompt.

Pi0.5 shares Pi0's PaliGemma + expert layer loop and 16 x 16 centred-letterbox image tokens; its language
tokens are `Task: <instruction>, State: <256-bin digits>;\\nAction: `, of which only the instruction's
tokens are kept as query rows (`task_text.task_rows`), and its suffix is the action chunk alone (no state
token).
"""

from __future__ import annotations

from gaze_train.backbones.pi0 import (
    GEOMETRY,
    GRID,
    PiAttention,
    build_policy,
    make_pi_processors,
    prepare_config,
)

KIND = "pi05"

__all__ = [
    "GEOMETRY",
    "GRID",
    "KIND",
    "PiAttention",
    "build_policy",
    "make_pi_processors",
    "prepare_config",
]
