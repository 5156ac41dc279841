"""`--policy.type=gaze_smolvla`: SmolVLA's config plus the gaze term's settings."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from gaze_train.gaze_loss import GazeFields


@PreTrainedConfig.register_subclass("gaze_smolvla")
@dataclass
class GazeSmolVLAConfig(GazeFields, SmolVLAConfig):
    """SmolVLA trained with loss + gaze_lambda * KL(G || S); S from `gaze_layer` (last | penultimate |
    expert). The KL needs trainable parameters upstream of S: with the VLM layers, pass
    `--policy.train_expert_only=false` (lerobot's default freezes the whole VLM)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.check_gaze_fields()
