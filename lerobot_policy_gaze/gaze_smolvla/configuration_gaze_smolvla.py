"""`--policy.type=gaze_smolvla`: SmolVLA's config plus the gaze term's settings."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

from gaze_train.backbone_registry import BACKBONES, Backbone
from gaze_train.choices import GazeLayer
from gaze_train.gaze_settings import GazeFields
from lerobot_policy_gaze.run import GazeRunFields


@PreTrainedConfig.register_subclass("gaze_smolvla")
@dataclass
class GazeSmolVLAConfig(GazeFields, GazeRunFields, SmolVLAConfig):
    """SmolVLA trained with loss + gaze_lambda * KL(G || S); S from `gaze_layer` (penultimate, the default
    | last | expert). The KL needs trainable parameters upstream of S: with the VLM layers, pass
    `--policy.train_expert_only=false` (lerobot's default freezes the whole VLM)."""

    gaze_layer: GazeLayer = BACKBONES[Backbone.smolvla].gaze_layer  # the registry's default for smolvla

    def __post_init__(self) -> None:
        super().__post_init__()
        self.check_gaze_fields()
        self.check_run_fields()
