"""The settings of an annotation job, typed, with the plain JSON form that carries them to workers."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from gaze_common.patches import Coverage, Geometry
from gaze_prep.aggregate import WindowWeights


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
    """Everything that decides what an annotation job computes.

    Args:
        dataset: the LeRobot v3.0 dataset directory.
        source: gaze source name (uniform, center, saliency, fixations, ...).
        source_options: the source's Config fields as strings (`--option key=value`).
        output: sidecar directory; default `<dataset>/gaze/<name>`.
        name: sidecar name under `<dataset>/gaze/`; default the source name.
        grid: P, the policy's token grid is P x P per camera.
        window: T, frames on each side of the temporal window (0 = no aggregation).
        weights: window weights: uniform, gaussian or causal.
        sigma: gaussian window sigma, in frames.
        geometry: where the frame sits in the policy's square input (`patches.Geometry`).
        coverage: exact (every pixel) or floor (the paper's Algorithm 1, edge pixels dropped).
        cameras: camera keys to annotate, in sidecar order; default every camera of the dataset.
        episodes: selection like "0:10", "3", "1,4,7" or "0:10,20:30"; default all.
        heatmap_size: also store aggregated heatmaps at this size (0 = not stored).
        skip_errors: record a failing episode and go on instead of stopping the job.
    """

    dataset: Path
    source: str = "saliency"
    source_options: dict[str, str] = field(default_factory=dict)
    output: Path | None = None
    name: str | None = None
    grid: int = 16
    window: int = 2
    weights: WindowWeights = WindowWeights.gaussian
    sigma: float = 1.0
    geometry: Geometry = Geometry.stretch
    coverage: Coverage = Coverage.exact
    cameras: list[str] | None = None
    episodes: str | None = None
    heatmap_size: int = 0
    skip_errors: bool = False

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: paths and choices as strings (the `settings` of `.work/job.json`)."""
        return {
            k: (str(v) if isinstance(v, Path | WindowWeights | Geometry | Coverage) else v)
            for k, v in asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> AnnotateSettings:
        """The inverse of `to_dict`: strings become paths and choices again."""
        return cls(
            **{
                **data,
                "dataset": Path(data["dataset"]),
                "output": Path(data["output"]) if data.get("output") is not None else None,
                "weights": WindowWeights(data["weights"]),
                "geometry": Geometry(data["geometry"]),
                "coverage": Coverage(data["coverage"]),
            }
        )
