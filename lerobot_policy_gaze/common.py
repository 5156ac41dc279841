"""What every gaze_* policy shares: the gaze term of its `forward` and the refusals before it is built.

The term follows the adapter protocol of `gaze_train.backbones.base`: the adapter captures S during the
base policy's own forward, G comes from the sidecar by the batch's global `index` (which lerobot's
preprocessor passes through), and the KL is the lean trainer's (`gaze_train.kl.gaze_term`).
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch

from gaze_train.backbones.base import CameraAdapter
from gaze_train.backbones.registry import BACKBONES, Backbone, kl_fix
from gaze_train.choices import GazeLayer
from gaze_train.errors import ConfigError, GazeMismatchError
from gaze_train.gaze_settings import GazeFields
from gaze_train.kl import NoKLGradient, check_kl_reaches, gaze_term

# torchvision / lerobot image transforms that change pixel values but not where things are: the gaze rows,
# computed on the unaugmented frame, still point at the same tokens. Any other transform is refused.
PHOTOMETRIC = frozenset(
    {
        "ColorJitter",
        "SharpnessJitter",
        "RandomAdjustSharpness",
        "RandomAutocontrast",
        "RandomEqualize",
        "RandomGrayscale",
        "Grayscale",
        "GaussianBlur",
        "GaussianNoise",
        "RandomPosterize",
        "RandomSolarize",
        "RandomInvert",
        "RandomPhotometricDistort",
        "Identity",
    }
)


@dataclass(frozen=True)
class RunContext:
    """What the gaze term needs of the run training the policy, beyond its config: lerobot's metadata of
    the dataset it trains on (`make_policy(cfg, ds_meta=...)`) and `--rename_map` (dataset key -> policy
    key), which lerobot's preprocessor applies to the batch but the sidecar's camera keys do not know."""

    dataset_meta: Any = None  # lerobot's LeRobotDatasetMetadata; None outside make_policy(ds_meta=...)
    rename_map: dict[str, str] = field(default_factory=dict)
    resume: bool = False  # lerobot-train --resume=true: the sidecar must hold the gaze it trained on


def lerobot_train_config() -> Any:
    """The `TrainPipelineConfig` of the `lerobot-train` run building this policy, or None.

    lerobot gives a policy its own config and the dataset's metadata, not the run's: `--rename_map` and
    the dataset's `image_transforms` live only on the `cfg` that lerobot's `train(cfg)` holds while it
    calls `make_policy`. So look for it up the call stack (train -> make_policy -> the policy's
    `__init__`); any other caller (a script, lerobot-eval) has none and gets None."""
    from lerobot.configs.train import TrainPipelineConfig

    frame: FrameType | None = sys._getframe(1)
    while frame is not None:
        cfg = frame.f_locals.get("cfg")
        if isinstance(cfg, TrainPipelineConfig):
            return cfg
        frame = frame.f_back
    return None


def refuse_geometric_transforms(transforms: Any) -> None:
    """Refuse lerobot image augmentation that moves pixels (`RandomAffine`, crops, flips...) under a KL:
    the sidecar's rows were computed on the unaugmented frame, so a shifted image puts the gaze on the
    wrong tokens. Photometric transforms pass (see docs/design-notes.md, "Image augmentation")."""
    if transforms is None or not transforms.enable:
        return
    active = {name: t for name, t in transforms.tfs.items() if t.weight > 0}
    moving = {name: t.type for name, t in active.items() if t.type not in PHOTOMETRIC}
    if not moving:
        return
    kept = {
        name: {"weight": t.weight, "type": t.type, "kwargs": t.kwargs}
        for name, t in active.items()
        if name not in moving
    }
    listed = ", ".join(f"{name} ({kind})" for name, kind in moving.items())
    raise ConfigError(
        f"--dataset.image_transforms moves pixels under the gaze ({listed}): the sidecar's rows are of "
        "the unaugmented frames; with --policy.gaze_lambda>0 keep only photometric transforms, "
        f"--dataset.image_transforms.tfs='{json.dumps(kept, default=list)}', or disable them"
    )


def run_context(config: Any, dataset_meta: Any) -> RunContext:
    """Called by each gaze_* policy's `__init__` (inside lerobot's make_policy): refuses augmentation that
    moves pixels before anything is built, and keeps what the gaze term needs at the first step."""
    if not config.gaze_sidecar:
        return RunContext(dataset_meta)
    train = lerobot_train_config()
    if train is None:
        return RunContext(dataset_meta)
    if config.gaze_lambda > 0:
        refuse_geometric_transforms(train.dataset.image_transforms)
    return RunContext(dataset_meta, dict(train.rename_map or {}), bool(train.resume))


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
        # The sidecar names cameras by the dataset's keys; the policy sees them renamed by --rename_map.
        dataset_key = {context.rename_map.get(c, c): c for c in self.sidecar.cameras}
        image_features: dict[str, Any] = getattr(config, "image_features", {})
        cameras = [key for key in image_features if key in dataset_key]
        if not cameras:
            raise GazeMismatchError(
                f"{path}: gaze for {self.sidecar.cameras}, none of the policy's cameras "
                f"{list(image_features)}"
                + (f" (after --rename_map {context.rename_map})" if context.rename_map else "")
            )
        self.adapter = make_adapter(cameras)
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
        # Checksums verified; a resumed run refuses other gaze than it trained on, and every checkpoint's
        # config records the gaze it was trained with.
        recorded = getattr(config, "gaze_identity", None) if context.resume else None
        where = "the resumed checkpoint's config (gaze_identity)"
        config.gaze_identity = self.sidecar.check_identity(recorded, where)
        self.columns = [self.sidecar.cameras.index(c) for c in sidecar_cameras]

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
    """`run()` (the base policy's forward) inside the capture, plus lambda * KL and the gaze statistics."""
    with term.adapter.capturing(batch):
        loss, out = run()
    loss, stats = term.add_to(loss, batch, policy.named_parameters)
    out.update(stats)
    out["loss"] = float(loss.detach().mean())
    return loss, out
