"""A lerobot VLA behind the trainer's policy contract (`base.TrainablePolicy`): what `gaze-train fit`,
`overlap` and `eval` hold for `--policy smolvla | pi0 | pi05`.

`LerobotTrainable` builds lerobot's own config and policy from the run's `PolicyConfig` (features from
its cameras and sizes, `cfg.lerobot` for any other field), keeps the dataset's stats in buffers (so a
checkpoint is self-contained) and passes the trainer's batches (canvases in [0, 1], raw state and
actions, task strings) through lerobot's own pre-processor. Its forward returns the action loss and the
S its adapter captured. A backbone subclass says which lerobot classes, which config fields and which
adapter (`SmolVLATrainable` in `smolvla`, `PiTrainable` in `pi0`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import torch

from gaze_train.backbones.base import CameraAdapter, Processor, Stats
from gaze_train.kl import head_mean

if TYPE_CHECKING:
    from gaze_train.config import PolicyConfig


def stat_tensor(s: dict[str, Any], key: str, dim: int, default: float) -> torch.Tensor:
    """A dataset statistic as a `[dim]` buffer (`default` where the dataset has none); stds >= 1e-3."""
    value = np.asarray(s.get(key, np.full(dim, default)), np.float32).reshape(dim)
    t = torch.as_tensor(value)
    return t.clamp_min(1e-3) if key == "std" else t


class LerobotTrainable(torch.nn.Module):
    """lerobot's policy `self.policy`, its gaze adapter `self.adapter`, the dataset's stats as buffers
    (`state_<key>`, `action_<key>` for each of `STAT_KEYS`)."""

    STAT_KEYS: ClassVar[tuple[str, ...]] = ("mean", "std")
    adapter: CameraAdapter
    state_mean: torch.Tensor  # buffers (registered by name in __init__)
    state_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor

    def __init__(self, cfg: PolicyConfig, stats: Stats | None = None) -> None:
        super().__init__()
        from lerobot.configs.types import FeatureType, PolicyFeature

        self.cfg = cfg
        size = cfg.grid * cfg.patch_px
        config_cls, policy_cls = self.lerobot_classes()
        fields = dict(
            train_expert_only=cfg.train_expert_only,
            freeze_vision_encoder=cfg.freeze_vision_encoder,
            chunk_size=cfg.chunk,
            n_action_steps=cfg.n_action_steps,
            device="cpu",
            **self.config_fields(size),
        )
        config = config_cls(**{**fields, **cfg.lerobot})
        config.input_features = {k: PolicyFeature(FeatureType.VISUAL, (3, size, size)) for k in cfg.cameras}
        config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (cfg.state_dim,))
        config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (cfg.action_dim,))}
        if cfg.pretrained:
            self.policy = policy_cls.from_pretrained(cfg.pretrained, config=config)
        else:
            self.policy = policy_cls(config)
        self.adapter = self.make_adapter()
        for name, dim in (("state", cfg.state_dim), ("action", cfg.action_dim)):
            s = self.stats_of((stats or {}).get("observation.state" if name == "state" else "action", {}))
            for key, default in zip(self.STAT_KEYS, (0.0, 1.0, -1.0, 1.0), strict=False):
                self.register_buffer(f"{name}_{key}", stat_tensor(s, key, dim, default))
        self._processors: tuple[Processor, Processor] | None = None
        self._queue: list[torch.Tensor] = []

    # --- what a backbone gives ---------------------------------------------------------------------------

    def lerobot_classes(self) -> tuple[Any, Any]:
        """(lerobot's config class, its policy class)."""
        raise NotImplementedError

    def config_fields(self, size: int) -> dict[str, Any]:
        """The backbone's own config fields for a `size` px square canvas."""
        raise NotImplementedError

    def make_adapter(self) -> CameraAdapter:
        raise NotImplementedError

    def _build_processors(self) -> tuple[Processor, Processor]:
        """lerobot's own (pre, post) processors with the stats kept in this module's buffers."""
        raise NotImplementedError

    def stats_of(self, s: dict[str, Any]) -> dict[str, Any]:
        """The dataset's statistics of one feature as the buffers take them (a backbone may fill gaps)."""
        return s

    def buffered_stats(self) -> dict[str, dict[str, torch.Tensor]]:
        return {
            feature: {key: getattr(self, f"{name}_{key}").cpu() for key in self.STAT_KEYS}
            for name, feature in (("state", "observation.state"), ("action", "action"))
        }

    def unnormalise(self, actions: torch.Tensor) -> torch.Tensor:
        """A chunk from lerobot's `predict_action_chunk` (normalised units) in the dataset's units."""
        return actions.float() * self.action_std + self.action_mean

    # --- the trainer's contract ----------------------------------------------------------------------------

    def processors(self) -> tuple[Processor, Processor]:
        """lerobot's (pre, post) processors, built on first use: after a checkpoint's buffers are loaded."""
        if self._processors is None:
            self._processors = self._build_processors()
        return self._processors

    def _preprocess(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        tasks: list[str],
        action: torch.Tensor | None = None,
    ) -> dict[str, Any]:
        raw: dict = {key: images[:, i].float() for i, key in enumerate(self.cfg.cameras)}
        raw["observation.state"] = state.float()
        raw["action"] = (
            action.float()
            if action is not None
            else torch.zeros(state.shape[0], self.cfg.chunk, self.cfg.action_dim, device=state.device)
        )
        raw["task"] = list(tasks)
        batch = self.processors()[0](raw)
        return {k: v.to(state.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}

    def forward(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        tasks: list[str],
        action: torch.Tensor,
        action_is_pad: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = self._preprocess(images, state, tasks, action)
        batch["action_is_pad"] = action_is_pad
        with self.adapter.capturing(batch):
            loss, _ = self.policy.forward(batch)
        return loss, self.adapter.attention()

    @torch.no_grad()
    def encode(
        self, images: torch.Tensor, state: torch.Tensor, tasks: list[str]
    ) -> tuple[None, torch.Tensor]:
        """(None, S): S from a training-style forward (the VLM layers' S does not depend on the actions)."""
        batch = self._preprocess(images, state, tasks)
        with self.adapter.capturing(batch):
            self.policy.forward(batch)
        return None, head_mean(self.adapter.attention())

    @torch.no_grad()
    def predict_chunk(
        self, images: torch.Tensor, state: torch.Tensor, tasks: list[str]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = self._preprocess(images, state, tasks)
        self.adapter.capture.close()
        actions = self.unnormalise(self.policy.predict_action_chunk(batch)).to(state.device)
        return actions, self.encode(images, state, tasks)[1]

    def reset(self) -> None:
        self._queue.clear()
        self.policy.reset()

    @torch.no_grad()
    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        from gaze_train.model.policy import image_tensor
        from gaze_train.model.vision import to_canvas

        if not self._queue:
            device = self.state_mean.device
            size = self.cfg.grid * self.cfg.patch_px
            views = [
                to_canvas(image_tensor(observation[k]).to(device), size, self.cfg.geometry, antialias=False)
                for k in self.cfg.cameras
            ]
            state = torch.as_tensor(observation["observation.state"], dtype=torch.float32, device=device)
            actions, _ = self.predict_chunk(torch.stack(views)[None], state[None], [observation["task"]])
            self._queue.extend(actions[0, : self.cfg.n_action_steps].cpu())
        return self._queue.pop(0).numpy()
