"""The sidecar output directory: one writer at a time, and file-system failures as one line.

`output_lock` takes an exclusive, non-blocking `flock` on the output directory itself (no lock file to
leave behind; the kernel drops the lock when the process dies, even under `kill -9`). A second annotate
on the same output is refused at once instead of racing the first one for `.work/`.
`output_errors` turns an `OSError` raised while writing (read-only file system, a file where a directory
should be, a full disk) into a one-line `OutputError` that says what to do.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from gaze_prep.errors import GazePrepError


class OutputError(GazePrepError):
    """The sidecar cannot be written where it was asked to go."""


@contextlib.contextmanager
def output_lock(out: Path) -> Iterator[None]:
    created = [d for d in (out, *out.parents) if not d.exists()]  # what mkdir makes, deepest first
    with output_errors(out):
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputError(
                f"{out}: another gaze-prep annotate is writing this sidecar; wait for it to finish "
                "(then rerun to check it is complete) or choose another --output"
            )
        try:
            yield
        finally:
            for d in created:  # refused or failed before anything was written: leave no trace
                if not d.is_dir() or any(d.iterdir()):
                    break
                d.rmdir()
    finally:
        os.close(fd)


HINTS = {
    errno.ENOSPC: "the disk is full; free space and rerun the same command to resume",
    errno.EDQUOT: "the disk quota is exceeded; free space and rerun the same command to resume",
    errno.EROFS: "the file system is read-only; pass --output to a writable directory",
    errno.EACCES: "no permission to write there; pass --output to a writable directory",
    errno.EPERM: "no permission to write there; pass --output to a writable directory",
    errno.ENOTDIR: "a file stands where a directory is expected; move it or pass another --output",
    errno.EEXIST: "a file stands where a directory is expected; move it or pass another --output",
}


FULL_OR_READ_ONLY = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


@contextlib.contextmanager
def output_errors(out: Path) -> Iterator[None]:
    """OSErrors about the output (its path, or a full / read-only file system) -> one line; any other
    OSError (reading an input, a bug) passes through unchanged."""
    try:
        yield
    except OSError as exc:
        name = exc.filename
        inside = name is not None and Path(os.path.abspath(name)).is_relative_to(os.path.abspath(out))
        if inside or exc.errno in FULL_OR_READ_ONLY:
            raise OutputError(describe_os_error(out, exc)) from exc
        raise


def describe_os_error(out: Path, exc: OSError) -> str:
    where = exc.filename or out
    hint = HINTS.get(exc.errno or 0, "check the output directory")
    return f"{out}: cannot write {where} ({exc.strerror or exc}); {hint}"
