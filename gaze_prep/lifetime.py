"""Worker processes die with the annotate process that started them.

datatrove's local pool spawns workers (and forks a manager process) that would outlive a main process
killed with `kill -9` alone: orphans that keep staging episodes and then wait forever on a queue that
is gone. On Linux every child asks the kernel for SIGKILL when its parent dies (PR_SET_PDEATHSIG), and
exits at once if the parent is already gone. A rerun then resumes from the staged episodes as usual.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PARENT_ENV = "GAZE_PREP_MAIN_PID"
PR_SET_PDEATHSIG = 1
_hooked = False


def mark_main_process() -> None:
    """Called by the main process before it starts workers: children learn its pid from the environment
    (spawned workers) or from the after-fork hook (forked helpers such as datatrove's manager)."""
    global _hooked
    os.environ[PARENT_ENV] = str(os.getpid())
    if not _hooked:
        import multiprocess.util

        multiprocess.util.register_after_fork(mark_main_process, lambda _: die_with_parent())
        _hooked = True


def die_with_parent() -> None:
    """In a direct child of the main process: be killed when it dies. A no-op anywhere else (the main
    process itself, or a process that some worker started)."""
    main = os.environ.get(PARENT_ENV)
    if not main or not sys.platform.startswith("linux"):
        return
    import multiprocess

    parent = multiprocess.parent_process()
    if parent is None or parent.pid != int(main):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != int(main):  # the parent died before the request took effect
        os._exit(1)
