"""`--source glc`: dense GLC gaze over every frame of every camera."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np

from gaze_common.io import sha256_file
from gaze_common.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.errors import SourceConfigError
from gaze_prep.settings import GLCBatchShape, GLCPrecision
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
)

if TYPE_CHECKING:
    from gaze_prep.sources.glc.batch_shape import BatchShapePicker
    from gaze_prep.sources.glc.model import GLC


class GLCSource(GazeSource):
    """GLC predictions on the centre crop GLC sees, placed on the full frame (zero mass outside it)."""

    name = "glc"
    limits = {
        "span": POSITIVE,
        "passes": AT_LEAST_ONE,
        "temperature": POSITIVE,
        "batch_size": AT_LEAST_ONE,
        "episode_batch": AT_LEAST_ONE,
        "threads": NON_NEGATIVE,
    }
    # Settings that change speed, not results: left out of the manifest, so a job may resume elsewhere.
    runtime_options: ClassVar[tuple[str, ...]] = (
        "device",
        "batch_size",
        "compile",
        "episode_batch",
        "threads",
        "batch_shape",
    )

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        checkpoint: GLC weights (official .pyth / .pt, or safetensors from finetune-glc).
        span: seconds one 8-frame clip covers (official: 64 frames at 30 fps).
        passes: tilings averaged per frame (1 = each frame predicted once, the fewest passes).
        temperature: of the per-frame spatial softmax over the logits (GLC: 2).
        precision: auto (bf16 on CUDA, fp32 on the CPU), fp32, bf16 (autocast: the GPU setting) or int8
            (CPU: dynamic quantisation of the linear layers). Changes the maps a little, so the resolved
            one is recorded.
        device: cpu, cuda, cuda:1, ...
        batch_size: clips per forward pass.
        compile: torch.compile the network (compiles once per process).
        episode_batch: episodes whose clips (all cameras) share forward batches.
        threads: torch threads of each worker process (0 = torch's default: one per core).
        batch_shape: how the CPU runs a batch: auto (default: both shapes timed on the job's first
            batches and now and then after, the faster kept; recorded in the manifest's `runtime`),
            micro (micro-batches of one clip) or whole (the batch in one pass). Same maps either way.
        """

        checkpoint: Path | None = None
        span: float = 64 / 30
        passes: int = 1
        temperature: float = 2.0
        precision: str = "auto"
        device: str = "cpu"
        batch_size: int = 4
        compile: bool = False
        episode_batch: int = 4
        threads: int = 0
        batch_shape: str = "auto"

    config: Config

    def __init__(self, config: Config):
        super().__init__(config)
        if config.checkpoint is None:
            raise SourceConfigError("source 'glc' needs weights: --checkpoint PATH (an official GLC .pyth)")
        self.checkpoint: Path = Path(config.checkpoint)
        self.precision = check_precision(config.precision, config.device)
        config.precision = self.precision.value  # the manifest records what ran, never "auto"
        self.batch_shape = check_batch_shape(config.batch_shape)
        self.model: GLC | None = None  # loaded by prepare(), in each worker process
        self.picker: BatchShapePicker | None = None  # runs the model in the chosen batch shape
        self.episodes_per_call = max(1, config.episode_batch)

    def input_digests(self) -> dict[str, str]:
        return {"checkpoint": sha256_file(self.checkpoint)}

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["config"] = {k: v for k, v in d["config"].items() if k not in self.runtime_options}
        return d

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        import torch

        from gaze_common.device import check_device
        from gaze_prep.sources.glc.checkpoint import load_glc
        from gaze_prep.sources.glc.precision import for_precision

        check_device(self.config.device, "glc: device", SourceConfigError)
        if self.config.threads:
            torch.set_num_threads(self.config.threads)
        from gaze_prep.sources.glc.batch_shape import BatchShapePicker

        model = for_precision(load_glc(self.checkpoint, self.config.device), self.precision)
        # torch.compile wraps the module and keeps its interface (stubs type the result as a callable).
        self.model = cast("GLC", torch.compile(model)) if self.config.compile else model
        self.picker = BatchShapePicker(
            model, self.batch_shape, forward=self.model, compiled=self.config.compile
        )

    def runtime_record(self) -> dict[str, Any]:
        return {"batch_shape": self.picker.record()} if self.picker is not None else {}

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        return self.predict_many([(ctx, camera)])[0]

    def predict_many(self, items: list[tuple[EpisodeContext, CameraInfo]]) -> list[CameraGaze]:
        """All cameras of several episodes through one stream of forward batches."""
        from gaze_prep.sources.glc.dense import crop_to_frame, dense_gaze_streams, sample_step

        model, picker = self.model, self.picker
        if model is None or picker is None:
            raise RuntimeError("GLCSource.predict_many before prepare()")  # a bug, not a user error
        cfg = getattr(model, "_orig_mod", model).config
        step = sample_step(items[0][0].reader.fps, self.config.span, cfg.frames)
        streams = [(ctx.frames(camera.key), ctx.episode.length) for ctx, camera in items]
        maps = dense_gaze_streams(
            model,
            streams,
            step,
            self.config.passes,
            self.config.batch_size,
            self.config.temperature,
            precision=self.precision,
            forward=picker,
        )
        out = []
        for (_, camera), m in zip(items, maps, strict=True):
            heat = crop_to_frame(m, (camera.height, camera.width), cfg.size)
            out.append(CameraGaze(heat, np.ones(len(heat), bool)))
        return out


def check_precision(precision: str, device: str) -> GLCPrecision:
    """The precision as a choice, refused in one line where it cannot run."""
    try:
        choice = GLCPrecision(precision)
    except ValueError:
        known = ", ".join(p.value for p in GLCPrecision)
        raise SourceConfigError(f"glc: precision {precision!r} is not one of {known}") from None
    if choice is GLCPrecision.auto:
        return GLCPrecision.bf16 if device.startswith("cuda") else GLCPrecision.fp32
    if choice is GLCPrecision.int8 and not device.startswith("cpu"):
        raise SourceConfigError(
            f"glc: precision int8 runs on the CPU only (torch's dynamic quantisation); on {device!r} "
            "use --precision bf16"
        )
    return choice


def check_batch_shape(value: str) -> GLCBatchShape:
    """The `-o batch_shape` value as a choice, refused in one line otherwise."""
    try:
        return GLCBatchShape(value)
    except ValueError:
        known = ", ".join(s.value for s in GLCBatchShape)
        raise SourceConfigError(f"glc: -o batch_shape={value!r} is not one of {known}") from None
