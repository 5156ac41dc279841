"""Configs of a policy and of a training run: documented dataclasses, saved as JSON in the run directory.

`FitConfig` is what `gaze-train fit` resolves from its defaults, an optional `--config FILE` (JSON, any
subset of the fields, `policy` nested) and the command-line flags, in that order. The resolved config is
written to `RUN_DIR/config.json`; `--resume` and `gaze-train eval` read it back, so a run is described by
that one file plus its checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaze_common import settings_cli
from gaze_common.io import write_text_atomic
from gaze_common.patches import Geometry
from gaze_common.settings_cli import SEED_LIMIT, Range, bounded, flag, integer
from gaze_train.backbone_registry import BACKBONES, Backbone, backbones_help, gaze_layer_help
from gaze_train.choices import (
    ActionHead,
    AttentionForm,
    AttentionLayers,
    GazeLayer,
    KLHeads,
    LanguageEncoder,
    MixedPrecision,
    VisionTrunk,
    choose,
)
from gaze_train.errors import ConfigError
from gaze_train.gaze_settings import DEFAULT as GAZE_DEFAULT
from gaze_train.gaze_settings import OVERLAP_K_RANGE, WEIGHT_RANGE, GazeSettings

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


@dataclass
class PolicyConfig:
    """The policy: the lean VLA (sizes default to a CPU-trainable policy; scale `dim`/`depth` up on GPUs)
    or, with `backbone`, one of lerobot's VLAs through its gaze adapter (`gaze_train.backbones`)."""

    # "lean" or a lerobot VLA ("smolvla", "pi0", "pi05"); see gaze_train.backbone_registry.
    backbone: Backbone = field(default=Backbone.lean, metadata=flag(backbones_help(), "--policy"))
    vlm: str | None = field(
        default=None,
        metadata=flag(
            "smolvla: a local VLM directory (config + processor), SmolVLA's vlm_model_name. "
            "pi0 / pi05: a local PaliGemma tokenizer directory (default google/paligemma-3b-pt-224, "
            "from the local Hugging Face cache).",
            path=True,
            show_default=False,
        ),
    )
    pretrained: str | None = field(
        default=None,
        metadata=flag(
            "smolvla / pi0 / pi05: a local lerobot checkpoint of that policy to start from.",
            path=True,
            show_default=False,
        ),
    )
    # None: the backbone's default (`registry.BackboneEntry.gaze_layer`); a run's config.json records the
    # one it used.
    gaze_layer: GazeLayer | None = field(default=None, metadata=flag(gaze_layer_help(), show_default=False))
    per_head: bool = False  # FitConfig.kl_heads == each, recorded here (set from FitConfig.gaze_settings)
    # Unlike lerobot's default (True), which freezes every parameter the KL reaches.
    train_expert_only: bool = field(
        default=False,
        metadata=flag(
            "smolvla / pi0 / pi05: freeze the VLM as lerobot's train_expert_only=true does (the KL "
            "then reaches only --gaze-layer expert).",
            off="--train-vlm",
        ),
    )
    # A randomly initialised trunk always trains.
    freeze_vision_encoder: bool = field(
        default=True,
        metadata=flag(
            "Keep pretrained vision weights fixed (the lean policy's pretrained trunk, or lerobot's "
            "vision encoder) or fine-tune them.",
            "--freeze-vision",
            off="--train-vision",
        ),
    )
    # Any other fields of the lerobot policy's config (e.g. {"num_vlm_layers": 2}).
    lerobot: dict[str, Any] = field(default_factory=dict)
    # Filled from the dataset (and checked against the sidecar) when a run starts.
    cameras: list[str] = field(default_factory=list)  # dataset keys, in the sidecar's order
    state_dim: int = field(default=0, metadata=bounded(integer(0)))
    action_dim: int = field(default=0, metadata=bounded(integer(0)))
    # Token geometry: each view becomes `grid x grid` tokens of a square `grid * patch_px` image. It must
    # equal the sidecar's grid and geometry, which say where gaze mass lands on those tokens.
    grid: int = field(
        default=16,
        metadata=flag("Tokens per side of each view; must equal the sidecar's.", range=integer(1)),
    )
    patch_px: int = field(default=8, metadata=bounded(integer(1)))
    geometry: Geometry = field(
        default=Geometry.stretch,
        metadata=flag("Where the frame sits in the square; must equal the sidecar's."),
    )
    vision: VisionTrunk = field(
        default=VisionTrunk.patch,
        metadata=flag(
            "The lean policy's vision trunk: a learned patch embedding, ResNet-18 (weights from "
            "--config's vision_weights) or ImageNet-pretrained EfficientNet-Lite0 (weights from its "
            "installed package)."
        ),
    )
    vision_weights: str | None = None
    language: LanguageEncoder = field(
        default=LanguageEncoder.learned,
        metadata=flag("A word vocabulary of the dataset's tasks or frozen all-MiniLM-L6-v2."),
    )
    vocab: list[str] = field(default_factory=list)
    max_words: int = field(default=24, metadata=bounded(integer(1)))
    # Fusion transformer over [language tokens; state token; visual tokens of all views].
    dim: int = field(default=128, metadata=bounded(integer(1)))
    depth: int = field(default=4, metadata=bounded(integer(1)))
    heads: int = field(default=4, metadata=bounded(integer(1)))
    # At most 64: a wider hidden layer is no setting anyone means (1e300 is a size torch cannot allocate).
    mlp_ratio: float = field(default=4.0, metadata=bounded(Range(0, above=True, high=64, up_to=True)))
    dropout: float = field(default=0.0, metadata=bounded(Range(0, high=1)))
    # Spatial attention S_i used by the action pathway and regularised toward gaze ("mean" is the paper's
    # all-layer variant).
    attention_layers: AttentionLayers = field(
        default=AttentionLayers.last,
        metadata=flag("S from the final layer's keys or averaged over layers."),
    )
    # "self" is the paper's form: its real queries and keys, no readout; vision reaches the head only
    # through the fused state and language tokens.
    attention: AttentionForm = field(
        default=AttentionForm.readout,
        metadata=flag(
            "S is a language-query readout the head reads views through (readout), or the final "
            "block's own attention rows from the language tokens to each view (self)."
        ),
    )
    # Action chunk of `chunk` steps; `n_action_steps` of them are executed before the next inference.
    chunk: int = field(default=8, metadata=bounded(integer(1)))
    n_action_steps: int = field(default=4, metadata=bounded(integer(1)))
    action_head: ActionHead = field(
        default=ActionHead.l1, metadata=flag("L1 regression or flow matching of the chunk.")
    )
    flow_steps: int = field(default=10, metadata=bounded(integer(1)))  # Euler steps of the flow head

    @property
    def image_size(self) -> int:
        return self.grid * self.patch_px

    @property
    def tokens_per_view(self) -> int:
        return self.grid * self.grid

    def __post_init__(self) -> None:
        settings_cli.choose_all(self, ConfigError, "policy.")  # JSON gives strings

    @property
    def attention_layer(self) -> GazeLayer:
        """The lerobot backbone's attention S: `gaze_layer`, or the backbone's default."""
        return self.gaze_layer or BACKBONES[choose(Backbone, self.backbone, "policy.backbone")].gaze_layer

    def check(self) -> None:
        settings_cli.check(self, ConfigError, "policy.")  # choices too: a field set after construction
        if self.dim % self.heads:
            raise ConfigError(f"policy.dim={self.dim} must be divisible by policy.heads={self.heads}")
        if not 1 <= self.n_action_steps <= self.chunk:
            raise ConfigError(f"policy.n_action_steps must be in 1..chunk ({self.chunk})")
        if self.vision_weights is not None and not Path(self.vision_weights).is_file():
            raise ConfigError(
                f"policy.vision_weights (config field) {self.vision_weights}: no such file (a ResNet-18 "
                "state dict for vision=resnet18)"
            )

    # --- JSON (RUN_DIR/config.json's "policy", a checkpoint's policy.json) -----------------------------

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "policy") -> PolicyConfig:
        return _build(cls, d, where)


class GazeKind(StrEnum):
    """What `--gaze` (config.json's "gaze") names."""

    none = "none"  # no gaze: the baseline, lambda forced to 0
    uniform = "uniform"  # G = uniform over the tokens that see the frame
    sidecar = "sidecar"  # a gaze-prep sidecar directory: any other value is its path


@dataclass(frozen=True)
class GazeSpec:
    """`--gaze` parsed once: none, uniform or a sidecar's path. It is saved as the string it was given
    (`str(spec)`: "none", "uniform" or the path), so config.json files written before it still load."""

    kind: GazeKind
    path: Path | None = None  # the sidecar's, for GazeKind.sidecar only

    @classmethod
    def parse(cls, value: GazeSpec | str | Path) -> GazeSpec:
        if isinstance(value, GazeSpec):
            return value
        if not isinstance(value, str | Path):
            raise ConfigError(f"gaze {value!r}: expected none, uniform or a sidecar directory")
        text = str(value)
        if text in (GazeKind.none, GazeKind.uniform):
            return cls(GazeKind(text))
        return cls.sidecar(text)

    @classmethod
    def sidecar(cls, path: str | Path) -> GazeSpec:
        """A sidecar path, even one named "none" (`gaze-train overlap --gaze DIR` takes only paths)."""
        return cls(GazeKind.sidecar, Path(path))

    @property
    def is_none(self) -> bool:
        return self.kind is GazeKind.none

    @property
    def is_uniform(self) -> bool:
        return self.kind is GazeKind.uniform

    @property
    def sidecar_path(self) -> Path | None:
        return self.path if self.kind is GazeKind.sidecar else None

    @property
    def name(self) -> str:
        """The sidecar directory's name, or the kind (a run directory's default name ends with it)."""
        return self.path.name if self.path is not None else self.kind.value

    def absolute(self) -> GazeSpec:
        return GazeSpec.sidecar(self.path.absolute()) if self.path is not None else self

    def same_as(self, other: GazeSpec) -> bool:
        """Names the same gaze: the same kind and, for sidecars, one directory."""
        if self.path is None or other.path is None:
            return self.kind is other.kind
        return self.path.resolve() == other.path.resolve()

    def __str__(self) -> str:
        return str(self.path) if self.path is not None else self.kind.value


NO_GAZE = GazeSpec(GazeKind.none)


@dataclass
class FitConfig:
    """One training run of `gaze-train fit`."""

    dataset: str = ""
    # Dataset feature -> the name gaze-train reads it by (lerobot's --rename_map), for datasets whose
    # state and action are not called "observation.state" and "action", e.g. {"state": "observation.state"}.
    rename_map: dict[str, str] = field(default_factory=dict)
    # None, uniform or a gaze-prep sidecar (GazeSpec; JSON: "none", "uniform" or the sidecar's path).
    # With a sidecar and lambda 0 the KL and overlap are still logged.
    gaze: GazeSpec = NO_GAZE
    # The sidecar's identity (GazeSidecar.identity: a digest of its arrays' checksums), recorded when the run
    # starts; resume, overlap and export refuse a sidecar whose gaze is not this one. "" without a sidecar.
    gaze_identity: str = ""
    # JSON key "lambda"
    lambda_: float = field(
        default=GAZE_DEFAULT.weight,
        metadata=flag("Weight of mean_views KL(G || S).", "--lambda", range=WEIGHT_RANGE),
    )
    lambda_warmup: int = field(default=0, metadata=flag("Steps of linear lambda warm-up.", range=integer(0)))
    # "each": mean_h KL(G || S_h), so each head that reads a view is pulled toward gaze.
    kl_heads: KLHeads = field(
        default=KLHeads.mean, metadata=flag("KL on the head-mean attention or on every head.")
    )
    foveate: bool = field(
        default=False,
        metadata=flag(
            "Blur the periphery around the gaze peak instead of the KL (lambda 0); views with flat "
            "gaze stay sharp.",
            off="--no-foveate",
        ),
    )
    # The radius of the sharp region, as a fraction of the image side (at most 10: beyond 1 the whole
    # frame is already sharp, and a huge one overflows the blur's mask).
    foveate_sigma: float = field(default=0.25, metadata=bounded(Range(0, above=True, high=10, up_to=True)))
    steps: int = field(default=2000, metadata=flag("Total optimiser steps.", range=integer(1)))
    batch_size: int = field(default=32, metadata=flag("Batch size per process.", range=integer(1)))
    # At most 1: AdamW's steps are about lr in size, so a larger peak only diverges (and from about 1e37
    # the optimiser's step no longer fits a float32 and torch raises in optimizer.step).
    lr: float = field(
        default=3e-4,
        metadata=flag("Peak AdamW learning rate.", range=Range(0, above=True, high=1, up_to=True)),
    )
    weight_decay: float = field(default=1e-4, metadata=bounded(Range(0)))
    # Linear LR warm-up, at most a tenth of schedule_steps (trainer.lr_factor).
    warmup_steps: int = field(default=100, metadata=bounded(integer(0)))
    lr_floor: float = field(
        default=0.1,
        metadata=flag(
            "The cosine decay's final LR as a fraction of the peak (0: to zero).",
            range=Range(0, high=1, up_to=True),
        ),
    )
    ema_decay: float = field(
        default=0.0,
        metadata=flag(
            "Checkpoints hold an exponential moving average of the weights with this decay per step "
            "(0: the last weights; 0.999 spans about 1000 steps).",
            range=Range(0, high=1),
        ),
    )
    # The forked design: start from another run's weights (its last checkpoint, or a checkpoint directory),
    # so that the arms of a comparison share one warm-up and stay coupled (the paper fine-tunes a trained
    # policy too). The source's policy must have this run's architecture.
    init_from: str = field(
        default="",
        metadata=flag(
            "Start from the weights of this run (its last checkpoint) or checkpoint directory.",
            path=True,
            show_default=False,
        ),
    )
    # Length of the cosine LR decay; 0 = `steps`, fixed when the run starts. A resumed run with a larger
    # --steps keeps it, so the extension trains at the decay's final LR and the schedule of the steps
    # already taken never changes (gaze_train/resume.py).
    schedule_steps: int = field(default=0, metadata=bounded(integer(0)))
    grad_clip: float = field(default=1.0, metadata=bounded(Range(0)))  # 0 = no clipping
    seed: int = field(
        default=0,
        metadata=flag("Seed of the weights and the batch order.", range=integer(0, SEED_LIMIT)),
    )
    # 0 reads in the training process
    num_workers: int = field(
        default=0,
        metadata=flag("DataLoader worker processes, spawned.", "--workers", range=integer(0)),
    )
    # Held-out episodes; -1 = about 10 % (at least 1 when there are 2+).
    val_episodes: int = field(default=-1, metadata=bounded(integer(-1)))
    # The held-out split has its own seed, so that training seeds and arms train on the same episodes
    # (data.split_episodes; before, the split followed --seed, and such runs keep their saved lists).
    split_seed: int = field(
        default=0,
        metadata=flag(
            "Seed of the task-stratified held-out split, the same for every --seed.",
            range=integer(0, SEED_LIMIT),
        ),
    )
    train_episodes_list: list[int] = field(default_factory=list)  # resolved at start
    val_episodes_list: list[int] = field(default_factory=list)
    # The k of the logged top-k attention-gaze overlap.
    overlap_k: int = field(default=GAZE_DEFAULT.overlap_k, metadata=bounded(OVERLAP_K_RANGE))
    log_every: int = field(default=10, metadata=bounded(integer(1)))
    eval_every: int = field(default=200, metadata=bounded(integer(1)))
    eval_batches: int = field(default=4, metadata=bounded(integer(1)))
    save_every: int = field(default=500, metadata=bounded(integer(1)))
    keep_checkpoints: int = field(default=2, metadata=bounded(integer(0)))  # 0 = keep every checkpoint
    video_backend: str = "pyav"
    cache_frames: bool = field(
        default=False,
        metadata=flag("Decode every frame once into RAM (small datasets, CPU).", off="--no-cache-frames"),
    )
    mixed_precision: MixedPrecision = field(
        default=MixedPrecision.auto,
        metadata=flag("auto: bf16 on CUDA, fp32 on CPU; bf16 also runs on CPU."),
    )
    wandb: bool = field(default=False, metadata=flag("Also log to Weights & Biases.", off="--no-wandb"))
    output: str = field(
        default="",
        metadata=flag("Run directory (default: runs/DATASET-GAZE).", path=True, show_default=False),
    )
    policy: PolicyConfig = field(default_factory=PolicyConfig)

    def __post_init__(self) -> None:
        settings_cli.choose_all(self, ConfigError)
        self.gaze = GazeSpec.parse(self.gaze)  # JSON gives a string

    @property
    def uses_sidecar(self) -> bool:
        return self.gaze.sidecar_path is not None

    @property
    def gaze_settings(self) -> GazeSettings:
        """The gaze term's settings in the vocabulary the loss code reads (shared with the plugin)."""
        return GazeSettings(
            weight=self.lambda_,
            per_head=self.kl_heads is KLHeads.each,
            layer=self.policy.attention_layer,
            overlap_k=self.overlap_k,
        )

    @property
    def kl_weight_active(self) -> bool:
        return not self.gaze.is_none and not self.foveate and self.lambda_ > 0

    def lambda_at(self, step: int) -> float:
        if not self.kl_weight_active:
            return 0.0
        if self.lambda_warmup <= 0:
            return self.lambda_
        return self.lambda_ * min(1.0, (step + 1) / self.lambda_warmup)

    def check(self) -> None:
        self.gaze = GazeSpec.parse(self.gaze)  # a field set after construction
        settings_cli.check(self, ConfigError)  # choices too
        check_rename_map(self.rename_map)
        for name in ("train_episodes_list", "val_episodes_list"):
            value = getattr(self, name)
            if not isinstance(value, list) or not all(_is_int(e) and e >= 0 for e in value):
                raise ConfigError(
                    f"{name} (config field) {_short_repr(value)}: must be a list of episode indices"
                )
        if self.foveate and self.gaze.is_none:
            raise ConfigError("--foveate needs gaze to foveate around: pass --gaze SIDECAR")
        if self.foveate and self.gaze.is_uniform:
            raise ConfigError(
                "--foveate with uniform gaze: a flat map has no peak to keep sharp; pass --gaze SIDECAR"
            )
        self.policy.check()

    # --- JSON -----------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["policy"] = self.policy.to_dict()
        d["gaze"] = str(self.gaze)  # the string --gaze takes (asdict would nest the GazeSpec)
        d["lambda"] = d.pop("lambda_")
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "config") -> FitConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"{where}: expected a JSON object of fields, got {type(d).__name__}")
        d = dict(d)
        if "lambda" in d:
            d["lambda_"] = d.pop("lambda")
        policy = PolicyConfig.from_dict(d.pop("policy", {}), f"{where}: policy")
        cfg = _build(cls, d, where)
        cfg.policy = policy
        return cfg

    def save(self, path: Path) -> None:
        write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: Path) -> FitConfig:
        return cls.from_dict(read_json_file(path, "config file"), str(path))


def read_json_file(path: str | Path, what: str) -> Any:
    """A JSON file's value, or one line saying why not: missing, a directory, a link loop or another OS
    error, not UTF-8, not JSON, or a number of more digits than Python reads."""
    try:
        text = Path(path).read_bytes().decode("utf-8")
        return json.loads(text)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}")
    except IsADirectoryError:
        raise ConfigError(f"{path}: a directory, not a {what} (a JSON file)")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({exc.strerror or exc})")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a {what}: byte {exc.start} is not UTF-8 text")
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: invalid JSON ({exc})")
    except ValueError as exc:  # an integer of more digits than int() reads (4300)
        raise ConfigError(f"{path}: invalid JSON ({exc})")
    except RecursionError:
        raise ConfigError(f"{path}: invalid JSON (nested too deeply)")


# The features gaze-train reads state and action by; `--rename-map` maps a dataset's own names to them.
STATE_KEY, ACTION_KEY = "observation.state", "action"


def check_rename_map(rename_map: object) -> None:
    """`--rename-map`: dataset feature -> "observation.state" or "action", each target at most once."""
    example = '\'{"state": "observation.state", "actions": "action"}\''
    if not isinstance(rename_map, dict) or not all(
        isinstance(k, str) and isinstance(v, str) for k, v in rename_map.items()
    ):
        raise ConfigError(
            f"--rename-map {json.dumps(rename_map, default=str)}: expected a JSON object of dataset feature -> "
            f"{STATE_KEY} or {ACTION_KEY}, e.g. {example}"
        )
    for key, target in rename_map.items():
        if target not in (STATE_KEY, ACTION_KEY):
            raise ConfigError(
                f"--rename-map: {key!r} -> {target!r}: only {STATE_KEY} and {ACTION_KEY} can be renamed "
                f"(cameras keep the dataset's keys), e.g. {example}"
            )
    targets = list(rename_map.values())
    twice = sorted({t for t in targets if targets.count(t) > 1})
    if twice:
        raise ConfigError(f"--rename-map: two dataset features renamed to {twice[0]}; name one")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _short_repr(value: object) -> str:
    text = json.dumps(value, default=str)
    return text if len(text) <= 40 else text[:37] + "..."


def _build[T: DataclassInstance](kind: type[T], values: dict[str, Any], where: str) -> T:
    if not isinstance(values, dict):
        raise ConfigError(f"{where}: expected a JSON object of fields, got {type(values).__name__}")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}")
    return kind(**values)
