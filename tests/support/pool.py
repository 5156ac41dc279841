"""A parent process for the scene-pool tests: `python -m tests.support.pool` starts a pool of two
workers busy with long jobs and prints their pids, so a test can kill this parent and watch them."""

from __future__ import annotations

import time


class SleepyWorker:
    """A worker whose jobs take `job["seconds"]` (spawned workers import it: must be top level)."""

    def run(self, job):
        time.sleep(job["seconds"])
        return job

    def close(self):
        pass


def main() -> None:
    from gaze_train.sim.pool import ScenePool

    with ScenePool(SleepyWorker, (), 2) as pool:
        print(" ".join(str(p.pid) for p in pool.procs), flush=True)
        list(pool.results([{"task": "a", "seconds": 600}, {"task": "b", "seconds": 600}]))


if __name__ == "__main__":
    main()
