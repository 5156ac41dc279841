"""Top-k attention-gaze overlap of a trained policy on a dataset's episodes (paper, Appendix C.1)."""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gaze_common.io import write_text_atomic
from gaze_common.output import output_errors
from gaze_common.sidecar import GazeSidecar
from gaze_train.checkpoint import load_policy, resolve_checkpoint, run_config_of
from gaze_train.config import FitConfig, GazeSpec
from gaze_train.data import ItemSpec, TrainSet, read_dataset
from gaze_train.errors import ConfigError, RunError
from gaze_train.kl import head_mean, topk_overlap


@dataclass
class OverlapResult:
    cameras: list[str]
    k: int
    episodes: list[int]
    items: TrainSet  # the measured frames, for figures
    indices: np.ndarray  # [n] global frame indices
    overlap: np.ndarray  # [n, V], NaN where the gaze is not valid
    attention: np.ndarray  # [n, V, P*P]
    gaze: np.ndarray  # [n, V, P*P]

    @property
    def mean(self) -> float:
        return float(np.nanmean(self.overlap)) if np.isfinite(self.overlap).any() else float("nan")

    def per_camera(self) -> dict[str, tuple[float, float]]:
        """camera -> (mean, standard deviation) over frames with valid gaze."""
        return {
            c: (float(np.nanmean(o)), float(np.nanstd(o)))
            for c, o in zip(self.cameras, self.overlap.T, strict=True)
        }


@dataclass(frozen=True)
class CameraOverlap:
    mean: float
    std: float  # over the frames with valid gaze


@dataclass(frozen=True)
class IndependentOverlap:
    sidecar: str  # as given to --independent
    mean: float


@dataclass(frozen=True)
class OverlapSummary:
    """What `gaze-train overlap` saves in a run directory (`gaze-train report` reads it): the fields in
    this order are RUN_DIR/overlap-SIDECAR-kK.json's keys."""

    run: str
    k: int
    episodes: str  # as given to --episodes
    frames: int
    mean: float
    chance: float  # what a uniform (or gaze-blind random) attention scores: k / tokens per view
    cameras: dict[str, CameraOverlap]
    gaze: str  # the sidecar measured against, absolute
    independent: dict[str, IndependentOverlap]  # sidecar name -> its overlap

    @classmethod
    def of(
        cls,
        result: OverlapResult,
        run: Path,
        episodes: str,
        gaze: Path,
        independent: dict[Path, OverlapResult] | None = None,
    ) -> OverlapSummary:
        return cls(
            run=str(run),
            k=result.k,
            episodes=episodes,
            frames=int(len(result.indices)),
            mean=result.mean,
            chance=result.k / result.attention.shape[-1],
            cameras={c: CameraOverlap(m, s) for c, (m, s) in result.per_camera().items()},
            gaze=str(gaze.absolute()),
            independent={
                path.name: IndependentOverlap(str(path), other.mean)
                for path, other in (independent or {}).items()
            },
        )

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def write(self, run: Path) -> Path:
        """RUN_DIR/overlap-SIDECAR-kK.json, atomically; the one place it is written."""
        path = run / overlap_file(self.k, Path(self.gaze))
        with output_errors(run, ConfigError, "rerun"):
            write_text_atomic(path, json.dumps(self.to_json(), indent=2) + "\n")
        return path


def overlap_file(k: int, gaze: Path) -> str:
    """RUN_DIR's summary of `gaze-train overlap`, named after the sidecar measured (and k), so that
    measuring against another sidecar adds a file instead of replacing the last one."""
    label = re.sub(r"[^A-Za-z0-9_.-]+", "-", Path(gaze).name).strip("-") or "sidecar"
    return f"overlap-{label}-k{k}.json"


class RunSplit(StrEnum):
    """The named choices of `--episodes` (the other is comma-separated indices)."""

    all = "all"
    train = "train"  # the run's training episodes
    val = "val"  # the run's held-out episodes


def _config_path(run: Path) -> Path:
    return run / "config.json" if (run / "config.json").is_file() else run.parent.parent / "config.json"


def select_episodes(
    which: str, all_episodes: list[int], cfg: FitConfig | None, dataset: Path | None = None
) -> list[int]:
    split = RunSplit(which) if which in RunSplit else None  # else indices
    if split is RunSplit.all:
        return all_episodes
    if split is not None:
        if cfg is None:
            raise ConfigError(f"--episodes {which} needs a run directory (a bare checkpoint has no split)")
        if dataset is not None and not same_dataset(Path(dataset), Path(cfg.dataset)):
            raise ConfigError(
                f"--episodes {which} is the run's split of {cfg.dataset}, not of {dataset}; "
                "on another dataset pass --episodes all or episode indices"
            )
        chosen = cfg.val_episodes_list if split is RunSplit.val else cfg.train_episodes_list
        if not chosen:
            raise ConfigError("the run holds out no episodes; use --episodes train or all")
        return chosen
    try:
        return [int(e) for e in which.split(",")]
    except ValueError:
        raise ConfigError(f"--episodes {which!r}: expected val, train, all or comma-separated indices")


def check_overlap_paths(run: Path, gaze: Path, figures: Path | None, independent: list[Path]) -> None:
    """Refuse, before anything is measured, a file for --figures and an --independent sidecar that is
    --gaze itself or the one the run trained on (its overlap says nothing independent)."""
    if figures is not None and figures.exists() and not figures.is_dir():
        raise ConfigError(f"--figures {figures}: is a file; pass a folder for the figures")
    try:
        run_cfg = run_config_of(Path(run))
    except (RunError, ConfigError):  # an unreadable run config: measure_overlap refuses it in its words
        run_cfg = None
    for other in independent:
        spec = GazeSpec.sidecar(other)
        which = (
            "--gaze"
            if spec.same_as(GazeSpec.sidecar(gaze))
            else "the sidecar the run trained on"
            if run_cfg is not None and run_cfg.uses_sidecar and spec.same_as(run_cfg.gaze)
            else None
        )
        if which is not None:
            raise ConfigError(f"--independent {other}: is {which}; pass a sidecar the run never saw")


def same_dataset(a: Path, b: Path) -> bool:
    """The same dataset: one directory, or a copy of it (the run's dataset still there, same layout)."""
    if a.resolve() == b.resolve():
        return True
    if not (b / "meta" / "info.json").is_file():
        return False
    from gaze_common.lerobot_io import LeRobotReader

    return LeRobotReader.open(a).fingerprint()["digest"] == LeRobotReader.open(b).fingerprint()["digest"]


@torch.no_grad()
def measure_overlap(
    run: Path,
    dataset: Path,
    gaze: Path,
    k: int = 10,
    episodes: str = "val",
    batch_size: int = 32,
    device: str = "cpu",
) -> OverlapResult:
    if batch_size < 1:
        raise ConfigError(f"--batch-size {batch_size}: must be at least 1")
    policy = load_policy(resolve_checkpoint(run), device)
    cfg = policy.cfg
    if not 1 <= k <= cfg.tokens_per_view:
        raise ConfigError(f"--k {k}: must be in 1..{cfg.tokens_per_view} (the policy's tokens per view)")
    run_cfg = run_config_of(Path(run))
    rename_map = run_cfg.rename_map if run_cfg is not None else {}  # the names the run trained with
    try:
        info = read_dataset(dataset, rename_map)
    except ConfigError as exc:
        if run_cfg is None or "--rename-map" not in str(exc):
            raise
        # fit's remedy (--rename-map) is no flag here: the run's own names decide what it reads
        renamed = f" with --rename-map '{json.dumps(rename_map)}'" if rename_map else ""
        raise ConfigError(
            f"{dataset}: has no state and action features under the names run {run} reads (it trained on "
            f"{run_cfg.dataset}{renamed}); measure on that dataset or one with its features"
        ) from None
    chosen = select_episodes(episodes, info.episodes, run_cfg, Path(dataset))
    frames = [info.reader.episode(e) for e in chosen]
    # The one sidecar contract (fit's and the plugin's): with no valid frame among those measured every
    # overlap would be NaN, "nan +- nan" instead of saying why.
    sidecar = GazeSidecar(gaze)
    ranges = [(ep.from_index, ep.to_index) for ep in frames]
    sidecar.check_fits(info.reader, cfg.cameras, cfg.grid, cfg.geometry, ranges, policy=cfg.backbone)
    # Checksums verified; the run's own sidecar (its path) must still hold the gaze the run trained on.
    recorded = ""
    if run_cfg is not None and run_cfg.uses_sidecar and GazeSpec.sidecar(gaze).same_as(run_cfg.gaze):
        recorded = run_cfg.gaze_identity
    sidecar.check_identity(recorded, _config_path(Path(run)))
    spec = ItemSpec.of(cfg, dataset, chosen, GazeSpec.sidecar(gaze), keys=info.keys)
    items = TrainSet(spec, info.reader)
    out: dict[str, list[np.ndarray]] = {"index": [], "overlap": [], "attention": [], "gaze": []}
    for start in range(0, len(items), batch_size):
        batch = torch.utils.data.default_collate(
            [items[i] for i in range(start, min(start + batch_size, len(items)))]
        )
        _, attn = policy.encode(batch["images"].to(device), batch["state"].to(device), batch["task"])
        attn = head_mean(attn).float().cpu()
        o = topk_overlap(attn, batch["gaze"], k).numpy()
        o[~batch["gaze_valid"].numpy()] = np.nan
        out["index"].append(batch["index"].numpy())
        out["overlap"].append(o)
        out["attention"].append(attn.numpy())
        out["gaze"].append(batch["gaze"].numpy())
    return OverlapResult(
        list(cfg.cameras),
        k,
        chosen,
        items,
        *(np.concatenate(out[key]) for key in ("index", "overlap", "attention", "gaze")),
    )
