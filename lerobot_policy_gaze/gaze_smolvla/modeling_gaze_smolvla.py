"""`gaze_smolvla`'s policy: SmolVLAPolicy whose training forward adds lambda * KL(G || S).

No parameter is added, so the weights are SmolVLA's: `gaze-train export` rewrites the config's type and a
stock `SmolVLAPolicy.from_pretrained` loads the result; inference never reads gaze.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

from gaze_train.backbone_registry import Backbone, kl_fix
from gaze_train.backbones.smolvla import SmolVLAAttention
from lerobot_policy_gaze.common import GazeTerm, RunContext, forward_with_gaze, refuse_frozen
from lerobot_policy_gaze.gaze_smolvla.configuration_gaze_smolvla import GazeSmolVLAConfig


class GazeSmolVLAPolicy(SmolVLAPolicy):
    config_class = GazeSmolVLAConfig
    name = "gaze_smolvla"

    def __init__(self, config: GazeSmolVLAConfig, **kwargs: Any) -> None:
        refuse_frozen(config, Backbone.smolvla)
        context = RunContext(kwargs.get("dataset_meta"))
        super().__init__(config, **kwargs)
        self._gaze_context = context
        self._gaze: GazeTerm | None = None

    def _gaze_term(self) -> GazeTerm:
        if self._gaze is None:
            cfg = self.config
            settings = cfg.gaze_settings
            self._gaze = GazeTerm(
                cfg,
                self._gaze_context,
                lambda cameras: SmolVLAAttention(self, cameras, settings.layer, settings.rows),
                kl_fix(Backbone.smolvla, settings.layer),
            )
        return self._gaze

    def forward(
        self,
        batch: dict[str, Any],
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
        reduction: str = "mean",
    ) -> tuple[torch.Tensor, dict[str, Any]]:
        if not self.config.gaze_sidecar:
            return super().forward(batch, noise, time, reduction)
        run = super().forward
        return forward_with_gaze(self, self._gaze_term(), batch, lambda: run(batch, noise, time, reduction))
