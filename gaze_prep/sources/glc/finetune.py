"""`gaze-prep finetune-glc`: adapt GLC to a dataset's video with gaze labels from a sidecar.

The paper fine-tunes GLC on simulation video with human gaze. Labels are the aggregated heatmaps a
`fixations` or `kinematic` sidecar stores (`--heatmap-size`), cut to the centre crop GLC sees and
resampled to its output grid. The loss is GLC's own: KL(prediction || label) of the temperature-2 frame
softmax, summed over frames and divided by T * log(H * W); frames without a valid label are left out.

Checkpoints are safetensors (weights + architecture) with the optimiser and RNG state beside them
(`<out>.state.pt`), so `--resume` continues exactly where a run stopped.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from gaze_common.errors import SidecarError
from gaze_common.io import atomic_path
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.output import check_output_file
from gaze_common.patches import axis_overlap
from gaze_common.progress import progress_bar
from gaze_common.sidecar import GazeSidecar
from gaze_prep.errors import GazePrepError
from gaze_prep.finetune_settings import FinetuneSettings, GLCArchitecture
from gaze_prep.sources.glc.checkpoint import load_glc, save_glc
from gaze_prep.sources.glc.dense import MEAN, STD, crop_geometry, preprocess, sample_step
from gaze_prep.sources.glc.model import GLC, GLCConfig


def glc_kl_loss(
    logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, temperature: float = 2.0
) -> torch.Tensor:
    """GLC's loss. logits `(B, 1, T, H, W)`, target `(B, T, H, W)` summing to 1 per frame, valid `(B, T)`."""
    b, _, t, h, w = logits.shape
    p = torch.softmax(logits.reshape(b, t, h * w).float() / temperature, dim=-1)
    q = target.reshape(b, t, h * w)
    kl = (p * torch.log(p + 1e-10)).sum(-1) - (p * torch.log(q + 1e-10)).sum(-1)
    return ((kl * valid).sum(-1) / (t * math.log(h * w))).mean()


def labels_to_crop(
    heat: np.ndarray, frame_hw: tuple[int, int], size: int, out: int
) -> tuple[np.ndarray, np.ndarray]:
    """Stored heatmaps `[n, S, S]` (frame stretched to a square) -> `[n, out, out]` over GLC's centre crop,
    renormalised; the second array says which frames keep any mass inside the crop."""
    n, s, _ = heat.shape
    h, w = frame_hw
    (nh, nw), (y0, x0) = crop_geometry(frame_hw, size)
    sy, sx = h / nh, w / nw
    ay = axis_overlap(s, h, size * sy, -y0 * sy, out)
    ax = axis_overlap(s, w, size * sx, -x0 * sx, out)
    crop = np.einsum("rh,nhw,cw->nrc", ay, heat.astype(np.float64), ax, optimize=True)
    total = crop.sum(axis=(1, 2), keepdims=True)
    ok = total[:, 0, 0] > 1e-8
    crop = np.divide(crop, total, out=np.zeros_like(crop), where=total > 1e-8)
    return crop.astype(np.float32), ok


class ClipSampler:
    """Random training clips from episodes decoded once into memory at GLC's input size."""

    def __init__(self, reader: LeRobotReader, sidecar: GazeSidecar, config: GLCConfig, span: float):
        heat_size = (sidecar.manifest.get("heatmaps") or {}).get("size")
        if not heat_size:
            raise SidecarError(
                f"{sidecar.path}: no stored heatmaps to learn from; annotate the labels with "
                "--heatmap-size 64"
            )
        out = config.size // config.patch_stride[1]
        self.config, self.step = config, sample_step(reader.fps, span, config.frames)
        self.items = []  # (frames [n, 3, S, S] float16, labels [n, out, out], valid [n])
        for ep in reader.episodes:
            rows = slice(ep.from_index, ep.to_index)
            _, valid = sidecar.rows(rows)
            heat = sidecar.heatmaps(rows)
            if heat is None:  # the manifest lists heatmaps the arrays lack
                raise SidecarError(f"{sidecar.path}: the manifest lists heatmaps but gaze.zarr has none")
            for c, key in enumerate(sidecar.cameras):
                if not valid[:, c].any():
                    continue
                cam = reader.camera(key)
                frames = torch.cat([preprocess(b, config.size) for b in reader.iter_frames(ep, key)])
                labels, inside = labels_to_crop(
                    heat[:, c].astype(np.float32), (cam.height, cam.width), config.size, out
                )
                self.items.append((frames, torch.from_numpy(labels), torch.from_numpy(valid[:, c] & inside)))
        if not self.items:
            raise SidecarError(f"{sidecar.path}: no valid gaze labels to learn from")

    def sample(
        self, batch: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        xs, ys, vs = [], [], []
        for _ in range(batch):
            frames, labels, valid = self.items[int(torch.randint(len(self.items), (1,), generator=generator))]
            n = len(frames)
            start = int(torch.randint(n, (1,), generator=generator))
            idx = (start + self.step * torch.arange(self.config.frames)).clamp(max=n - 1)
            xs.append(frames[idx].permute(1, 0, 2, 3))
            ys.append(labels[idx])
            vs.append(valid[idx])
        x = (torch.stack(xs).float() - MEAN * 255) / (STD * 255)
        return x, torch.stack(ys), torch.stack(vs).float()


def state_path(out: Path) -> Path:
    return out.with_name(out.name + ".state.pt")


def finetune(s: FinetuneSettings, progress: bool = True) -> list[float]:
    """Train; returns the loss of every step run by this call."""
    check_output_file(s.out, "--out", GazePrepError)
    if not s.resume and (s.out.exists() or state_path(s.out).exists()):  # someone's weights, or a run
        raise GazePrepError(f"--out {s.out}: exists; pass --resume to continue that run, or another --out")
    torch.manual_seed(s.seed)
    reader = LeRobotReader.open(s.dataset)
    sidecar = GazeSidecar(s.labels)
    sidecar.check_dataset(reader.fingerprint())
    start_step = 0
    if s.resume:
        if not s.out.is_file() or not state_path(s.out).is_file():
            raise GazePrepError(
                f"--resume: no checkpoint at {s.out} (and {state_path(s.out).name}) to resume from"
            )
        model = load_glc(s.out, s.device)
    elif s.checkpoint is not None:
        model = load_glc(s.checkpoint, s.device)
    else:
        architecture = GLCConfig() if s.config == GLCArchitecture.full else GLCConfig.small()
        model = GLC(architecture).to(s.device)
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=s.lr, weight_decay=s.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda k: 0.5 * (1 + math.cos(math.pi * min(k, s.steps) / s.steps))
    )
    generator = torch.Generator().manual_seed(s.seed)
    if s.resume:
        state = torch.load(state_path(s.out), map_location="cpu", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        start_step = int(state["step"])
    sampler = ClipSampler(reader, sidecar, model.config, s.span)
    losses: list[float] = []
    with progress_bar("finetune-glc", progress, "loss {task.fields[loss]}") as bar:
        task = bar.add_task("", total=s.steps, completed=start_step, loss="-")
        end = min(s.steps, s.stop_after) if s.stop_after is not None else s.steps
        for step in range(start_step, end):
            x, y, v = sampler.sample(s.batch_size, generator)
            loss = glc_kl_loss(model(x.to(s.device)), y.to(s.device), v.to(s.device))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            scheduler.step()
            losses.append(loss.item())
            bar.update(task, completed=step + 1, loss=f"{losses[-1]:.4f}")
            if (step + 1) % s.save_every == 0 or step + 1 == end:
                save_checkpoint(model, optimizer, scheduler, generator, step + 1, s.out)
    return losses


def save_checkpoint(
    model: GLC,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    generator: torch.Generator,
    step: int,
    out: Path,
) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    save_glc(model, out)
    state = {
        "step": step,
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "generator": generator.get_state(),
        "torch_rng": torch.get_rng_state(),
    }
    with atomic_path(state_path(out)) as tmp:
        torch.save(state, tmp)
