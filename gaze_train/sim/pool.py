"""Worker processes that keep their scenes: `sim record` and `eval` hand jobs ({"task", ...}) to spawned
processes, each holding one scene per task it has run (a LIBERO scene takes 5-60 s to build).

A worker gets the next job of the task it already holds and moves to another task only when its own
has none left (to the task with the most jobs left per worker on it), so with T tasks and N workers
scenes are built about T times rather than T x N. A worker is closed by the pool (its renderers freed
while EGL is still up), never left to interpreter exit.

Given a `log`, a worker points its stdout and stderr there before it imports anything, so the banners
that robosuite and LIBERO print on import (once per worker) do not break the parent's progress bar.
Workers report results and errors through the queues, never through their output.
"""

from __future__ import annotations

import multiprocessing as mp
import queue
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from gaze_common.process import exit_with_parent, normal_scheduling
from gaze_train.errors import RunError


class TaskScheduler:
    """Which job a free worker runs next (see the module docstring)."""

    def __init__(self, jobs: list[dict[str, Any]], holding: dict[int, str | None] | None = None):
        self.left: dict[str, list[dict[str, Any]]] = {}
        for job in jobs:
            self.left.setdefault(job["task"], []).append(job)
        self.holding = holding if holding is not None else {}

    def next(self, wid: int) -> dict[str, Any] | None:
        task = self.holding.get(wid)
        if not (task and self.left.get(task)):
            candidates = [t for t, j in self.left.items() if j]
            if not candidates:
                return None

            def share(t: str) -> float:
                on_it = sum(1 for w, h in self.holding.items() if h == t and w != wid)
                return len(self.left[t]) / (1 + on_it)

            task = max(candidates, key=share)  # ties: the first task in job order
            self.holding[wid] = task
        return self.left[task].pop(0)


def _serve(factory: Callable, args: tuple, wid: int, inbox: Any, outbox: Any, log: str | None) -> None:
    """A worker process: `factory(*args)` once (an object with run(job) and close()), then jobs until None."""
    from gaze_train.sim.quiet import all_output_to, silence_library_bars

    if log is not None:
        all_output_to(log)

    exit_with_parent()  # a parent killed by a signal runs no exit handler to stop us
    silence_library_bars()
    try:
        worker = factory(*args)
    except BaseException as e:  # e.g. a checkpoint that does not load: one line back to the parent
        outbox.put(("error", wid, f"worker start: {e}"))
        return
    outbox.put(("ready", wid, None))
    try:
        while (item := inbox.get()) is not None:
            index, job = item
            try:
                outbox.put(("done", wid, (index, worker.run(job))))
            except BaseException as e:
                outbox.put(("error", wid, f"{job['task']} seed {job.get('seed')}: {e}"))
                return
    finally:
        worker.close()


class ScenePool:
    """N spawned workers built by `factory(*args)`; `run(jobs, done)` may be called several times and
    workers keep their scenes between calls; their output goes to `log` when one is given. Use as a
    context manager."""

    def __init__(self, factory: Callable, args: tuple, workers: int, log: Path | None = None):
        normal_scheduling()  # workers inherit the caller's scheduler (gaze_common.process)
        ctx = mp.get_context("spawn")
        if log is not None:
            log.parent.mkdir(parents=True, exist_ok=True)
        self.outbox = ctx.Queue()
        self.inboxes = [ctx.Queue() for _ in range(workers)]
        self.procs = [
            ctx.Process(
                target=_serve,
                args=(factory, args, i, self.inboxes[i], self.outbox, None if log is None else str(log)),
                daemon=True,
            )
            for i in range(workers)
        ]
        for proc in self.procs:
            proc.start()
        self.log = log
        self.idle: set[int] = set()
        self.holding: dict[int, str | None] = {}
        self.clean = False

    def _message(self) -> tuple[str, int, Any]:
        while True:
            try:
                return self.outbox.get(timeout=5)
            except queue.Empty:
                dead = [i for i, p in enumerate(self.procs) if p.exitcode not in (0, None)]
                if dead:
                    where = f"; its output is in {self.log}" if self.log is not None else ""
                    raise RunError(
                        f"worker {dead[0]} died (exit code {self.procs[dead[0]].exitcode}){where}"
                    ) from None

    def results(self, jobs: list[dict[str, Any]]) -> Iterator[tuple[int, dict[str, Any]]]:
        """Run `jobs`; yield (job index, result) as each finishes."""
        order = {id(job): i for i, job in enumerate(jobs)}
        scheduler, busy = TaskScheduler(jobs, self.holding), 0

        def hand_out(wid: int) -> None:
            nonlocal busy
            job = scheduler.next(wid)
            if job is None:
                self.idle.add(wid)
            else:
                self.inboxes[wid].put((order[id(job)], job))
                busy += 1

        for wid in sorted(self.idle):
            self.idle.discard(wid)
            hand_out(wid)
        while busy or any(scheduler.left.values()):
            kind, wid, payload = self._message()
            if kind == "error":
                raise RunError(f"worker {wid}: {payload}")
            if kind == "done":
                busy -= 1
                yield payload
            hand_out(wid)

    def run(self, jobs: list[dict[str, Any]], done: Callable[[dict[str, Any]], None]) -> None:
        for _, result in self.results(jobs):
            done(result)

    def in_order(self, jobs: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        """Yield the results in job order, each as soon as it and all before it are done, so what is
        written from them does not depend on the number of workers."""
        waiting: dict[int, dict[str, Any]] = {}
        next_index = 0
        for index, result in self.results(jobs):
            waiting[index] = result
            while next_index in waiting:
                yield waiting.pop(next_index)
                next_index += 1

    def __enter__(self) -> ScenePool:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        for inbox in self.inboxes:  # idle workers stop at once; busy ones are not waited for on errors
            inbox.put(None)
        for proc in self.procs:
            proc.join(timeout=60 if exc_type is None else 1)
            if proc.is_alive():
                proc.terminate()
                proc.join()
