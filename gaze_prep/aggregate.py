"""Temporal aggregation of per-frame heatmaps within one episode.

    H~_t = sum_d w_d * v_{t+d} * H_{t+d} / sum_d w_d * v_{t+d},   d in the window, t+d inside the episode

Each frame's heatmap is first normalised to sum 1 so every frame weighs the same. `v` is the source's
valid flag: invalid frames (no fixation recorded...) drop out of the window instead of pulling it toward
uniform. Weights are renormalised where the window leaves the episode, so two episodes never mix: the
caller passes one episode at a time.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np


class WindowWeights(StrEnum):
    uniform = "uniform"  # equal weight for d in [-T, T]
    gaussian = "gaussian"  # exp(-d^2 / 2 sigma^2) for d in [-T, T]
    causal = "causal"  # equal weight for d in [-T, 0]: only frames already seen


def window_kernel(window: int, weights: WindowWeights, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Offsets d and their weights w_d for a window of `window` frames on each side."""
    if window < 0:
        raise ValueError("window must be >= 0")
    offsets = np.arange(-window, 1) if weights is WindowWeights.causal else np.arange(-window, window + 1)
    if weights is WindowWeights.gaussian:
        if sigma <= 0:
            raise ValueError("gaussian window needs sigma > 0")
        w = np.exp(-(offsets.astype(np.float64) ** 2) / (2 * sigma**2))
    else:
        w = np.ones(len(offsets))
    return offsets, w


def normalise_frames(heatmaps: np.ndarray) -> np.ndarray:
    """Each frame divided by its sum; all-zero frames stay zero."""
    total = heatmaps.sum(axis=(1, 2), keepdims=True, dtype=np.float64)
    return np.divide(heatmaps, total, out=np.zeros_like(heatmaps), where=total > 0).astype(np.float32)


def aggregate(
    heatmaps: np.ndarray,
    valid: np.ndarray,
    window: int,
    weights: WindowWeights = WindowWeights.gaussian,
    sigma: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Windowed average `[n, h, w]` of one episode's heatmaps, and the frames where it is defined.

    A frame whose window holds no valid frame gets a zero map and `valid = False`; the patch projection
    turns zero maps into the uniform distribution.
    """
    n = len(heatmaps)
    frames = normalise_frames(heatmaps)
    usable = valid & (frames.reshape(n, -1).sum(axis=1) > 0)
    offsets, w = window_kernel(window, weights, sigma)
    acc = np.zeros(frames.shape, np.float32)
    weight_sum = np.zeros(n, np.float64)
    for d, wd in zip(offsets, w, strict=True):
        # target frames t with t+d inside the episode: t in [max(0,-d), min(n, n-d))
        lo, hi = max(0, -d), min(n, n - d)
        if lo >= hi:
            continue
        src = slice(lo + d, hi + d)
        contrib = (wd * usable[src]).astype(np.float32)
        acc[lo:hi] += contrib[:, None, None] * frames[src]
        weight_sum[lo:hi] += contrib
    defined = weight_sum > 0
    acc[defined] /= weight_sum[defined, None, None].astype(np.float32)
    return acc, defined
