"""What every gaze_* policy shares: its extra config fields and the gaze term of its `forward`.

The term follows the adapter protocol of `gaze_train.backbones.base`: the adapter captures S during the
base policy's own forward, G comes from the sidecar by the batch's global `index` (which lerobot's
preprocessor passes through), and the KL is the lean trainer's (`gaze_loss`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gaze_train.backbones.base import (
    CameraAdapter,
    NoKLGradient,
    check_kl_reaches,
    gaze_loss,
    gaze_overlap,
)
from gaze_train.choices import GazeLayer
from gaze_train.errors import ConfigError, GazeMismatchError


@dataclass
class GazeFields:
    # A gaze-prep sidecar of the training dataset (DATASET/gaze/SOURCE); None trains the base policy.
    gaze_sidecar: str | None = None
    gaze_lambda: float = 0.1
    gaze_layer: str = "last"  # last | penultimate | expert (see the README's "Your lerobot VLA")
    gaze_per_head: bool = False  # mean of per-head KLs instead of the KL of the head average
    gaze_overlap_k: int = 10
    # The dataset the sidecar was made for (default: the sidecar's DATASET/gaze/SOURCE parent).
    gaze_dataset_root: str | None = None

    def check_gaze_fields(self) -> None:
        if self.gaze_lambda < 0:
            raise ConfigError(f"--policy.gaze_lambda={self.gaze_lambda} must be >= 0")
        try:
            GazeLayer(self.gaze_layer)
        except ValueError:
            raise ConfigError(
                f"--policy.gaze_layer={self.gaze_layer!r}: expected {', '.join(g.value for g in GazeLayer)}"
            )


class GazeTerm:
    """lambda * KL(G || S) for one policy: the sidecar opened and checked once, rows by batch index."""

    def __init__(self, config: Any, make_adapter: Callable[[list[str]], CameraAdapter], fix: str):
        """`make_adapter(cameras)` builds the backbone's adapter for the policy's cameras that have gaze
        (policy order); `fix` is what the refusal says when the KL reaches nothing. `config` is the
        lerobot policy's config with the `GazeFields`."""
        from gaze_prep.lerobot_io import LeRobotReader
        from gaze_prep.sidecar import GazeSidecar

        self.lam = float(config.gaze_lambda)
        self.k = int(config.gaze_overlap_k)
        self.fix = fix
        self.checked = False
        path = Path(os.path.expanduser(config.gaze_sidecar))
        self.sidecar = GazeSidecar(path)
        root = Path(config.gaze_dataset_root) if config.gaze_dataset_root else self.sidecar.path.parent.parent
        if not (root / "meta" / "info.json").is_file():
            raise ConfigError(
                f"{path}: cannot find the dataset it was made for at {root}; pass --policy.gaze_dataset_root"
            )
        self.sidecar.check_dataset(LeRobotReader.open(root).fingerprint())
        cameras = [key for key in config.image_features if key in self.sidecar.cameras]
        if not cameras:
            raise GazeMismatchError(
                f"{path}: gaze for {self.sidecar.cameras}, none of the policy's cameras "
                f"{list(config.image_features)}"
            )
        adapter = make_adapter(cameras)
        self.adapter = adapter
        if self.sidecar.grid != adapter.grid or str(self.sidecar.geometry) != str(adapter.geometry):
            raise GazeMismatchError(
                f"{path}: gaze patches are {self.sidecar.grid}x{self.sidecar.grid} {self.sidecar.geometry}, "
                f"the policy tokenises each camera as {adapter.grid}x{adapter.grid} {adapter.geometry}; re-run "
                f"gaze-prep annotate {root} --patch-grid {adapter.grid} --geometry {adapter.geometry} "
                f"(with the same --source) --overwrite"
            )
        missing = [c for c in adapter.cameras if c not in self.sidecar.cameras]
        if missing:
            raise GazeMismatchError(
                f"{path}: no gaze for camera {missing[0]} (it has {self.sidecar.cameras})"
            )
        self.columns = [self.sidecar.cameras.index(c) for c in adapter.cameras]

    def gaze_of(self, index: torch.Tensor, device) -> tuple[torch.Tensor, torch.Tensor]:
        idx = index.detach().cpu().numpy().astype(np.int64).reshape(-1)
        if idx.min() < 0 or idx.max() >= len(self.sidecar):
            raise GazeMismatchError(
                f"{self.sidecar.path}: batch index {int(idx.max())} is outside the sidecar's "
                f"{len(self.sidecar)} frames (a different dataset?)"
            )
        uniq, inverse = np.unique(idx, return_inverse=True)
        patches, valid = self.sidecar.rows(uniq)
        g = torch.as_tensor(np.asarray(patches)[inverse][:, self.columns], device=device)
        v = torch.as_tensor(np.asarray(valid)[inverse][:, self.columns], device=device).bool()
        return g.float(), v

    def add_to(self, loss: torch.Tensor, batch: dict, named_parameters) -> tuple[torch.Tensor, dict]:
        """loss + lambda * KL for the forward just captured; also the logged `gaze_kl`, `gaze_overlap`."""
        if "index" not in batch:
            raise ConfigError("the batch has no 'index' to look gaze up by (is it a LeRobotDataset batch?)")
        s = self.adapter.attention()
        g, valid = self.gaze_of(batch["index"], s.device)
        kl = gaze_loss(g, s if self.lam > 0 else s.detach(), valid)
        if self.lam > 0 and not self.checked:  # once: a refusal on the first step, not a silent no-op
            check_kl_reaches(kl, named_parameters(), self.fix)
            self.checked = True
        stats = {"gaze_kl": float(kl.detach()), "gaze_overlap": float(gaze_overlap(g, s, valid, self.k))}
        if self.lam > 0:
            loss = loss + self.lam * kl  # with reduction="none" the (batch-mean) KL is added to every sample
        return loss, stats


def refuse_frozen(config, kind: str, fix: str) -> None:
    """Refuse before building: with the VLM frozen, nothing upstream of its attention can learn."""
    if (
        config.gaze_sidecar
        and config.gaze_lambda > 0
        and config.train_expert_only
        and GazeLayer(config.gaze_layer) is not GazeLayer.expert
    ):
        raise NoKLGradient(
            f"gaze_{kind}: train_expert_only=true freezes every parameter the gaze KL at "
            f"gaze_layer={config.gaze_layer} reaches: {fix}"
        )


def forward_with_gaze(policy, term: GazeTerm, batch: dict, run: Callable[[], tuple]) -> tuple:
    """`run()` (the base policy's forward) inside the capture, plus lambda * KL and the gaze statistics."""
    with term.adapter.capturing(batch):
        loss, out = run()
    loss, stats = term.add_to(loss, batch, policy.named_parameters)
    out.update(stats)
    out["loss"] = float(loss.detach().mean())
    return loss, out
