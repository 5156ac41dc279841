"""Simulation throughput: env steps/s with 2 cameras at 128 px, one process versus N processes.

    python bench/sim_throughput.py [--task lift] [--steps 100] [--processes 2]

Each process builds its own scene and renderer (offscreen EGL), warms it, waits at a barrier until every
process is ready, and only then starts its clock and steps with zero actions; the N-process figure is
total steps over the wall time of the slowest process (so building one scene never overlaps another's
timed steps). The ratio says how well
vectorised (one process per worker) rollouts and recording scale on this machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def run(task: str, steps: int, size: int, barrier) -> float:
    import numpy as np

    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(SceneSettings(task, size=size))
    env.reset(0)
    for _ in range(3):  # renderer and caches warm
        env.step(np.zeros(7))
    barrier.wait()
    start = time.perf_counter()
    for _ in range(steps):
        env.step(np.zeros(7))
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="lift")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--processes", type=int, default=2)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        with ctx.Pool(1) as pool:
            single = args.steps / pool.apply(run, (args.task, args.steps, args.size, manager.Barrier(1)))
        barrier = manager.Barrier(args.processes)
        with ctx.Pool(args.processes) as pool:
            times = pool.starmap(run, [(args.task, args.steps, args.size, barrier)] * args.processes)
    multi = args.processes * args.steps / max(times)
    print(
        f"{args.task}, 2 cameras at {args.size} px, {os.cpu_count()} CPUs, MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}"
    )
    print(f"1 process:  {single:6.1f} steps/s")
    print(f"{args.processes} processes: {multi:6.1f} steps/s")
    print(f"scaling {args.processes} processes / 1 = {multi / single:.2f}")


if __name__ == "__main__":
    main()
