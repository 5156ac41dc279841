"""The settings of an annotation job, typed, with the plain JSON form that carries them to workers, and
how `gaze-prep annotate` runs it; each field declares its flag (`gaze_common.settings_cli`)."""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from gaze_common import settings_cli
from gaze_common.backbones import TOKEN_LAYOUTS, Backbone
from gaze_common.cli import key_values
from gaze_common.episodes import episodes_field
from gaze_common.patches import Coverage, Geometry
from gaze_common.settings_cli import Range, flag, integer
from gaze_prep.aggregate import WindowWeights
from gaze_prep.errors import GazePrepError, SourceConfigError
from gaze_prep.executors import ExecutorKind
from gaze_prep.sources import SourceName

MAX_HEATMAP_SIZE = 1024  # float16 [frames, cameras, S, S]: 2 MB per frame and camera at this size


class GLCPrecision(StrEnum):
    """`annotate --source glc --precision`: the network's arithmetic (sources/glc/precision.py)."""

    auto = "auto"  # bf16 on CUDA, fp32 on the CPU (whose bf16 is emulated: slower, see the README)
    fp32 = "fp32"
    bf16 = "bf16"  # autocast; the GPU setting
    int8 = "int8"  # dynamic quantisation of the linear layers; CPU only


class GLCBatchShape(StrEnum):
    """`annotate --source glc -o batch_shape`: how a CPU batch runs (sources/glc/batch_shape.py)."""

    auto = "auto"  # timed on the job's first batches (and now and then after), the faster kept
    micro = "micro"  # micro-batches of GLC.cpu_micro_batch clips (one)
    whole = "whole"  # the batch in one pass


@dataclass
class AnnotateSettings:
    """Everything that decides what an annotation job computes; each field with its `gaze-prep annotate`
    flag (`gaze_common.settings_cli`), whose help says what it does.

    Args:
        source_options: the source's Config fields as strings (`--option key=value` and the shortcuts
            of `SourceFlags`).
        cameras: in sidecar order.
        episodes: a selection like "0:10", "3", "1,4,7" or "0:10,20:30".
    """

    dataset: Path = field(
        metadata=flag("LeRobot v3.0 dataset directory (holds meta/info.json).", argument=True)
    )
    source: SourceName = field(
        default=SourceName.saliency,
        metadata=flag("Gaze source (docs/guide.md's Gaze sources section explains each)."),
    )
    source_options: dict[str, str] = field(default_factory=dict)
    output: Path | None = field(
        default=None, metadata=flag("Sidecar directory (default: DATASET/gaze/NAME).")
    )
    name: str | None = field(
        default=None, metadata=flag("Sidecar name under DATASET/gaze/ (default: the source).")
    )
    grid: int = field(
        default=16,
        metadata=flag("P: the policy sees P x P tokens per camera.", "--patch-grid", range=integer(1)),
    )
    window: int = field(
        default=2,
        metadata=flag(
            "T: aggregate heatmaps over T frames on each side (0 = off).",
            range=integer(0, note="0 = no temporal window"),
        ),
    )
    weights: WindowWeights = field(
        default=WindowWeights.gaussian,
        metadata=flag("Window weights (causal = past frames only)."),
    )
    sigma: float = field(
        default=1.0,
        metadata=flag("Sigma of the gaussian window, in frames.", range=Range(0, above=True, note="frames")),
    )
    geometry: Geometry = field(
        default=Geometry.stretch,
        metadata=flag(
            "How frames map onto the policy's square input: resized, letterboxed, or padded right/bottom."
        ),
    )
    coverage: Coverage = field(
        default=Coverage.exact,
        metadata=flag("exact: every pixel counts; floor: the paper's Algorithm 1 (drops edge pixels)."),
    )
    cameras: list[str] | None = field(
        default=None, metadata=flag("Comma-separated camera keys (default: all).", comma=True)
    )
    episodes: str | None = episodes_field()
    heatmap_size: int = field(
        default=0,
        metadata=flag(
            "Also store aggregated heatmaps at SxS (0 = no).",
            range=integer(0, MAX_HEATMAP_SIZE, up_to=True, note="0 = not stored"),
        ),
    )
    skip_errors: bool = field(default=False, metadata=flag("Record failing episodes and annotate the rest."))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: paths and choices as strings (the `settings` of `.work/job.json`)."""
        return {k: (str(v) if isinstance(v, Path | StrEnum) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AnnotateSettings:
        """The inverse of `to_dict`: strings become paths and choices again."""
        settings = cls(
            **{
                **data,
                "dataset": Path(data["dataset"]),
                "output": Path(data["output"]) if data.get("output") is not None else None,
            }
        )
        settings_cli.choose_all(settings, GazePrepError)
        return settings


@dataclass
class SourceFlags:
    """`gaze-prep annotate`'s options that go into `AnnotateSettings.source_options`."""

    fixations: Path | None = field(
        default=None, metadata=flag("Fixation table for --source fixations (CSV/Parquet).")
    )
    checkpoint: Path | None = field(
        default=None,
        metadata=flag("GLC weights for --source glc (.pyth / .pt / .safetensors)."),
    )
    device: str | None = field(default=None, metadata=flag("Device for --source glc: cpu, cuda, cuda:1 ..."))
    precision: GLCPrecision | None = field(
        default=None,
        metadata=flag(
            "Arithmetic for --source glc: auto (default: bf16 on CUDA, fp32 on the CPU), fp32, bf16 "
            "(autocast) or int8 (CPU: dynamically quantised linear layers). bf16 and int8 change the maps "
            "slightly; see docs/guide.md."
        ),
    )
    option: list[str] | None = field(
        default=None,
        metadata=flag("Source option KEY=VALUE (repeatable), e.g. -o sigma=0.2 for center.", short="-o"),
    )

    def source_options(self, source: SourceName) -> dict[str, str]:
        """`--option KEY=VALUE`s with the shortcuts added."""
        options = key_values(self.option, "--option")
        # each shortcut belongs to one source: given with another, it is refused under its own name
        shortcuts = {
            "fixations": (SourceName.fixations, "file", self.fixations),
            "checkpoint": (SourceName.glc, "checkpoint", self.checkpoint),
            "device": (SourceName.glc, "device", self.device),
            "precision": (SourceName.glc, "precision", self.precision),
        }
        for flag_name, (owner, key, value) in shortcuts.items():
            if value is None:
                continue
            shown = value.value if isinstance(value, StrEnum) else value
            if source is not owner:
                raise SourceConfigError(f"--{flag_name} {shown}: applies to --source {owner.value} only")
            options[key] = str(shown)
        return options


@dataclass
class AnnotateRun:
    """How `gaze-prep annotate` runs a job (what it computes is `AnnotateSettings`)."""

    for_policy: Backbone | None = field(
        default=None,
        metadata=flag(
            "Project onto the tokens this policy trains with: its --patch-grid and --geometry "
            "(gaze_common.backbones; lean's grid is a setting, so --patch-grid may change it)."
        ),
    )
    workers: int = field(default=1, metadata=flag("Parallel worker processes.", range=integer(1)))
    executor: ExecutorKind = field(
        default=ExecutorKind.local,
        metadata=flag("datatrove executor: local (process pool), ray (a Ray cluster) or slurm (sbatch)."),
    )
    executor_option: list[str] | None = field(
        default=None,
        metadata=flag(
            "Executor setting KEY=VALUE (repeatable). ray: address (a running cluster; default "
            "$RAY_ADDRESS, else a local instance with --workers CPUs), cpus_per_task, mem_per_cpu_gb. "
            "slurm: partition (required), time, cpus_per_task, mem_per_cpu_gb, qos, venv_path, condaenv, "
            "env_command."
        ),
    )
    overwrite: bool = field(default=False, metadata=flag("Replace an existing sidecar or interrupted job."))
    dry_run: bool = field(default=False, metadata=flag("Check inputs and print the plan; write nothing."))


def for_policy(
    settings: AnnotateSettings, policy: Backbone, grid_given: bool, geometry_given: bool
) -> AnnotateSettings:
    """`settings` on `policy`'s tokens (`gaze_common.backbones.TOKEN_LAYOUTS`): its grid and geometry. A
    lerobot VLA's are fixed by its preprocessing, so a --patch-grid or --geometry given that disagrees is
    refused; the lean VLA's grid is a setting (`gaze-train fit --grid`), so --patch-grid overrides it."""
    layout = TOKEN_LAYOUTS[policy]
    fixed = layout.canvas is not None
    for given, option, value, wanted in (
        (grid_given, "--patch-grid", settings.grid, layout.grid),
        (geometry_given, "--geometry", settings.geometry, layout.geometry),
    ):
        if given and value != wanted and (fixed or option == "--geometry"):
            raise GazePrepError(
                f"{option} {value}: --for-policy {policy} trains on {layout.grid}x{layout.grid} "
                f"{layout.geometry} tokens per camera; leave {option} out"
            )
    grid = settings.grid if grid_given and not fixed else layout.grid
    return dataclasses.replace(settings, grid=grid, geometry=layout.geometry)
