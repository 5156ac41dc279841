"""LIBERO evaluation throughput with N worker processes against one, measured in one run.

    python bench/eval_scaling.py [--run RUN] [--tasks libero_spatial:0,libero_spatial:1] [--episodes 2]
                                 [--workers 2] [--max-steps 60] [--size 64]

Both legs run the same (task, init state) episodes end to end, as `gaze-train eval` does: worker start,
policy load, scene builds, rollouts with two rendered cameras. Without --run the scripted expert acts
(cameras still rendered, as a policy needs them). Prints episodes per minute of each leg and the ratio
N-worker / 1-worker (ideal: N; the target is at least 0.8 N on N free cores). Other processes on the
machine lower the ratio: the load average is printed next to it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def leg(args, workers: int, videos: str) -> tuple[float, int]:
    from gaze_train.evaluate import EvalSettings, evaluate

    s = EvalSettings(
        suite=args.tasks,
        policy="checkpoint" if args.run else "scripted",
        checkpoint=args.run,
        tasks=args.tasks.split(","),
        episodes_per_task=args.episodes,
        workers=workers,
        size=args.size,
        max_steps=args.max_steps,
        video_dir=None if args.run else videos,  # the scripted expert renders only when videos are on
        videos_per_task=0,
    )
    start = time.perf_counter()
    result = evaluate(s, progress=False)
    return time.perf_counter() - start, result["overall"]["episodes"]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", default=None, help="a gaze-train run directory (default: scripted expert)")
    parser.add_argument("--tasks", default="libero_spatial:0,libero_spatial:1")
    parser.add_argument("--episodes", type=int, default=2, help="init states per task")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=60)
    parser.add_argument("--size", type=int, default=64)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as videos:
        one, n = leg(args, 1, videos)
        many, _ = leg(args, args.workers, videos)
    load = os.getloadavg()[0]
    print(f"{n} episodes ({args.tasks}, {args.episodes} per task, {args.max_steps} steps, {args.size} px)")
    print(f"1 worker:  {one:7.1f} s  {60 * n / one:6.2f} episodes/min")
    print(f"{args.workers} workers: {many:7.1f} s  {60 * n / many:6.2f} episodes/min")
    print(
        f"throughput ratio {args.workers} / 1 workers: {one / many:.2f} (ideal {args.workers}); "
        f"load average {load:.1f} on {os.cpu_count()} cores"
    )


if __name__ == "__main__":
    main()
