"""What the gaze term must know of the lerobot-train run beyond the policy's config, and how it checks it.

lerobot 0.6.1 hands a policy its config, the dataset's stats and metadata (`make_policy`,
policies/factory.py), nothing of the run: `--rename_map` stops at `make_policy`'s consistency check and the
preprocessor, `--dataset.image_transforms` at the dataset, `--resume` at the train script. So the user
states the two that matter in the policy's own fields (`GazeRunFields`), and the first training batch is
checked against them: its camera keys, and (with lambda > 0) its frames against the dataset's own frames
at the batch's `index`, decoded without transforms. What cannot be checked is refused (fail closed).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import torch

from gaze_train.choices import choose
from gaze_train.errors import ConfigError, GazeMismatchError

# torchvision / lerobot image transforms that change pixel values but not where things are: the gaze rows,
# computed on the unaugmented frame, still point at the same tokens.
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
FRAMES_CHECKED = 4  # samples of the first batch compared with the dataset's frames
SAME_MEAN = 2 / 255  # a frame is the dataset's if it differs by at most this on average...
SAME_PEAK, SAME_PEAK_SHARE = 16 / 255, 1e-3  # ...and by more than SAME_PEAK in at most this share of values
RUN_FIELDS = ("gaze_image_transforms", "gaze_rename_map")
EMPTY_CAMERA = ".empty_camera_"  # SmolVLA / Pi0's `empty_cameras` placeholders, in no dataset


class ImageTransforms(StrEnum):
    """What the run's `--dataset.image_transforms` do to the frames, as the user states it."""

    none = "none"  # off (lerobot's default): checked, the first batch's frames are the dataset's
    photometric = "photometric"  # colours only (ColorJitter, SharpnessJitter, blur, ...): trusted


@dataclass
class GazeRunFields:
    """The gaze term's fields that describe the lerobot-train run, not the policy (`--policy.gaze_*`).

    Args:
        gaze_image_transforms: `none` when `--dataset.image_transforms` is off (checked on the first batch),
            `photometric` when it only changes colours (stated; the plugin cannot tell what a transform
            does). Transforms that move pixels cannot train with lambda > 0: the sidecar's rows are of the
            unaugmented frames.
        gaze_rename_map: the run's `--rename_map` (dataset key -> policy key), which lerobot does not give
            the policy: the sidecar names cameras by the dataset's keys. Checked on the first batch.

    Like `--rename_map` and `--dataset.image_transforms`, they are saved in the run's train_config.json
    (so `--resume` keeps them) but not in the policy's config.json: a new run from a checkpoint states its
    own, and the exported config is the base policy's.
    """

    gaze_image_transforms: ImageTransforms = ImageTransforms.none
    gaze_rename_map: dict[str, str] = field(default_factory=dict)

    def check_run_fields(self) -> None:
        self.gaze_image_transforms = choose(
            ImageTransforms, self.gaze_image_transforms, "--policy.gaze_image_transforms"
        )

    def _save_pretrained(self, save_directory: Path) -> None:
        super()._save_pretrained(save_directory)  # type: ignore[misc]  # lerobot's, next in the MRO
        path = Path(save_directory) / "config.json"
        config = json.loads(path.read_text())
        for name in RUN_FIELDS:
            config.pop(name, None)
        path.write_text(json.dumps(config, indent=4))


def rename_flag(rename: dict[str, str]) -> str:
    return f"--policy.gaze_rename_map='{json.dumps(rename)}'"


def policy_cameras(config: Any, sidecar_cameras: list[str], dataset_cameras: list[str]) -> dict[str, str]:
    """{policy key: dataset key} of the policy's cameras that have gaze, in the policy's order.

    A policy camera that is neither a dataset camera nor a `gaze_rename_map` target means the run renames
    cameras the plugin was not told about: refused, since the KL would silently leave them out."""
    rename: dict[str, str] = dict(config.gaze_rename_map)
    image_features: dict[str, Any] = getattr(config, "image_features", {})
    known = set(dataset_cameras) | set(rename.values())
    unknown = [k for k in image_features if k not in known and EMPTY_CAMERA not in k]
    if unknown:
        raise ConfigError(
            f"the policy's cameras {unknown} are not the dataset's {dataset_cameras}: pass the run's "
            "--rename_map (dataset key -> policy key) as --policy.gaze_rename_map too"
        )
    dataset_key = {rename.get(c, c): c for c in sidecar_cameras}
    return {key: dataset_key[key] for key in image_features if key in dataset_key}


def default_photometric() -> str:
    """lerobot's default transform set less what moves pixels: the `--dataset.image_transforms.tfs` value
    that keeps the photometric part of `--dataset.image_transforms.enable=true`."""
    from lerobot.transforms import ImageTransformsConfig

    kept = {
        name: {"weight": t.weight, "type": t.type, "kwargs": t.kwargs}
        for name, t in ImageTransformsConfig().tfs.items()
        if t.type in PHOTOMETRIC
    }
    return json.dumps(kept, default=list)


def same_frame(a: torch.Tensor, b: torch.Tensor) -> bool:
    """The same decoded frame (decoders may differ by a level or two), not an augmented one."""
    if a.shape != b.shape:
        return False
    d = (a.float() - b.float()).abs()
    return float(d.mean()) <= SAME_MEAN and float((d > SAME_PEAK).float().mean()) <= SAME_PEAK_SHARE


def shown(frame: torch.Tensor, item: dict[str, Any], cameras: list[str]) -> str | None:
    """The dataset camera whose frame `frame` is, if any."""
    return next((c for c in cameras if same_frame(frame, item[c])), None)


class RunCheck:
    """The first training batch checked against what the user stated of the run (`GazeRunFields`)."""

    def __init__(self, config: Any, cameras: dict[str, str], dataset_meta: Any):
        self.config = config
        self.cameras = cameras  # policy key -> dataset key
        self.meta = dataset_meta
        self.done = False

    def __call__(self, batch: dict[str, Any]) -> None:
        if self.done:
            return
        missing = {p: d for p, d in self.cameras.items() if p not in batch}
        if missing:
            raise GazeMismatchError(
                f"the batch has no {list(missing)} (the dataset's {list(missing.values())} after "
                f"--policy.gaze_rename_map={json.dumps(self.config.gaze_rename_map)}): pass the run's "
                "--rename_map (dataset key -> policy key) as --policy.gaze_rename_map"
            )
        if self.config.gaze_lambda > 0 and self.config.gaze_image_transforms is ImageTransforms.none:
            self.check_frames(batch)
        self.done = True

    def check_frames(self, batch: dict[str, Any]) -> None:
        """The batch's frames are the dataset's at its `index` (no transform, the stated camera map)."""
        from lerobot.configs.types import NormalizationMode
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        visual = getattr(self.config, "normalization_mapping", {}).get("VISUAL")
        if visual not in (None, NormalizationMode.IDENTITY):
            raise ConfigError(
                f"normalization_mapping VISUAL={visual}: the plugin cannot compare the batch's frames with "
                "the dataset's to check they are unaugmented; pass --policy.gaze_image_transforms="
                "photometric if the run's --dataset.image_transforms only change colours"
            )
        dataset = LeRobotDataset(self.meta.repo_id, root=self.meta.root)
        every = list(self.meta.camera_keys)
        for j, index in enumerate(batch["index"][:FRAMES_CHECKED].tolist()):
            item = dataset[int(index)]
            if int(item["index"]) != int(index):
                raise ConfigError(f"{self.meta.root}: frame {index} is not at position {index}")
            for key, source in self.cameras.items():
                frame = batch[key][j].detach().cpu()
                if same_frame(frame, item[source]):
                    continue
                shows = shown(frame, item, every)
                if shows is not None:
                    # The map the frames say, for the cameras they identify; other entries kept.
                    seen = {shown(batch[k][j].detach().cpu(), item, every): k for k in self.cameras}
                    fix = {d: p for d, p in self.config.gaze_rename_map.items() if d not in every}
                    fix.update({d: p for d, p in seen.items() if d is not None and d != p})
                    raise GazeMismatchError(
                        f"the batch's {key} shows the dataset's {shows}, not {source} (the run's "
                        f"--rename_map): pass the same map as {rename_flag(fix)}"
                    )
                raise ConfigError(
                    f"--policy.gaze_lambda>0: the batch's {key} frames are not the dataset's {source} frames "
                    "(--dataset.image_transforms on?), and the sidecar's rows are of the unaugmented frames: "
                    "keep only photometric transforms, --dataset.image_transforms.tfs="
                    f"'{default_photometric()}', and pass --policy.gaze_image_transforms=photometric; or "
                    "disable them"
                )
