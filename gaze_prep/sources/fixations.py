"""Imported human eye-tracking: fixation points -> per-frame Gaussian heatmaps.

The table (CSV or Parquet) has one row per fixation sample with the columns
`episode_index, frame_index | timestamp, camera, x, y`. `timestamp` is seconds from the episode's start
and is rounded to the nearest frame; `x, y` are pixels of that camera's frame (origin top-left) or
normalised to [0, 1]. Heatmaps follow GLC's labels (`gaze_prep.sources.labels`): a Gaussian of kernel 19
(sigma from OpenCV's rule, 3.2) at GLC's label scale, 64 pixels on the frame's shorter side, the pixel of
GLC's 64 x 64 map of its centre crop. Several samples in one frame add up.
Frames with no sample get a uniform map and `valid = False`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from gaze_common.io import sha256_file
from gaze_common.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.errors import SourceConfigError
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
)
from gaze_prep.sources.fixation_table import group_samples, load_fixations
from gaze_prep.sources.labels import gaussian_label, label_shape


class FixationsSource(GazeSource):
    """Gaussian heatmaps around recorded fixations."""

    name = "fixations"
    limits = {"resolution": AT_LEAST_ONE, "kernel": AT_LEAST_ONE, "sigma": NON_NEGATIVE}

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        file: the fixation table (.csv or .parquet).
        units: `pixels`, `normalized`, or `auto` (normalised unless more rows lie beyond 2, as
            pixels do, than inside [0, 1]; off-frame rows count for neither).
        resolution: heatmap size on the frame's shorter side (GLC's label map of its crop: 64).
        kernel: Gaussian kernel size in heatmap pixels (GLC: 19); the Gaussian is cut off outside it.
        sigma: Gaussian sigma in heatmap pixels; 0 derives it from the kernel as OpenCV does.
        """

        file: Path | None = None
        units: str = "auto"
        resolution: int = 64
        kernel: int = 19
        sigma: float = 0.0

    config: Config

    def __init__(self, config: Config):
        super().__init__(config)
        if config.file is None:
            raise SourceConfigError("source 'fixations' needs the fixation table: --fixations FILE")
        self.file: Path = Path(config.file)
        if config.units not in ("auto", "pixels", "normalized"):
            raise SourceConfigError(f"--option units={config.units}: use pixels, normalized or auto")
        self._by_episode: dict[tuple[int, str], pa.Table] = {}

    def input_digests(self) -> dict[str, str]:
        return {"file": sha256_file(self.file)}

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        fixations = load_fixations(self.file, reader, self.config.units)
        self.normalized_input = fixations.normalized_input
        self._notes = fixations.notes()
        for (ep, cam), group in group_samples(fixations.samples):
            self._by_episode[(ep, cam)] = group

    def notes(self) -> list[str]:
        return getattr(self, "_notes", [])

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        n = ctx.episode.length
        h, w = label_shape(camera, self.config.resolution)
        heatmaps = np.zeros((n, h, w), np.float32)
        samples = self._by_episode.get((ctx.episode.index, camera.key))
        if samples is not None:
            frames = samples["frame"].to_numpy()
            xs = samples["x"].to_numpy() * w
            ys = samples["y"].to_numpy() * h
            inside = (frames >= 0) & (frames < n) & (xs >= 0) & (xs <= w) & (ys >= 0) & (ys <= h)
            for t, cx, cy in zip(frames[inside], xs[inside], ys[inside], strict=True):
                heatmaps[t] += gaussian_label((h, w), cx, cy, self.config.kernel, self.config.sigma)
        valid = heatmaps.reshape(n, -1).sum(axis=1) > 0
        heatmaps[~valid] = 1.0
        return CameraGaze(heatmaps, valid)
