"""Scripted-expert success rate per task (physics only, no rendering: images do not change the physics).

    python bench/expert_success.py [--episodes 20] [--tasks lift,stack,libero_spatial,libero_object]

Seeds 0 .. episodes-1, the same seeds `gaze-train sim record --seed 0` tries first. For pickplace the
seed also picks the object (milk, bread, cereal, can in turn). LIBERO scenes are sampled from the
task's placement regions, as recording does (`--scenes benchmark`: the benchmark's init states instead).
`libero_spatial` / `libero_object` alone mean the suite's ten tasks.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.experts import run_expert
    from gaze_train.sim.meta import SceneSource
    from gaze_train.sim.scenes import make_env

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--tasks", default="lift,stack,pick,pickplace,libero_spatial,libero_object")
    parser.add_argument("--scenes", choices=["sampled", "benchmark"], default="sampled")
    args = parser.parse_args()
    tasks = [
        t
        for name in args.tasks.split(",")
        for t in (
            [f"{name}:{i}" for i in range(10)] if name in ("libero_spatial", "libero_object") else [name]
        )
    ]
    print(f"{'task':18s} {'success':>9s} {'mean steps (successes)':>24s} {'seconds':>8s}")
    total = wins_all = 0
    for task in tasks:
        env = make_env(SceneSettings(task, render=False, scenes=SceneSource(args.scenes)))
        start = time.perf_counter()
        results = [run_expert(env, seed) for seed in range(args.episodes)]
        wins = [steps for ok, steps in results if ok]
        mean = sum(wins) / len(wins) if wins else float("nan")
        print(
            f"{task:18s} {len(wins):4d}/{args.episodes:<4d} {mean:24.1f} {time.perf_counter() - start:8.1f}",
            flush=True,
        )
        total, wins_all = total + args.episodes, wins_all + len(wins)
        env.close()
    print(f"{'all':18s} {wins_all:4d}/{total:<4d}")


if __name__ == "__main__":
    main()
