"""The scene-pool tests' workers, and a parent process for them: `python -m tests.support.pool` starts a
pool of two workers busy with long jobs and prints their pids, so a test can kill this parent and watch
them."""

from __future__ import annotations

import sys
import time


class SleepyWorker:
    """A worker whose jobs take `job["seconds"]` (spawned workers import it: must be top level)."""

    def run(self, job):
        time.sleep(job["seconds"])
        return job

    def close(self):
        pass


class ChattyWorker:
    """Prints on start and per job, as robosuite and LIBERO do on import. Spawned workers import the
    module that defines it, so it lives here, beside nothing heavy, not in a test module (importing
    test_eval in each worker would load torch, lerobot and the simulators first)."""

    def __init__(self, tag: str):
        print(f"{tag}: banner on stdout", flush=True)
        print(f"{tag}: warning on stderr", file=sys.stderr, flush=True)

    def run(self, job):
        print(f"job {job['seed']}", flush=True)
        return {"task": job["task"], "seed": job["seed"]}

    def close(self):
        pass


def main() -> None:
    from gaze_train.sim.pool import ScenePool

    with ScenePool(SleepyWorker, (), 2) as pool:
        print(" ".join(str(p.pid) for p in pool.procs), flush=True)
        list(pool.results([{"task": "a", "seconds": 600}, {"task": "b", "seconds": 600}]))


if __name__ == "__main__":
    main()
