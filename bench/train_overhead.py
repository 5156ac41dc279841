"""What the gaze prior costs the trainer, as ratios measured in one run on one machine.

    python bench/train_overhead.py [--dataset demo_data/sim-pick] [--gaze DATASET/gaze/kinematic]

1. step time with lambda > 0 / step time with lambda = 0 (same batches, same policy; target <= 1.05);
2. loader items/s with gaze rows / without (LeRobotDataset streaming, in-process; target >= 0.95);
3. step time when gaze is computed inside the loop by a GLC model (the paper's Algorithm 2; GLC's small
   config, one 8-frame clip per sample and view) / step time with the precomputed sidecar. The clip
   repeats the sample's frame: decoding the 7 earlier frames a real clip needs is left out, so the real
   online cost is higher still.

The policy is the default `PolicyConfig` (dim 128, depth 4, 8 px patches) on the sidecar's token grid
(`make demo` annotates an 8 x 8 grid). Blocks of steps of the compared settings rotate, so drifting CPU
clocks affect all of them alike.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from gaze_prep.sources.glc import GLC, GLCConfig, heatmaps_from_logits  # noqa: E402
from gaze_train.config import FitConfig, PolicyConfig  # noqa: E402
from gaze_train.data import TrainSet, read_dataset  # noqa: E402
from gaze_train.model import GazePolicy  # noqa: E402
from gaze_train.trainer import build_optimizer, item_spec, resolve, step_losses  # noqa: E402


def glc_gaze(glc: GLC, clips: torch.Tensor, grid: int) -> torch.Tensor:
    """clips `[n, 3, 8, s, s]` -> patch distributions of each clip's last frame `[n, grid*grid]`."""
    with torch.no_grad():
        maps = heatmaps_from_logits(glc(clips))[:, -1]  # [n, h, w]
    g = torch.nn.functional.adaptive_avg_pool2d(maps[:, None], grid).flatten(1)
    return g / g.sum(-1, keepdim=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="demo_data/sim-pick")
    ap.add_argument("--gaze", default=None, help="sidecar [default: DATASET/gaze/kinematic]")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=6, help="timed steps per block")
    ap.add_argument("--blocks", type=int, default=6)
    ap.add_argument("--items", type=int, default=150, help="items per loader block")
    args = ap.parse_args()
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    gaze = args.gaze or str(Path(args.dataset) / "gaze" / "kinematic")
    from gaze_prep.sidecar import GazeSidecar

    sidecar = GazeSidecar(gaze)
    policy_cfg = PolicyConfig(grid=sidecar.grid, geometry=sidecar.geometry)
    cfg = FitConfig(dataset=args.dataset, gaze=gaze, batch_size=args.batch_size, policy=policy_cfg)
    run = resolve(cfg)
    info = read_dataset(args.dataset)
    cached = TrainSet(item_spec(cfg, cfg.train_episodes_list), info.reader, cache_frames=True)
    rng = np.random.default_rng(0)
    batches = [
        torch.utils.data.default_collate([cached[int(i)] for i in rng.choice(len(cached), args.batch_size)])
        for _ in range(4)
    ]
    torch.manual_seed(0)
    policy = GazePolicy(cfg.policy, run.info.stats)
    optimizer = build_optimizer(policy, cfg)

    def timed(fn) -> float:
        fn(0)  # warm-up
        start = time.perf_counter()
        for k in range(args.steps):
            fn(k)
        return (time.perf_counter() - start) / args.steps

    autocast = contextlib.nullcontext
    step = {"lambda0": [], "lambda": [], "online": []}
    glc_config = GLCConfig.small()
    glc, size = GLC(glc_config).eval(), glc_config.size

    def update(batch: dict, lam: float) -> None:
        losses = step_losses(policy, batch, cfg, lam, autocast)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()

    def online(k: int) -> None:
        batch = dict(batches[k % 4])
        imgs = batch["images"]  # [B, V, 3, S, S]; a clip = the frame 8 times, resized to GLC's input
        b, v = imgs.shape[:2]
        frames = torch.nn.functional.interpolate(imgs.flatten(0, 1), size=(size, size), mode="bilinear")
        clips = frames[:, :, None].expand(-1, -1, 8, -1, -1).contiguous()
        batch["gaze"] = glc_gaze(glc, clips, cfg.policy.grid).view(b, v, -1)
        batch["gaze_valid"] = torch.ones(b, v, dtype=torch.bool)
        update(batch, 0.1)

    def plain(lam: float):
        return lambda k: update(batches[k % 4], lam)

    settings = [("lambda0", plain(0.0)), ("lambda", plain(0.1)), ("online", online)]
    for block in range(args.blocks):
        for name, fn in settings[block % 3 :] + settings[: block % 3]:  # rotate who goes first
            step[name].append(timed(fn))
    t0, t1, t_online = (float(np.median(step[k])) for k in ("lambda0", "lambda", "online"))

    rates = {"with": [], "without": []}
    spec_with = item_spec(cfg, cfg.train_episodes_list)
    spec_without = item_spec(cfg, cfg.train_episodes_list, gaze="none")
    sets = {"with": TrainSet(spec_with, info.reader), "without": TrainSet(spec_without, info.reader)}
    order = rng.permutation(len(cached))
    for name in sets:
        sets[name][0]  # open the dataset (and sidecar) outside the timing
    for _ in range(args.blocks):
        for name, ds in sets.items():
            start = time.perf_counter()
            for i in order[: args.items]:
                ds[int(i)]
            rates[name].append(args.items / (time.perf_counter() - start))
    r_with, r_without = float(np.median(rates["with"])), float(np.median(rates["without"]))

    print(
        f"dataset {args.dataset}: {len(cached)} training frames, {len(cfg.policy.cameras)} views, "
        f"batch {args.batch_size}, policy dim {cfg.policy.dim} depth {cfg.policy.depth} "
        f"grid {cfg.policy.grid}, {torch.get_num_threads()} threads"
    )
    print(
        f"step time  lambda=0: {t0 * 1e3:.1f} ms   lambda=0.1: {t1 * 1e3:.1f} ms   "
        f"ratio {t1 / t0:.3f} (target <= 1.05)"
    )
    print(
        f"loader     with gaze: {r_with:.1f} items/s   without: {r_without:.1f} items/s   "
        f"ratio {r_with / r_without:.3f} (target >= 0.95)"
    )
    print(
        f"online GLC (small) gaze in the loop: {t_online * 1e3:.1f} ms/step   "
        f"ratio to the sidecar {t_online / t1:.2f}"
    )


if __name__ == "__main__":
    main()
