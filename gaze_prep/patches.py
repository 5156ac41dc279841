"""Heatmap -> distribution over the policy's P x P token grid (the paper's Algorithm 1, vectorised).

Algorithm 1 normalises a heatmap, sums it per patch, renormalises, and falls back to uniform when
everything is zero. It uses `floor(H / P)`-pixel patches, which drops the last `H mod P` rows and
columns. Here each axis gets a matrix A[patch, pixel] holding the fraction of each heatmap pixel that
falls in each patch, so `G = A_y H A_x^T` covers every pixel exactly once at any resolution;
`coverage="floor"` keeps the paper's behaviour for exact reproduction.

The token geometry says where the frame sits in the square image the policy tokenises:
`stretch` resizes it to the square; `pad-center` letterboxes it (Pi-0); `pad-topleft` pads right and
bottom (SmolVLA). Padding tokens get zero mass.
"""

from __future__ import annotations

from enum import StrEnum
from functools import lru_cache

import numpy as np


class Geometry(StrEnum):
    stretch = "stretch"
    pad_center = "pad-center"
    pad_topleft = "pad-topleft"


class Coverage(StrEnum):
    exact = "exact"  # every pixel counted, split between patches by area
    floor = "floor"  # the paper's floor(H/P) patches; edge pixels dropped (stretch geometry only)


def axis_overlap(n_pixels: int, frame_len: int, canvas_len: int, offset: float, grid: int) -> np.ndarray:
    """A[i, r]: fraction of heatmap pixel r that lies in patch i, along one axis.

    Pixel r spans [r, r+1) * frame_len / n_pixels + offset in canvas coordinates; patch i spans
    [i, i+1) * canvas_len / grid.
    """
    pixel = frame_len / n_pixels
    lo = offset + np.arange(n_pixels) * pixel
    edges = np.arange(grid + 1) * (canvas_len / grid)
    overlap = np.minimum(lo[None, :] + pixel, edges[1:, None]) - np.maximum(lo[None, :], edges[:-1, None])
    return np.clip(overlap, 0.0, None) / pixel


def _floor_weights(n_pixels: int, grid: int) -> np.ndarray:
    size = n_pixels // grid
    if size == 0:
        raise ValueError(f"coverage 'floor' needs at least {grid} heatmap pixels per axis, got {n_pixels}")
    a = np.zeros((grid, n_pixels))
    for i in range(grid):
        a[i, i * size : (i + 1) * size] = 1.0
    return a


@lru_cache(maxsize=64)
def projection_matrices(
    heatmap_hw: tuple[int, int],
    frame_hw: tuple[int, int],
    grid: int,
    geometry: Geometry = Geometry.stretch,
    coverage: Coverage = Coverage.exact,
) -> tuple[np.ndarray, np.ndarray]:
    """(A_y [P, h], A_x [P, w]) for heatmaps of size `heatmap_hw` drawn over frames of size `frame_hw`."""
    (h, w), (fh, fw) = heatmap_hw, frame_hw
    if coverage is Coverage.floor:
        if geometry is not Geometry.stretch:
            raise ValueError("coverage 'floor' reproduces Algorithm 1, which is defined for 'stretch' only")
        return _floor_weights(h, grid), _floor_weights(w, grid)
    if geometry is Geometry.stretch:
        return axis_overlap(h, fh, fh, 0.0, grid), axis_overlap(w, fw, fw, 0.0, grid)
    side = max(fh, fw)
    oy, ox = ((side - fh) / 2, (side - fw) / 2) if geometry is Geometry.pad_center else (0.0, 0.0)
    return axis_overlap(h, fh, side, oy, grid), axis_overlap(w, fw, side, ox, grid)


def uniform_patches(
    frame_hw: tuple[int, int], grid: int, geometry: Geometry = Geometry.stretch
) -> np.ndarray:
    """The distribution of a constant heatmap: uniform over the tokens that see the frame. `[P*P]`."""
    ay, ax = projection_matrices((1, 1), frame_hw, grid, geometry, Coverage.exact)
    g = np.outer(ay[:, 0], ax[:, 0]).ravel()
    return (g / g.sum()).astype(np.float32)


def project(
    heatmaps: np.ndarray,
    frame_hw: tuple[int, int],
    grid: int,
    geometry: Geometry = Geometry.stretch,
    coverage: Coverage = Coverage.exact,
) -> np.ndarray:
    """Patch distributions `[n, P*P]` (row-major tokens, each row sums to 1) of heatmaps `[n, h, w] >= 0`.

    Rows whose mass is zero after projection become `uniform_patches`.
    """
    n, h, w = heatmaps.shape
    ay, ax = projection_matrices((h, w), tuple(frame_hw), grid, Geometry(geometry), Coverage(coverage))
    g = np.einsum("ph,nhw,qw->npq", ay, heatmaps.astype(np.float64), ax, optimize=True).reshape(
        n, grid * grid
    )
    total = g.sum(axis=1, keepdims=True)
    out = np.divide(g, total, out=np.zeros_like(g), where=total > 0)
    out[total[:, 0] <= 0] = uniform_patches(tuple(frame_hw), grid, Geometry(geometry))
    return out.astype(np.float32)


def resample(heatmaps: np.ndarray, size: int) -> np.ndarray:
    """Area-average heatmaps `[n, h, w]` to `[n, size, size]` over the frame (for storage), sum 1 each."""
    n, h, w = heatmaps.shape
    ay, ax = projection_matrices((h, w), (h, w), size, Geometry.stretch, Coverage.exact)
    g = np.einsum("ph,nhw,qw->npq", ay, heatmaps.astype(np.float64), ax, optimize=True)
    total = g.sum(axis=(1, 2), keepdims=True)
    return np.divide(g, total, out=np.full_like(g, 1.0 / (size * size)), where=total > 0).astype(np.float32)


def entropy(dist: np.ndarray) -> np.ndarray:
    """Shannon entropy (nats) over the last axis."""
    p = dist.astype(np.float64)
    return -(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0)).sum(axis=-1).astype(np.float32)
