"""`--policy.type=gaze_pi05`: Pi0.5's config plus the gaze term's settings."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config

from gaze_train.backbone_registry import BACKBONES, Backbone
from gaze_train.backbones.pi0 import PiGazeFields, gaze_tokenizer_step_class
from gaze_train.choices import GazeLayer
from gaze_train.gaze_settings import GazeFields
from lerobot_policy_gaze.run import GazeRunFields

# Registered when a gaze_pi0 / gaze_pi05 config is imported (lerobot's plugin discovery imports this
# package): a saved gaze pipeline names the step, and lerobot's pretrained-pipeline path (`--resume`,
# `--policy.path`, `make_pre_post_processors(pretrained_path=...)`) never imports the processor modules.
gaze_tokenizer_step_class()


@PreTrainedConfig.register_subclass("gaze_pi05")
@dataclass
class GazePI05Config(GazeFields, GazeRunFields, PiGazeFields, PI05Config):
    """Pi0.5 trained with loss + gaze_lambda * KL(G || S); S from `gaze_layer` (last | penultimate | expert)
    over each camera's 16 x 16 tokens (annotate with --patch-grid 16 --geometry pad-center). The KL needs
    trainable parameters upstream of S: keep `train_expert_only=false` (Pi0.5's default) for last and
    penultimate."""

    gaze_layer: GazeLayer = BACKBONES[Backbone.pi05].gaze_layer  # the registry's default for pi05

    def __post_init__(self) -> None:
        super().__post_init__()
        self.check_gaze_fields()
        self.check_run_fields()
