"""Baselines that look at nothing: a uniform prior and a centre bias.

They are the controls of the paper's ablations: `uniform` gaze asks whether any target helps, and
`center` whether a photographer's centre bias is all a gaze source provides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaze_common.lerobot_io import CameraInfo
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    POSITIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
    aspect_shape,
)


class UniformSource(GazeSource):
    """Equal mass on every pixel of the frame (after patch projection: on every non-padding token)."""

    name = "uniform"

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        n = ctx.episode.length
        # A 1x1 heatmap spans the whole frame; the projection spreads it by area.
        return CameraGaze(np.ones((n, 1, 1), np.float32), np.ones(n, bool))


class CenterSource(GazeSource):
    """An isotropic Gaussian at the frame centre, the same on every frame."""

    name = "center"
    limits = {"sigma": POSITIVE, "resolution": AT_LEAST_ONE}

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        sigma: standard deviation as a fraction of the frame's shorter side.
        resolution: heatmap size on the frame's longer side, in pixels.
        """

        sigma: float = 0.25
        resolution: int = 64

    config: Config

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        h, w = aspect_shape(camera, self.config.resolution)
        sigma = self.config.sigma * min(h, w)
        ys = np.arange(h) + 0.5 - h / 2
        xs = np.arange(w) + 0.5 - w / 2
        blob = np.exp(-(ys[:, None] ** 2 + xs[None, :] ** 2) / (2 * sigma**2)).astype(np.float32)
        n = ctx.episode.length
        return CameraGaze(np.repeat(blob[None], n, axis=0), np.ones(n, bool))
