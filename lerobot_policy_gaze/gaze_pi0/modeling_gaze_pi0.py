"""`gaze_pi0`'s policy: PI0Policy whose training forward adds lambda * KL(G || S) (`pi_common.PiGazePolicy`).

No parameter is added, so the weights are Pi0's: exported with the base type, a stock
`PI0Policy.from_pretrained` loads them; inference never reads gaze.
"""

from __future__ import annotations

from lerobot.policies.pi0.modeling_pi0 import PI0Policy

from gaze_train.backbone_registry import Backbone
from lerobot_policy_gaze.gaze_pi0.configuration_gaze_pi0 import GazePI0Config
from lerobot_policy_gaze.pi_common import PiGazePolicy


class GazePI0Policy(PiGazePolicy, PI0Policy):
    config_class = GazePI0Config
    name = "gaze_pi0"
    backbone = Backbone.pi0
