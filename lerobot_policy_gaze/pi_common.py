"""What `gaze_pi0` and `gaze_pi05` share: their extra config fields, the refusal, the gaze forward.

Pi0 and Pi0.5 run the same PaliGemma + expert layer loop, so one adapter (`gaze_train.backbones.pi0`)
serves both; only the prompt (which language rows are the instruction) and the suffix differ.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, fields
from pathlib import Path

from gaze_train.backbones.base import GazeLayer, GazeRows, NoKLGradient
from gaze_train.backbones.pi0 import GAZE_TOKENIZER_STEP, PiAttention, kl_fix
from gaze_train.errors import ConfigError
from lerobot_policy_gaze.common import GazeFields, GazeTerm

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


def refuse_frozen(config, kind: str) -> None:
    """Refuse before building: with the VLM frozen, nothing upstream of its attention can learn."""
    if (
        config.gaze_sidecar
        and config.gaze_lambda > 0
        and config.train_expert_only
        and GazeLayer(config.gaze_layer) is not GazeLayer.expert
    ):
        raise NoKLGradient(
            f"gaze_{kind}: train_expert_only=true freezes every parameter the gaze KL at "
            f"gaze_layer={config.gaze_layer} reaches: {kl_fix(kind, config.gaze_layer)}"
        )


def gaze_forward(policy, parent_forward, batch, reduction: str):
    """The base policy's forward inside the capture, plus lambda * KL and the logged gaze statistics."""
    if not policy.config.gaze_sidecar:
        return parent_forward(batch, reduction=reduction)
    if policy._gaze is None:
        kind = policy.config.type.removeprefix("gaze_")
        adapter = PiAttention(
            policy,
            list(policy.config.image_features),
            policy.config.gaze_layer,
            policy.config.gaze_per_head,
            policy.config.gaze_rows,
        )
        policy._gaze = GazeTerm(policy.config, adapter, kl_fix(kind, policy.config.gaze_layer))
    term = policy._gaze
    term.adapter.cameras = [k for k in policy.config.image_features if k in term.sidecar.cameras]
    with term.adapter.capturing(batch):
        loss, out = parent_forward(batch, reduction=reduction)
    loss, stats = term.add_to(loss, batch, policy.named_parameters)
    out.update(stats)
    out["loss"] = float(loss.detach().mean())
    return loss, out


def export_pi_checkpoint(src: Path | str, dst: Path | str) -> Path:
    """Copy a gaze_pi0 / gaze_pi05 `pretrained_model` directory as the base type (`pi0` / `pi05`), which
    stock lerobot (`PI0Policy.from_pretrained`, `lerobot-eval --policy.path`) loads without this plugin.

    The weights are the base policy's already (the gaze term adds none); the config loses its gaze
    fields, and the saved pre-processor's gaze tokenizer step becomes lerobot's own `tokenizer_processor`
    (same settings; the instruction-row mask it also wrote is only read in training). Writes to a
    temporary directory renamed into place, so a failed export leaves nothing behind.
    """
    src, dst = Path(src), Path(dst)
    config = json.loads((src / "config.json").read_text())
    kind = str(config.get("type", ""))
    if kind not in ("gaze_pi0", "gaze_pi05"):
        raise ConfigError(
            f"{src}: a gaze_pi0 or gaze_pi05 checkpoint expected, its config.json says {kind!r}"
        )
    if dst.exists():
        raise ConfigError(f"{dst} exists: choose a new directory for the exported checkpoint")
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    gaze = {f.name for f in fields(GazeFields)} | {f.name for f in fields(PiGazeFields)}
    base = {k: v for k, v in config.items() if k not in gaze}
    base["type"] = kind.removeprefix("gaze_")
    (tmp / "config.json").write_text(json.dumps(base, indent=4))
    for path in tmp.glob("*processor*.json"):
        pipeline = json.loads(path.read_text())
        for step in pipeline.get("steps", []):
            if step.get("registry_name") == GAZE_TOKENIZER_STEP:
                step["registry_name"] = "tokenizer_processor"
                step["config"].pop("prompt_kind", None)
        path.write_text(json.dumps(pipeline, indent=2))
    tmp.rename(dst)
    return dst
