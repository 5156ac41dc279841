"""Spawned worker processes end with the process that started them.

A parent killed by a signal (`kill -9`, the OOM killer) runs no exit handlers, so its spawned workers
would live on: the scene-pool workers of `eval` finished their episode and then waited on the queue for
ever, each holding a scene and a core, and `fit`'s DataLoader workers kept their decoded frames in RAM.
A worker watches its parent's sentinel from a daemon thread and exits as soon as the parent is gone.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from multiprocessing.connection import wait


def exit_with_parent() -> None:
    """In a spawned worker: end this process as soon as its parent process is gone."""
    parent = mp.parent_process()
    if parent is None:  # the main process itself: nothing to watch
        return

    def watch() -> None:
        wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def normal_scheduling() -> None:
    """Put the calling thread back under the normal time-sharing scheduler.

    The AV1 encoder lerobot writes videos with (libsvtav1) switches the thread that calls it to
    SCHED_FIFO priority 99 when the process runs as root. Every process started from that thread
    inherits it, and two real-time processes that wait on each other by polling never yield the cores
    to the one they wait for: on 2 cores a 2-worker job then stalls for ever. Call this after encoding.
    """
    if hasattr(os, "sched_getscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def loader_worker_init(worker_id: int) -> None:
    """`DataLoader(worker_init_fn=...)`: the loader's workers end with the training process."""
    exit_with_parent()
