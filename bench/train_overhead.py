"""What the gaze prior costs the trainer, as ratios measured in one run on one machine.

    python bench/train_overhead.py [--dataset demo_data/sim-pick-fast] [--gaze DATASET/gaze/kinematic]

1. step time with lambda > 0 / step time of a run with `--gaze none` (same batches without their gaze
   rows, same policy: no KL, no top-k, no gaze work at all; target <= 1.05);
2. loader items/s with gaze rows / without (LeRobotDataset streaming, in-process; target >= 0.95);
3. step time when gaze is computed inside the loop by GLC (the paper's Algorithm 2: the full released
   network by default, `--glc small` for a quick look) on one clip per sample and view made of 8
   distinct frames of the sample's episode (the sample's frame and the 7 before it at GLC's stride) /
   step time with the precomputed sidecar. The clips are assembled before timing: decoding the frames
   a real clip needs is left out, so the real online cost is higher still.

The policy is the default `PolicyConfig` (dim 128, depth 4, 8 px patches) on the sidecar's token grid
(`make demo` annotates an 8 x 8 grid). The two sidecar arms take turns in blocks whose order alternates,
so drifting CPU clocks affect both alike. The online arm is timed after them, on its own: one of its
steps runs the full GLC on 32 clips (minutes on CPU, several GB of activations). Interleaved with it,
the two sidecar arms once differed by 33 % (342 vs 455 ms); timed apart, by 3 %.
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
from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()

from gaze_prep.sources.glc.dense import sample_step  # noqa: E402
from gaze_prep.sources.glc.model import GLC, GLCConfig, heatmaps_from_logits  # noqa: E402
from gaze_train.config import FitConfig, PolicyConfig  # noqa: E402
from gaze_train.data import TrainSet, read_dataset  # noqa: E402
from gaze_train.model.policy import GazePolicy  # noqa: E402
from gaze_train.trainer import build_optimizer, item_spec, resolve, step_losses  # noqa: E402


def glc_gaze(glc: GLC, clips: torch.Tensor, grid: int) -> torch.Tensor:
    """clips `[n, 3, 8, s, s]` -> patch distributions of each clip's last frame `[n, grid*grid]`."""
    with torch.no_grad():
        maps = heatmaps_from_logits(glc(clips))[:, -1]  # [n, h, w]
    g = torch.nn.functional.adaptive_avg_pool2d(maps[:, None], grid).flatten(1)
    return g / g.sum(-1, keepdim=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="demo_data/sim-pick-fast")
    ap.add_argument("--gaze", default=None, help="sidecar [default: DATASET/gaze/kinematic]")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=6, help="timed steps per block")
    ap.add_argument("--blocks", type=int, default=6)
    ap.add_argument("--items", type=int, default=150, help="items per loader block")
    ap.add_argument("--glc", choices=["full", "small"], default="full", help="GLC network of the online arm")
    ap.add_argument("--online-steps", type=int, default=2, help="timed online-GLC steps (after 1 warm-up)")
    args = ap.parse_args()
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    gaze = args.gaze or str(Path(args.dataset) / "gaze" / "kinematic")
    from gaze_common.sidecar import GazeSidecar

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

    warm: set[str] = set()

    def timed(name: str, fn, steps: int) -> float:
        if name not in warm:  # one warm-up step per arm
            fn(0)
            warm.add(name)
        start = time.perf_counter()
        for k in range(steps):
            fn(k)
        return (time.perf_counter() - start) / steps

    autocast = contextlib.nullcontext
    step = {"none": [], "lambda": [], "online": []}
    glc_config = GLCConfig() if args.glc == "full" else GLCConfig.small()
    glc, size = GLC(glc_config).eval(), glc_config.size
    stride = sample_step(info.reader.fps, 64 / 30, glc_config.frames)
    position = {int(cached[i]["index"]): i for i in range(len(cached))}
    episode_start = {
        g: ep.from_index for ep in info.reader.episodes for g in range(ep.from_index, ep.to_index)
    }

    def clip_frames(batch: dict) -> torch.Tensor:
        """Each sample's clip per view `[B * V, 3, 8, size, size]`: its frame and the 7 before it at GLC's
        stride (clamped to the episode's first frame; an earlier frame outside the training split is
        replaced by the nearest one inside it)."""
        clips = []
        for g in batch["index"].tolist():
            idx = [max(episode_start[g], g - stride * (7 - j)) for j in range(8)]
            idx = [i if i in position else g for i in idx]
            clips.append(torch.stack([cached[position[i]]["images"] for i in idx], dim=2))  # [V, 3, 8, S, S]
        x = torch.stack(clips).flatten(0, 1)
        n, c, t, h, w = x.shape
        x = x.permute(0, 2, 1, 3, 4).reshape(n * t, c, h, w)
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear")
        return x.view(n, t, c, size, size).permute(0, 2, 1, 3, 4).contiguous()

    online_clips = [clip_frames(b) for b in batches[:2]]
    # [clips, 7]: does each frame of a clip differ from the one before it?
    distinct = torch.cat(
        [(c[:, :, 1:] != c[:, :, :-1]).transpose(1, 2).flatten(2).any(-1) for c in online_clips]
    )
    print(f"online-GLC clips: {float(distinct.float().mean()):.0%} of consecutive clip frames differ")

    def update(batch: dict, lam: float) -> None:
        losses = step_losses(policy, batch, cfg, lam, autocast)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        optimizer.step()

    def online(k: int) -> None:
        batch = dict(batches[k % 2])
        b, v = batch["images"].shape[:2]
        batch["gaze"] = glc_gaze(glc, online_clips[k % 2], cfg.policy.grid).view(b, v, -1)
        batch["gaze_valid"] = torch.ones(b, v, dtype=torch.bool)
        update(batch, 0.1)

    no_gaze = [{k: v for k, v in b.items() if k not in ("gaze", "gaze_valid")} for b in batches]
    arms = [
        ("none", lambda k: update(no_gaze[k % 4], 0.0)),
        ("lambda", lambda k: update(batches[k % 4], 0.1)),
    ]
    for block in range(args.blocks):
        for name, fn in arms if block % 2 == 0 else arms[::-1]:  # who goes first alternates
            step[name].append(timed(name, fn, args.steps))
    step["online"].append(timed("online", online, args.online_steps))
    t0, t1, t_online = (float(np.median(step[k])) for k in ("none", "lambda", "online"))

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
        f"step time  --gaze none: {t0 * 1e3:.1f} ms   lambda=0.1: {t1 * 1e3:.1f} ms   "
        f"ratio {t1 / t0:.3f} (target <= 1.05)"
    )
    print(
        f"loader     with gaze: {r_with:.1f} items/s   without: {r_without:.1f} items/s   "
        f"ratio {r_with / r_without:.3f} (target >= 0.95)"
    )
    print(
        f"online GLC ({args.glc}, 8 distinct frames per clip) gaze in the loop: {t_online * 1e3:.1f} ms/step   "
        f"ratio to the sidecar {t_online / t1:.2f}"
    )


if __name__ == "__main__":
    main()
