"""`gaze_pi05`'s policy: PI05Policy whose training forward adds lambda * KL(G || S) (`pi_common.PiGazePolicy`).

No parameter is added, so the weights are Pi0.5's: exported with the base type, a stock
`PI05Policy.from_pretrained` loads them; inference never reads gaze.
"""

from __future__ import annotations

from lerobot.policies.pi05.modeling_pi05 import PI05Policy

from gaze_train.backbone_registry import Backbone
from lerobot_policy_gaze.gaze_pi05.configuration_gaze_pi05 import GazePI05Config
from lerobot_policy_gaze.pi_common import PiGazePolicy


class GazePI05Policy(PiGazePolicy, PI05Policy):
    config_class = GazePI05Config
    name = "gaze_pi05"
    backbone = Backbone.pi05
