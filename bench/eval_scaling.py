"""LIBERO evaluation throughput with N worker processes against one, measured in one run.

    python bench/eval_scaling.py [--run RUN] [--tasks libero_spatial:0,libero_spatial:1] [--episodes 2]
                                 [--workers 2] [--max-steps 60] [--size 64]

Every leg runs the same (task, init state) episodes end to end, as `gaze-train eval` does: worker
start, policy load, scene builds, rollouts with two rendered cameras; its clock starts just before
`evaluate` and stops when it returns (workers closed). Without --run the scripted expert acts (cameras
still rendered, as a policy needs them). The legs run in the order 1, N, N, 1 worker(s) and each arm
is the sum of its two legs, so what warms up over the run (file caches, imports in this process) and
slow drifts of the machine's load favour neither arm. Prints episodes per minute of each arm and the
ratio N-worker / 1-worker (ideal: N; the target is at least 0.8 N on N free cores). Other processes on
the machine lower the ratio: the load average before and after is printed next to it.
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
    from gaze_train.evaluation.run import evaluate
    from gaze_train.evaluation.settings import EvalSettings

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
    return time.perf_counter() - start, result.overall.episodes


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
    load_before = os.getloadavg()[0]
    seconds = {1: 0.0, args.workers: 0.0}
    episodes = {1: 0, args.workers: 0}
    with tempfile.TemporaryDirectory() as videos:
        for workers in (1, args.workers, args.workers, 1):
            took, n = leg(args, workers, videos)
            print(f"  leg with {workers} worker(s): {n} episodes in {took:.1f} s", flush=True)
            seconds[workers] += took
            episodes[workers] += n
    load_after = os.getloadavg()[0]
    one, many = (episodes[w] / seconds[w] * 60 for w in (1, args.workers))
    per_leg = episodes[1] // 2
    print(
        f"{per_leg} episodes per leg ({args.tasks}, {args.episodes} per task, {args.max_steps} steps, {args.size} px)"
    )
    print(f"1 worker:  {seconds[1]:7.1f} s for {episodes[1]} episodes  {one:6.2f} episodes/min")
    print(
        f"{args.workers} workers: {seconds[args.workers]:7.1f} s for {episodes[args.workers]} episodes  "
        f"{many:6.2f} episodes/min"
    )
    print(
        f"throughput ratio {args.workers} / 1 workers: {many / one:.2f} (ideal {args.workers}); "
        f"load average {load_before:.1f} before, {load_after:.1f} after, on {os.cpu_count()} cores"
    )


if __name__ == "__main__":
    main()
