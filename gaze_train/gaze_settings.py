"""The gaze term's settings, one vocabulary for both trainers (the term itself is `gaze_train.kl`).

`GazeSettings` is what the loss code reads (the trainer's step, the plugin's `GazeTerm`, the adapters): the
KL's weight, whether it pulls every head or the head average, which attention and which language rows
S is made of, and the k of the logged top-k overlap, as typed members. Each trainer keeps the spelling
its users type and converts once:

- `gaze-train fit`: `FitConfig.lambda_` / `kl_heads` / `overlap_k` and `PolicyConfig.gaze_layer`
  (`--lambda`, `--kl-heads`, `--gaze-layer`, and the JSON keys of configs and saved runs);
- lerobot-train: the plugin config's `GazeFields` (`--policy.gaze_lambda=...`), which lerobot's draccus
  parses and saves with every checkpoint.

Both give their `gaze_settings` property (docs/design-notes.md, "One vocabulary for the gaze knobs").
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

from gaze_common import settings_cli
from gaze_common.settings_cli import Range, bounded, integer
from gaze_train.choices import GazeLayer, GazeRows, choose
from gaze_train.errors import ConfigError

# The numbers of the gaze knobs, one rule for both doors: `gaze-train fit --lambda` / config.json's
# `overlap_k` (FitConfig) and lerobot-train's `--policy.gaze_lambda` / `gaze_overlap_k` (GazeFields).
WEIGHT_RANGE = Range(0)
OVERLAP_K_RANGE = integer(1)


@dataclass(frozen=True)
class GazeSettings:
    """lambda * KL(G || S) and its logged overlap.

    Args:
        weight: lambda, the KL's weight in the loss (0: the KL and overlap are logged, not trained).
        per_head: the mean of per-head KLs (every head that reads a view is pulled toward gaze) instead of
            the KL of the head-averaged attention.
        layer: lerobot backbones: which attention S is (`last`, `penultimate` VLM layer, or `expert`).
        rows: lerobot backbones: which language rows are S's queries (`task-text` or `all-lang`).
        overlap_k: the k of the logged top-k attention-gaze overlap.
    """

    weight: float = 0.1
    per_head: bool = False
    layer: GazeLayer = GazeLayer.last
    rows: GazeRows = GazeRows.task_text
    overlap_k: int = 10

    def __post_init__(self) -> None:
        # JSON and lerobot's flags give strings; a typo is one line naming the flag, not a later KeyError.
        object.__setattr__(self, "layer", choose(GazeLayer, self.layer, "gaze_layer"))
        object.__setattr__(self, "rows", choose(GazeRows, self.rows, "gaze_rows"))


DEFAULT = GazeSettings()


@dataclass
class GazeFields:
    """The gaze term's fields of every gaze_* lerobot policy config (`--policy.gaze_*`); see `GazeSettings`.

    Args:
        gaze_sidecar: a gaze-prep sidecar of the training dataset (anywhere: it is checked against the
            dataset lerobot trains on); None trains the base policy.
        gaze_lambda: `GazeSettings.weight`.
        gaze_layer: `GazeSettings.layer` (see docs/guide.md, "Your lerobot VLA").
        gaze_per_head: `GazeSettings.per_head`.
        gaze_overlap_k: `GazeSettings.overlap_k`.
        gaze_rows: `GazeSettings.rows`: the instruction's own tokens (not the newline lerobot appends, nor
            Pi0.5's state part), or every real token of the prompt.
        gaze_identity: the sidecar's identity (`GazeSidecar.identity`, a digest of its arrays'
            checksums), written by the first training step and saved with every checkpoint; a resumed
            run refuses a sidecar whose gaze is another. Not set by hand.
    """

    gaze_sidecar: str | None = None
    gaze_lambda: float = field(default=DEFAULT.weight, metadata=bounded(WEIGHT_RANGE))
    gaze_layer: GazeLayer = DEFAULT.layer
    gaze_per_head: bool = DEFAULT.per_head
    gaze_overlap_k: int = field(default=DEFAULT.overlap_k, metadata=bounded(OVERLAP_K_RANGE))
    gaze_rows: GazeRows = DEFAULT.rows
    gaze_identity: str | None = None

    @property
    def gaze_settings(self) -> GazeSettings:
        return GazeSettings(
            self.gaze_lambda, self.gaze_per_head, self.gaze_layer, self.gaze_rows, self.gaze_overlap_k
        )

    def check_gaze_fields(self) -> None:
        """Refuse a value no run could use, naming the flag (by the rules `FitConfig.check` applies to
        the same knobs); the choices become members."""
        settings_cli.check(self, ConfigError, "--policy.", unflagged="{}", kind=GazeFields)
        if self.gaze_sidecar:  # absolute, so that a resume from another directory finds it
            self.gaze_sidecar = str(Path(os.path.expanduser(self.gaze_sidecar)).absolute())


# What `gaze-train export` drops from a gaze_* checkpoint's config to make it its base type's.
GAZE_FIELDS = (
    *(f.name for f in fields(GazeFields)),
    "gaze_dataset_root",  # a field of checkpoints written before it was dropped
)
