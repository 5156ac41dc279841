"""What the gaze KL costs a lerobot Pi0 / Pi0.5 training step, as ratios measured in one run.

    python bench/backbone_overhead_pi0.py [--kind pi0|pi05] [--batch-size 2] [--steps 3] [--blocks 4]

1. step time (forward, backward, AdamW step) with lambda > 0 (the adapter captures the last PaliGemma
   layer's q/k and adds lambda * KL) / the same step of the unmodified policy (lambda = 0); target <= 1.05;
2. peak memory ratio, same two steps: on CUDA `max_memory_allocated`; on CPU, where torch keeps no
   allocator statistics, the bytes autograd saves for backward (the activations, which is what the KL
   adds; parameters, gradients and optimizer state are the same in both).

The policy is the tiny offline Pi0 of tests/support/pi.py (Gemma width 64, 3 layers, 1-layer SigLIP at
224 px: 2 cameras x 256 image tokens, like the full model), random weights, float32; the gaze rows are
uniform (the cost does not depend on their values). Blocks of the two settings alternate, so drifting CPU
clocks affect both alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()

from gaze_train.backbones.pi0 import PiAttention  # noqa: E402
from gaze_train.kl import gaze_kl  # noqa: E402
from tests.support.pi import raw_batch, tiny_pi, tiny_processors  # noqa: E402

CAMERAS = {"observation.images.front": (48, 64), "observation.images.wrist": (32, 32)}


class SavedBytes:
    """Peak bytes of the tensors autograd holds for backward while active (CPU's stand-in for a peak)."""

    def __init__(self):
        self.live = self.peak = 0

    def pack(self, t: torch.Tensor):
        n = t.numel() * t.element_size()
        self.live += n
        self.peak = max(self.peak, self.live)
        return t

    def unpack(self, t: torch.Tensor) -> torch.Tensor:
        return t

    def __enter__(self):
        self.live = self.peak = 0
        self._ctx = torch.autograd.graph.saved_tensors_hooks(self.pack, self.unpack)
        self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        self._ctx.__exit__(*exc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", choices=["pi0", "pi05"], default="pi0")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--steps", type=int, default=3, help="timed steps per block")
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--layer", default="last", choices=["last", "penultimate", "expert"])
    args = ap.parse_args()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    policy = tiny_pi(args.kind, CAMERAS, device=device)
    policy.train()
    pre, _ = tiny_processors(policy.config)
    tasks = ["pick up the red cube", "move the square"] * args.batch_size
    batch = pre(raw_batch(CAMERAS, tasks[: args.batch_size]))
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    adapter = PiAttention(policy, list(CAMERAS), args.layer)
    gaze = torch.full((args.batch_size, len(CAMERAS), 256), 1 / 256, device=device)
    valid = torch.ones(args.batch_size, len(CAMERAS), dtype=torch.bool, device=device)

    def step(lam: float) -> None:
        if lam > 0:
            with adapter.capturing(batch):
                loss, _ = policy.forward(batch)
            loss = loss + lam * gaze_kl(gaze, adapter.attention(), valid)
        else:
            loss, _ = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def timed(lam: float) -> float:
        step(lam)  # warm-up
        if device == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(args.steps):
            step(lam)
        if device == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - start) / args.steps

    def peak(lam: float) -> int:
        if device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            step(lam)
            return torch.cuda.max_memory_allocated()
        with SavedBytes() as saved:
            step(lam)
        return saved.peak

    times: dict[float, list[float]] = {0.0: [], 0.1: []}
    for block in range(args.blocks):
        for lam in (0.0, 0.1) if block % 2 == 0 else (0.1, 0.0):
            times[lam].append(timed(lam))
    t0, t1 = (float(np.median(times[k])) for k in (0.0, 0.1))
    m0, m1 = peak(0.0), peak(0.1)
    n_params = sum(p.numel() for p in policy.parameters())
    what = "peak allocated" if device == "cuda" else "saved for backward"
    print(
        f"tiny {args.kind} ({n_params / 1e6:.1f} M parameters, {len(CAMERAS)} cameras x 256 tokens), "
        f"batch {args.batch_size}, gaze_layer {args.layer}, {device}, {torch.get_num_threads()} threads"
    )
    print(
        f"step time  lambda=0: {t0 * 1e3:.0f} ms   lambda=0.1: {t1 * 1e3:.0f} ms   "
        f"ratio {t1 / t0:.3f} (target <= 1.05)"
    )
    print(
        f"memory ({what})  lambda=0: {m0 / 2**20:.1f} MiB   lambda=0.1: {m1 / 2**20:.1f} MiB   "
        f"ratio {m1 / m0:.3f}"
    )


if __name__ == "__main__":
    main()
