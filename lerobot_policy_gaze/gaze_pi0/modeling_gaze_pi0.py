"""`gaze_pi0`'s policy: PI0Policy whose training forward adds lambda * KL(G || S).

No parameter is added, so the weights are Pi0's: exported with the base type, a stock
`PI0Policy.from_pretrained` loads them; inference never reads gaze.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.pi0.modeling_pi0 import PI0Policy

from gaze_train.backbones.registry import Backbone
from lerobot_policy_gaze.common import refuse_frozen, run_context
from lerobot_policy_gaze.gaze_pi0.configuration_gaze_pi0 import GazePI0Config
from lerobot_policy_gaze.pi_common import TaskRowMarker, gaze_forward


class GazePI0Policy(PI0Policy):
    config_class = GazePI0Config
    name = "gaze_pi0"

    def __init__(self, config: GazePI0Config, **kwargs: Any) -> None:
        refuse_frozen(config, Backbone.pi0)
        context = run_context(config, kwargs.get("dataset_meta"))
        super().__init__(config, **kwargs)
        self._gaze_context = context
        self._gaze = None
        self._task_rows = TaskRowMarker(config)

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[torch.Tensor, dict[str, Any]]:
        return gaze_forward(self, super().forward, batch, reduction)
