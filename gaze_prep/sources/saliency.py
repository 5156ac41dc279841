"""Classical single-frame saliency: the spectral residual of Hou & Zhang (CVPR 2007).

It needs no weights and stands in for the paper's single-frame DeepGaze comparison: a bottom-up map of
what stands out in one image, with no notion of the task or of time. On a small grey image, the log
amplitude spectrum minus its local average (the "residual") is recombined with the original phase;
the squared inverse transform, blurred, is the saliency map.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gaze_common.lerobot_io import CameraInfo
from gaze_prep.sources.base import POSITIVE, Bound, CameraGaze, EpisodeContext, GazeSource, aspect_shape


class SaliencySource(GazeSource):
    """Spectral-residual saliency of every frame."""

    name = "saliency"
    limits = {"resolution": Bound(4), "blur": POSITIVE}  # the spectral residual needs a few pixels

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        resolution: the frame is shrunk to this many pixels on its longer side first (Hou & Zhang use
            64: the residual describes coarse structure, and the FFT stays cheap).
        blur: sigma of the final Gaussian blur, in pixels of that small image.
        """

        resolution: int = 64
        blur: float = 2.5

    config: Config

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        h, w = aspect_shape(camera, self.config.resolution)
        # The decoder shrinks the frames while converting colours: cheaper than full-size RGB + resize.
        maps = [self.saliency(batch, (h, w)) for batch in ctx.frames(camera.key, size=(h, w))]
        heatmaps = np.concatenate(maps) if maps else np.zeros((0, h, w), np.float32)
        return CameraGaze(heatmaps, np.ones(len(heatmaps), bool))

    def saliency(self, frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Saliency maps `[b, h, w]` for uint8 RGB frames `[b, H, W, 3]`."""
        h, w = size
        if frames.shape[1:3] != (h, w):
            frames = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])
        # ITU-R 601 luma, as cv2.COLOR_RGB2GRAY, for the whole batch at once.
        grey = frames.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) / 255.0
        spectrum = np.fft.fft2(grey, axes=(1, 2))  # numpy 2 keeps float32 input in complex64
        amplitude = np.abs(spectrum) + 1e-8
        log_amplitude = np.log(amplitude)
        # 3x3 mean of the log amplitude, wrapping around: the spectrum is periodic.
        local_mean = (
            sum(np.roll(log_amplitude, (dy, dx), axis=(1, 2)) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9
        )
        # exp(residual + i*phase) written as spectrum * exp(residual) / |spectrum|: no angle, no complex exp.
        recombined = spectrum * (np.exp(log_amplitude - local_mean) / amplitude)
        maps = (np.abs(np.fft.ifft2(recombined, axes=(1, 2))) ** 2).astype(np.float32)
        maps = np.stack([cv2.GaussianBlur(m, (0, 0), self.config.blur) for m in maps])
        return np.maximum(maps, 0.0)
