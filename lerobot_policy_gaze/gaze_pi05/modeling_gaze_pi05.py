"""`gaze_pi05`'s policy: PI05Policy whose training forward adds lambda * KL(G || S).

No parameter is added, so the weights are Pi0.5's: exported with the base type, a stock
`PI05Policy.from_pretrained` loads them; inference never reads gaze.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from gaze_train.backbones.registry import Backbone
from lerobot_policy_gaze.common import refuse_frozen, run_context
from lerobot_policy_gaze.gaze_pi05.configuration_gaze_pi05 import GazePI05Config
from lerobot_policy_gaze.pi_common import TaskRowMarker, gaze_forward


class GazePI05Policy(PI05Policy):
    config_class = GazePI05Config
    name = "gaze_pi05"

    def __init__(self, config: GazePI05Config, **kwargs: Any) -> None:
        refuse_frozen(config, Backbone.pi05)
        context = run_context(config, kwargs.get("dataset_meta"))
        super().__init__(config, **kwargs)
        self._gaze_context = context
        self._gaze = None
        self._task_rows = TaskRowMarker(config)

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[torch.Tensor, dict[str, Any]]:
        return gaze_forward(self, super().forward, batch, reduction)
