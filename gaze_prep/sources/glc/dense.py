"""Dense GLC inference over an episode: every frame gets a gaze map with the fewest forward passes.

A clip is `F` frames (8) sampled every `r` frames. The official GLC clip takes
`linspace(start, start + 63, 8)` of a 30 fps stream: it spans 64 frames (2.13 s), first to last sample
inclusive, with a stride of 63 / 7 = 9 frames. `sample_step` applies that rule at any fps, from the
span in seconds, so that 10, 20 and 30 fps data see the same amount of time. Clips are tiled in blocks of
`F * r` frames: within a block, the clips starting at offsets 0 .. r-1 together cover each frame exactly
once. One pass therefore costs ceil(n / (F*r)) * r clips, i.e. n / F forward passes, the minimum when
each pass yields F maps. `passes > 1` repeats the tiling shifted by a fraction of a block and averages,
for smoother maps. Frames past the episode's ends are padded by repeating the edge frame; their outputs
are dropped.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from gaze_common.patches import axis_overlap
from gaze_prep.settings import GLCPrecision
from gaze_prep.sources.glc.model import GLC, heatmaps_from_logits
from gaze_prep.sources.glc.precision import autocast

MEAN, STD = 0.45, 0.225  # GLC's input normalisation, the same for the three channels


def sample_step(fps: float, span_s: float, clip_frames: int) -> int:
    """r: frames between the sampled frames of one clip.

    PySlowFast (GLC's code base) takes a clip of `span_s * fps` frames and samples it at
    `linspace(start, start + span_s * fps - 1, clip_frames)`; r is that spacing in whole frames
    (9 for 64 frames at 30 fps)."""
    if clip_frames < 2:
        return 1
    return max(1, round((span_s * fps - 1) / (clip_frames - 1)))


def clip_plan(n: int, step: int, clip_frames: int = 8, passes: int = 1) -> np.ndarray:
    """Frame indices `[n_clips, clip_frames]` (may fall outside [0, n): padding) covering every frame of
    `range(n)` exactly once per pass."""
    block = clip_frames * step
    clips = []
    for p in range(passes):
        start = -(p * block // passes)
        while start < n:
            for phase in range(step):
                first = start + phase
                idx = first + step * np.arange(clip_frames)
                if (idx >= 0).any() and (idx < n).any():
                    clips.append(idx)
            start += block
    return np.array(clips, dtype=np.int64).reshape(-1, clip_frames)


def crop_geometry(frame_hw: tuple[int, int], size: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """PySlowFast's test transform: short side -> `size` (floor of the long side), centre crop `size`.
    Returns the resized (h, w) and the crop's top-left (y0, x0) in resized pixels."""
    h, w = frame_hw
    if h <= w:
        new = (size, int(math.floor(w / h * size)))
    else:
        new = (int(math.floor(h / w * size)), size)
    return new, (int(math.ceil((new[0] - size) / 2)), int(math.ceil((new[1] - size) / 2)))


def preprocess(frames: np.ndarray, size: int) -> torch.Tensor:
    """uint8 `[b, H, W, 3]` -> resized, centre-cropped `[b, 3, size, size]` in pixel units (float16).

    Bilinear resizing commutes with the per-channel normalisation, so it is applied later, per batch."""
    (nh, nw), (y0, x0) = crop_geometry(frames.shape[1:3], size)
    t = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    t = F.interpolate(t, size=(nh, nw), mode="bilinear", align_corners=False)
    return t[:, :, y0 : y0 + size, x0 : x0 + size].to(torch.float16)


def crop_to_frame(maps: np.ndarray, frame_hw: tuple[int, int], size: int) -> np.ndarray:
    """Maps `[n, m, m]` over the centre crop -> maps over the whole frame (zero where GLC did not look),
    mass preserved, at the crop maps' pixel size. The crop's edges need not fall on the canvas grid, so
    up to one map pixel of mass straddles them."""
    h, w = frame_hw
    (nh, nw), (y0, x0) = crop_geometry(frame_hw, size)
    m = maps.shape[1]
    sy, sx = h / nh, w / nw  # frame pixels per resized pixel
    rows = max(1, round(h / (sy * size / m)))
    cols = max(1, round(w / (sx * size / m)))
    ay = axis_overlap(m, size * sy, h, y0 * sy, rows)
    ax = axis_overlap(m, size * sx, w, x0 * sx, cols)
    return np.einsum("rh,nhw,cw->nrc", ay, maps, ax, optimize=True).astype(np.float32)


def prefetch(items: Iterator, depth: int = 2) -> Iterator:
    """Run an iterator in a background thread (decoding overlaps the model; both release the GIL)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()

    def worker() -> None:
        try:
            for item in items:
                q.put(item)
        except BaseException as exc:  # re-raised in the consumer
            q.put(exc)
        q.put(done)

    threading.Thread(target=worker, daemon=True).start()
    while (item := q.get()) is not done:
        if isinstance(item, BaseException):
            raise item
        yield item


@torch.inference_mode()
def dense_gaze(
    model: GLC,
    batches: Iterator[np.ndarray],
    n_frames: int,
    step: int,
    passes: int = 1,
    batch_size: int = 4,
    temperature: float = 2.0,
    precision: GLCPrecision = GLCPrecision.fp32,
) -> np.ndarray:
    """Per-frame GLC heatmaps `[n, m, m]` over the centre crop of one stream of frame batches."""
    return dense_gaze_streams(model, [(batches, n_frames)], step, passes, batch_size, temperature, precision)[
        0
    ]


@torch.inference_mode()
def dense_gaze_streams(
    model: GLC,
    streams: list[tuple[Iterator[np.ndarray], int]],
    step: int,
    passes: int = 1,
    batch_size: int = 4,
    temperature: float = 2.0,
    precision: GLCPrecision = GLCPrecision.fp32,
    forward: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> list[np.ndarray]:
    """Dense heatmaps for several streams (episodes x cameras) at once: their clips share forward batches,
    so short episodes and several cameras still fill a GPU batch. `forward` runs the network on a batch
    (default: `model` itself; the source passes its `BatchShapePicker`).

    Each stream is `(frame batches in order, frame count)`. Clips run in order of the last frame they
    need, so all streams advance together and each keeps only the frames a pending clip still needs:
    every frame is decoded and resized once, in a background thread per stream, while the model runs.
    Batch k+1 is assembled (and, on CUDA, copied from pinned memory) while the device computes batch k;
    its maps come back to the host asynchronously. On the CPU the same code runs with plain copies.
    """
    cfg = model.config
    device = next(model.parameters()).device
    out_size = cfg.size // cfg.patch_stride[1]
    # every clip as (stream, frame indices), in the order its frames become available
    clips = [(s, row) for s, (_, n) in enumerate(streams) for row in clip_plan(n, step, cfg.frames, passes)]
    clips.sort(key=lambda c: int(c[1].clip(0, streams[c[0]][1] - 1).max()))
    acc = [np.zeros((n, out_size, out_size), np.float64) for _, n in streams]
    counts = [np.zeros(n, np.int64) for _, n in streams]
    frames: list[dict[int, torch.Tensor]] = [{} for _ in streams]
    sources = [prefetch(preprocess(b, cfg.size) for b in batches) for batches, _ in streams]
    have = [0] * len(streams)
    # the last clip that needs each frame
    last_use: list[dict[int, int]] = [{} for _ in streams]
    for k, (s, row) in enumerate(clips):
        for i in np.unique(row.clip(0, streams[s][1] - 1)):
            last_use[s][int(i)] = k
    mean = torch.tensor(MEAN * 255, device=device)
    std = torch.tensor(STD * 255, device=device)
    pending: tuple[list, torch.Tensor, Any] | None = None  # the batch whose maps are on their way back
    for b0 in range(0, len(clips), batch_size):
        chunk = clips[b0 : b0 + batch_size]
        rows = []
        for s, row in chunk:
            clamped = row.clip(0, streams[s][1] - 1)
            while have[s] <= clamped.max():
                for f in next(sources[s]):
                    frames[s][have[s]] = f
                    have[s] += 1
            rows.append(torch.stack([frames[s][int(i)] for i in clamped], dim=1))
        x = (to_device(torch.stack(rows), device).float() - mean) / std
        with autocast(device, precision):
            maps = heatmaps_from_logits((forward or model)(x), temperature)
        if pending is not None:
            accumulate(pending, streams, acc, counts)
        pending = (chunk, *to_host(maps))
        done = b0 + len(chunk) - 1
        for s in {s for s, _ in chunk}:
            for i in [i for i in frames[s] if last_use[s].get(i, -1) <= done]:
                del frames[s][i]
    if pending is not None:
        accumulate(pending, streams, acc, counts)
    for source in sources:  # drain the decoders so their threads end
        for _ in source:
            pass
    return [
        (a / np.maximum(c, 1)[:, None, None]).astype(np.float32) for a, c in zip(acc, counts, strict=True)
    ]


def to_device(batch: torch.Tensor, device: torch.device) -> torch.Tensor:
    """A host batch on `device`; to CUDA from pinned memory without blocking the host."""
    if device.type != "cuda":
        return batch.to(device)
    return batch.pin_memory().to(device, non_blocking=True)


def to_host(maps: torch.Tensor) -> tuple[torch.Tensor, Any]:
    """Start copying `maps` to the host: (host tensor, event to wait on; None when already there)."""
    if maps.device.type != "cuda":
        return maps, None
    host = torch.empty(maps.shape, dtype=maps.dtype, pin_memory=True)
    host.copy_(maps, non_blocking=True)
    event = torch.cuda.Event()
    event.record()
    return host, event


def accumulate(
    pending: tuple[list, torch.Tensor, Any],
    streams: list[tuple[Iterator[np.ndarray], int]],
    acc: list[np.ndarray],
    counts: list[np.ndarray],
) -> None:
    """Add a finished batch's maps to the frames they belong to (padding frames dropped)."""
    chunk, maps, event = pending
    if event is not None:
        event.synchronize()
    for (s, row), m in zip(chunk, maps.numpy(), strict=True):
        inside = (row >= 0) & (row < streams[s][1])
        np.add.at(acc[s], row[inside], m[inside])
        np.add.at(counts[s], row[inside], 1)
