"""`--source glc`: dense GLC gaze over every frame of every camera."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, cast

import numpy as np

from gaze_prep.errors import SourceConfigError
from gaze_prep.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    POSITIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
    sha256_file,
)

if TYPE_CHECKING:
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
    }
    # Settings that change speed, not results: left out of the manifest, so a job may resume elsewhere.
    runtime_options: ClassVar[tuple[str, ...]] = ("device", "batch_size", "compile", "episode_batch")

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        checkpoint: GLC weights (official .pyth / .pt, or safetensors from finetune-glc).
        span: seconds one 8-frame clip covers (official: 64 frames at 30 fps).
        passes: tilings averaged per frame (1 = each frame predicted once, the fewest passes).
        temperature: of the per-frame spatial softmax over the logits (GLC: 2).
        bf16: autocast to bfloat16 on CUDA (ignored on CPU).
        device: cpu, cuda, cuda:1, ...
        batch_size: clips per forward pass.
        compile: torch.compile the network (CUDA; compiles once per process).
        episode_batch: episodes whose clips (all cameras) share forward batches.
        """

        checkpoint: Path | None = None
        span: float = 64 / 30
        passes: int = 1
        temperature: float = 2.0
        bf16: bool = True
        device: str = "cpu"
        batch_size: int = 4
        compile: bool = False
        episode_batch: int = 4

    config: Config

    def __init__(self, config: Config):
        super().__init__(config)
        if config.checkpoint is None:
            raise SourceConfigError("source 'glc' needs weights: --checkpoint PATH (an official GLC .pyth)")
        self.checkpoint: Path = Path(config.checkpoint)
        self.model: GLC | None = None  # loaded by prepare(), in each worker process
        self.episodes_per_call = max(1, config.episode_batch)

    def input_digests(self) -> dict[str, str]:
        return {"checkpoint": sha256_file(self.checkpoint)}

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["config"] = {k: v for k, v in d["config"].items() if k not in self.runtime_options}
        return d

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        import torch

        from gaze_prep.sources.glc.checkpoint import load_glc

        if self.config.device.startswith("cuda") and not torch.cuda.is_available():
            raise SourceConfigError(
                f"glc: device {self.config.device!r} asked for, but torch sees no CUDA GPU"
            )
        model = load_glc(self.checkpoint, self.config.device)
        # torch.compile wraps the module and keeps its interface (stubs type the result as a callable).
        self.model = cast("GLC", torch.compile(model)) if self.config.compile else model

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        return self.predict_many([(ctx, camera)])[0]

    def predict_many(self, items: list[tuple[EpisodeContext, CameraInfo]]) -> list[CameraGaze]:
        """All cameras of several episodes through one stream of forward batches."""
        from gaze_prep.sources.glc.dense import crop_to_frame, dense_gaze_streams, sample_step

        model = self.model
        if model is None:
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
            autocast_bf16=self.config.bf16 and self.config.device.startswith("cuda"),
        )
        out = []
        for (_, camera), m in zip(items, maps, strict=True):
            heat = crop_to_frame(m, (camera.height, camera.width), cfg.size)
            out.append(CameraGaze(heat, np.ones(len(heat), bool)))
        return out
