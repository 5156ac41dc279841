"""lerobot policy plugin: lerobot's own VLAs trained with the gaze prior (loss + lambda * KL(G || S)).

lerobot's `register_third_party_plugins()` imports every installed distribution whose name starts with
`lerobot_policy_`, by that name: this repository's distribution is `lerobot_policy_gaze`, so importing it
(here) registers the policy types below with `PreTrainedConfig`, and `lerobot-train --policy.type=...`
finds them with no extra flag. Each type is a subpackage laid out as lerobot's factory expects
(`configuration_<type>`, `modeling_<type>`, `processor_<type>`): `gaze_smolvla`, `gaze_pi0`, `gaze_pi05`.
"""

from lerobot_policy_gaze.gaze_pi0.configuration_gaze_pi0 import GazePI0Config
from lerobot_policy_gaze.gaze_pi05.configuration_gaze_pi05 import GazePI05Config
from lerobot_policy_gaze.gaze_smolvla.configuration_gaze_smolvla import GazeSmolVLAConfig

__all__ = ["GazePI0Config", "GazePI05Config", "GazeSmolVLAConfig"]
