"""Imported human eye-tracking: fixation points -> per-frame Gaussian heatmaps.

The table (CSV or Parquet) has one row per fixation sample with the columns
`episode_index, frame_index | timestamp, camera, x, y`. `timestamp` is seconds from the episode's start
and is rounded to the nearest frame; `x, y` are pixels of that camera's frame (origin top-left) or
normalised to [0, 1]. Heatmaps follow GLC's labels: a Gaussian of kernel 19 (sigma from OpenCV's rule,
3.2) on a map a quarter of GLC's 256-pixel input, i.e. 64 pixels. Several samples in one frame add up.
Frames with no sample get a uniform map and `valid = False`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from gaze_prep.errors import SourceConfigError
from gaze_prep.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
    aspect_shape,
    sha256_file,
)
from gaze_prep.sources.fixation_table import group_samples, load_fixations


class FixationsSource(GazeSource):
    """Gaussian heatmaps around recorded fixations."""

    name = "fixations"
    limits = {"resolution": AT_LEAST_ONE, "kernel": AT_LEAST_ONE, "sigma": NON_NEGATIVE}

    @dataclass
    class Config:
        """Args:
        file: the fixation table (.csv or .parquet).
        units: `pixels`, `normalized`, or `auto` (normalised when every x and y lies in [0, 1]).
        resolution: heatmap size on the frame's longer side (GLC labels: 64).
        kernel: Gaussian kernel size in heatmap pixels (GLC: 19); the Gaussian is cut off outside it.
        sigma: Gaussian sigma in heatmap pixels; 0 derives it from the kernel as OpenCV does.
        """

        file: Path | None = None
        units: str = "auto"
        resolution: int = 64
        kernel: int = 19
        sigma: float = 0.0

    def __init__(self, config: Config):
        super().__init__(config)
        if config.file is None:
            raise SourceConfigError("source 'fixations' needs the fixation table: --fixations FILE")
        if config.units not in ("auto", "pixels", "normalized"):
            raise SourceConfigError(f"--option units={config.units}: use pixels, normalized or auto")
        self._by_episode: dict[tuple[int, str], pa.Table] = {}

    def input_digests(self) -> dict[str, str]:
        return {"file": sha256_file(Path(self.config.file))}

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        fixations = load_fixations(Path(self.config.file), reader, self.config.units)
        self.normalized_input = fixations.normalized_input
        self._notes = fixations.notes()
        for (ep, cam), group in group_samples(fixations.samples):
            self._by_episode[(ep, cam)] = group

    def notes(self) -> list[str]:
        return getattr(self, "_notes", [])

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        n = ctx.episode.length
        h, w = aspect_shape(camera, self.config.resolution)
        heatmaps = np.zeros((n, h, w), np.float32)
        samples = self._by_episode.get((ctx.episode.index, camera.key))
        if samples is not None:
            frames = samples["frame"].to_numpy()
            xs = samples["x"].to_numpy() * w
            ys = samples["y"].to_numpy() * h
            inside = (frames >= 0) & (frames < n) & (xs >= 0) & (xs <= w) & (ys >= 0) & (ys <= h)
            for t, cx, cy in zip(frames[inside], xs[inside], ys[inside], strict=True):
                heatmaps[t] += self._gaussian((h, w), cx, cy)
        valid = heatmaps.reshape(n, -1).sum(axis=1) > 0
        heatmaps[~valid] = 1.0
        return CameraGaze(heatmaps, valid)

    def _gaussian(self, shape: tuple[int, int], cx: float, cy: float) -> np.ndarray:
        """A k-tap Gaussian centred on the pixel that holds (cx, cy), as GLC draws its labels."""
        k = self.config.kernel
        sigma = self.config.sigma or 0.3 * ((k - 1) * 0.5 - 1) + 0.8  # OpenCV's default for a k-tap kernel
        cy_px, cx_px = min(int(cy), shape[0] - 1), min(int(cx), shape[1] - 1)
        dy = np.arange(shape[0]) - cy_px
        dx = np.arange(shape[1]) - cx_px
        gy = np.where(np.abs(dy) <= k // 2, np.exp(-(dy**2) / (2 * sigma**2)), 0.0)
        gx = np.where(np.abs(dx) <= k // 2, np.exp(-(dx**2) / (2 * sigma**2)), 0.0)
        return np.outer(gy, gx).astype(np.float32)
