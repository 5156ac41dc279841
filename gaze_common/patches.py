"""Heatmap -> distribution over the policy's P x P token grid (the paper's Algorithm 1, vectorised).

Algorithm 1 normalises a heatmap, sums it per patch, renormalises, and falls back to uniform when
everything is zero. It uses `floor(H / P)`-pixel patches, which drops the last `H mod P` rows and
columns. Here each axis gets a matrix A[patch, pixel] holding the fraction of each heatmap pixel that
falls in each patch, so `G = A_y H A_x^T` covers every pixel exactly once at any resolution;
`coverage="floor"` keeps the paper's behaviour for exact reproduction.

The token geometry says where the frame sits in the square image the policy tokenises:
`stretch` resizes it to the square; `pad-center` letterboxes it (Pi0, Pi0.5: lerobot's
`resize_with_pad_torch`); `pad-bottomright` pads left and top, so the content sits bottom-right (SmolVLA:
lerobot's `resize_with_pad`); `pad-topleft` pads right and bottom (content top-left; no lerobot policy).
Padding tokens get zero mass. `canvas_box` is the one rule for where the frame lands: projection here,
`render`, the lean policy's canvases and the lerobot adapters all use it.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from functools import lru_cache

import numpy as np


class Geometry(StrEnum):
    stretch = "stretch"  # resized to the square, aspect ratio lost
    pad_center = "pad-center"  # letterboxed, content centred (Pi0 / Pi0.5)
    pad_bottomright = "pad-bottomright"  # padded left and top, content bottom-right (SmolVLA)
    pad_topleft = "pad-topleft"  # padded right and bottom, content top-left


@dataclass(frozen=True)
class CanvasBox:
    """Where a frame's content sits on a `side x side` canvas, in whole canvas pixels."""

    top: int
    left: int
    height: int
    width: int


def canvas_box(frame_hw: tuple[int, int], side: int, geometry: Geometry | str) -> CanvasBox:
    """The content box of a `frame_hw` frame on a square canvas of `side` pixels.

    The padded geometries scale the frame to fit with lerobot's rounding (`int(length / ratio)`, as its
    `resize_with_pad` and `resize_with_pad_torch` do), then place it: centred (the odd pixel of padding
    going bottom/right, like `divmod` there), bottom-right or top-left.
    """
    geometry = Geometry(geometry)
    fh, fw = frame_hw
    if geometry is Geometry.stretch:
        return CanvasBox(0, 0, side, side)
    ratio = max(fh / side, fw / side)
    h, w = max(1, int(fh / ratio)), max(1, int(fw / ratio))
    if geometry is Geometry.pad_center:
        top, left = (side - h) // 2, (side - w) // 2
    elif geometry is Geometry.pad_bottomright:
        top, left = side - h, side - w
    else:
        top, left = 0, 0
    return CanvasBox(top, left, h, w)


class Coverage(StrEnum):
    exact = "exact"  # every pixel counted, split between patches by area
    floor = "floor"  # the paper's floor(H/P) patches; edge pixels dropped (stretch geometry only)


def axis_overlap(n_pixels: int, frame_len: float, canvas_len: float, offset: float, grid: int) -> np.ndarray:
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
    # The canvas in frame pixels: the content keeps its size, the padding is whole pixels.
    side = max(fh, fw)
    box = canvas_box((fh, fw), side, geometry)
    return axis_overlap(h, fh, side, box.top, grid), axis_overlap(w, fw, side, box.left, grid)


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
    out[total[:, 0] <= 0] = uniform_patches((frame_hw[0], frame_hw[1]), grid, Geometry(geometry))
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
