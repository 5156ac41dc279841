"""What `gaze_pi0` and `gaze_pi05` share: their extra config fields, the refusal, the gaze forward.

Pi0 and Pi0.5 run the same PaliGemma + expert layer loop, so one adapter (`gaze_train.backbones.pi0`)
serves both; only the prompt (which language rows are the instruction) and the suffix differ.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

from gaze_train.backbones.base import GazeRows
from gaze_train.backbones.pi0 import GAZE_TOKENIZER_STEP, PiAttention, kl_fix
from gaze_train.errors import ConfigError
from lerobot_policy_gaze.common import GazeTerm, forward_with_gaze

# lerobot's Pi0 / Pi0.5 processors load this tokenizer by name; a local directory works the same way.
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@dataclass
class PiGazeFields:
    # Which language rows are queries: the instruction's own tokens, or every real token of the prompt
    # (Pi0.5's prompt also holds the discretised state).
    gaze_rows: str = "task-text"
    # The PaliGemma tokenizer: a hub id (from the local cache when offline) or a local directory.
    gaze_tokenizer: str = PALIGEMMA_TOKENIZER

    def check_pi_fields(self) -> None:
        try:
            GazeRows(self.gaze_rows)
        except ValueError:
            raise ConfigError(
                f"--policy.gaze_rows={self.gaze_rows!r}: expected {', '.join(r.value for r in GazeRows)}"
            )


def gaze_forward(policy, parent_forward, batch, reduction: str):
    """The base policy's forward inside the capture, plus lambda * KL and the logged gaze statistics."""
    if not policy.config.gaze_sidecar:
        return parent_forward(batch, reduction=reduction)
    if policy._gaze is None:
        cfg = policy.config
        kind = cfg.type.removeprefix("gaze_")
        policy._gaze = GazeTerm(
            cfg,
            lambda cameras: PiAttention(policy, cameras, cfg.gaze_layer, cfg.gaze_per_head, cfg.gaze_rows),
            kl_fix(kind, cfg.gaze_layer),
        )
    return forward_with_gaze(policy, policy._gaze, batch, lambda: parent_forward(batch, reduction=reduction))


# What `gaze-train export` (lerobot_policy_gaze.export) changes beyond the shared gaze fields.
PI_GAZE_FIELDS = tuple(f.name for f in fields(PiGazeFields))


def stock_pipeline_file(path: Path) -> None:
    """Rewrite a saved gaze_pi0 / gaze_pi05 processor pipeline as lerobot's own Pi0 / Pi0.5 one: the gaze
    tokenizer step becomes `tokenizer_processor` with the same settings (the instruction-row mask it also
    writes is read only in training), so stock lerobot loads it without this plugin."""
    pipeline = json.loads(path.read_text())
    for step in pipeline.get("steps", []):
        if step.get("registry_name") == GAZE_TOKENIZER_STEP:
            step["registry_name"] = "tokenizer_processor"
            step["config"].pop("prompt_kind", None)
    path.write_text(json.dumps(pipeline, indent=2))
