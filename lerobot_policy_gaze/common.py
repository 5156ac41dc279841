"""What every gaze_* policy shares: the gaze term of its `forward` and the refusals before it is built.

The term follows the adapter protocol of `gaze_train.backbones.base`: the adapter captures S during the
base policy's own forward, G comes from the sidecar by the batch's global `index` (which lerobot's
preprocessor passes through), and the KL is the lean trainer's (`gaze_train.kl.gaze_term`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gaze_common.errors import SidecarMismatchError
from gaze_train.backbone_registry import BACKBONES, Backbone, kl_fix
from gaze_train.backbones.base import CameraAdapter
from gaze_train.choices import GazeLayer
from gaze_train.errors import ConfigError, GazeMismatchError
from gaze_train.gaze_settings import GazeFields
from gaze_train.kl import NoKLGradient, check_kl_reaches, gaze_term
from lerobot_policy_gaze.run import RunCheck, policy_cameras


@dataclass(frozen=True)
class RunContext:
    """What the gaze term needs of the run training the policy, beyond its config: lerobot's metadata of
    the dataset it trains on (`make_policy(cfg, ds_meta=...)` hands it to the policy's `__init__`). The
    rest of the run (`--rename_map`, `--dataset.image_transforms`) the user states in the config's
    `GazeRunFields`, checked on the first batch (`lerobot_policy_gaze.run`)."""

    dataset_meta: Any = None  # lerobot's LeRobotDatasetMetadata; None outside make_policy(ds_meta=...)


class GazeTerm:
    """lambda * KL(G || S) for one policy: the sidecar opened and checked once, rows by batch index."""

    def __init__(
        self,
        config: GazeFields,
        context: RunContext,
        make_adapter: Callable[[list[str]], CameraAdapter],
        fix: str,
    ):
        """`make_adapter(cameras)` builds the backbone's adapter for the policy's cameras that have gaze
        (policy order); `fix` is what the refusal says when the KL reaches nothing. `config` is the
        lerobot policy's config with the `GazeFields`."""
        from gaze_common.lerobot_io import LeRobotReader
        from gaze_common.sidecar import GazeSidecar

        self.settings = config.gaze_settings
        self.fix = fix
        self.checked = False
        path = Path(os.path.expanduser(str(config.gaze_sidecar)))
        self.sidecar = GazeSidecar(path)
        meta = context.dataset_meta
        if meta is None or getattr(meta, "root", None) is None:
            raise ConfigError(
                f"{path}: the gaze term needs the training dataset's metadata to check the sidecar "
                "against; build the policy with lerobot's make_policy(cfg, ds_meta=dataset.meta)"
            )
        # The sidecar names cameras by the dataset's keys; the policy sees them renamed by --rename_map,
        # which the user states as --policy.gaze_rename_map (checked on the first batch).
        rename = dict(getattr(config, "gaze_rename_map", {}))
        dataset_key = policy_cameras(config, self.sidecar.cameras, list(meta.camera_keys))
        if not dataset_key:
            image_features: dict[str, Any] = getattr(config, "image_features", {})
            raise GazeMismatchError(
                f"{path}: gaze for {self.sidecar.cameras}, none of the policy's cameras "
                f"{list(image_features)}"
                + (f" (after --policy.gaze_rename_map {json.dumps(rename)})" if rename else "")
            )
        self.adapter = make_adapter(list(dataset_key))
        sidecar_cameras = [dataset_key[c] for c in self.adapter.cameras]
        # The check `gaze-train fit` and `overlap` ask too: the dataset, the cameras, the adapter's token
        # grid and geometry, every row a distribution, some valid gaze per camera.
        plugin = getattr(config, "type", None)  # e.g. "gaze_smolvla": the refusal names --for-policy smolvla
        self.sidecar.check_fits(
            LeRobotReader.open(meta.root),
            sidecar_cameras,
            self.adapter.grid,
            str(self.adapter.geometry),
            policy=next((str(b) for b, e in BACKBONES.items() if e.plugin and e.plugin == plugin), None),
        )
        # Checksums verified; every checkpoint's config records the gaze it was trained with, and a policy
        # loaded from one (`--resume`, `--policy.path`: the policy cannot tell which) refuses other gaze.
        recorded = getattr(config, "gaze_identity", None)
        try:
            config.gaze_identity = self.sidecar.check_identity(recorded, "the checkpoint's config")
        except SidecarMismatchError as e:
            raise SidecarMismatchError(
                f"{e} (a new run from this checkpoint on this gaze: pass --policy.gaze_identity=null)"
            ) from None
        self.columns = [self.sidecar.cameras.index(c) for c in sidecar_cameras]
        self.run_check = RunCheck(config, {k: dataset_key[k] for k in self.adapter.cameras}, meta)

    def gaze_of(self, index: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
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

    def add_to(
        self,
        loss: torch.Tensor,
        batch: dict[str, Any],
        named_parameters: Callable[[], Iterable[tuple[str, torch.nn.Parameter]]],
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """loss + lambda * KL for the forward just captured; also the logged `gaze_kl`, `gaze_overlap`."""
        if "index" not in batch:
            raise ConfigError("the batch has no 'index' to look gaze up by (is it a LeRobotDataset batch?)")
        lam = self.settings.weight
        s = self.adapter.attention()
        g, valid = self.gaze_of(batch["index"], s.device)
        kl, overlap = gaze_term(g, s, valid, self.settings, lam > 0)
        # Once, on the first batch with any valid gaze (a batch without any has a constant KL, which
        # says nothing about which parameters the KL reaches): a refusal up front, not a silent no-op.
        if lam > 0 and not self.checked and bool(valid.any()):
            check_kl_reaches(kl, named_parameters(), self.fix)
            self.checked = True
        stats = {"gaze_kl": float(kl.detach()), "gaze_overlap": float(overlap)}
        if lam > 0:
            loss = loss + lam * kl  # with reduction="none" the (batch-mean) KL is added to every sample
        return loss, stats


def refuse_frozen(config: Any, backbone: Backbone) -> None:
    """Refuse before building: with the VLM frozen, nothing upstream of its attention can learn."""
    settings = config.gaze_settings
    if (
        config.gaze_sidecar
        and settings.weight > 0
        and config.train_expert_only
        and settings.layer is not GazeLayer.expert
    ):
        raise NoKLGradient(
            f"{BACKBONES[backbone].plugin}: train_expert_only=true freezes every parameter the gaze KL at "
            f"gaze_layer={settings.layer} reaches: {kl_fix(backbone, settings.layer)}"
        )


def forward_with_gaze(
    policy: torch.nn.Module,
    term: GazeTerm,
    batch: dict[str, Any],
    run: Callable[[], tuple[torch.Tensor, dict[str, Any]]],
) -> tuple[torch.Tensor, dict[str, Any]]:
    """`run()` (the base policy's forward) inside the capture, plus lambda * KL and the gaze statistics.
    The first batch is checked against what the user stated of the run before the forward runs."""
    term.run_check(batch)
    with term.adapter.capturing(batch):
        loss, out = run()
    loss, stats = term.add_to(loss, batch, policy.named_parameters)
    out.update(stats)
    out["loss"] = float(loss.detach().mean())
    return loss, out
