"""Output directories both CLIs write: one writer at a time, and file-system failures as one line.

`exclusive_dir` takes an exclusive, non-blocking `flock` on the directory itself (no lock file to leave
behind; the kernel drops the lock when the process dies, even under `kill -9`), so a second writer is
refused at once instead of racing the first. `output_errors` turns an `OSError` raised while writing
(read-only file system, a file where a directory should be, a full disk) into one line that says what
to do. `gaze_prep.output` (annotate) and `gaze_train.checkpoint` (fit, eval) use both.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from gaze_common.errors import GazeVlaError

HINTS = {
    errno.ENOSPC: "the disk is full; free space and {again}",
    errno.EDQUOT: "the disk quota is exceeded; free space and {again}",
    errno.EFBIG: "the file is larger than this system allows (ulimit -f); {again} with a larger limit",
    errno.EROFS: "the file system is read-only; pass --output to a writable directory",
    errno.EACCES: "no permission to write there; pass --output to a writable directory",
    errno.EPERM: "no permission to write there; pass --output to a writable directory",
    errno.ENOTDIR: "a file stands where a directory is expected; move it or pass another --output",
    errno.EEXIST: "a file stands where a directory is expected; move it or pass another --output",
    errno.ENAMETOOLONG: "a name in the path is longer than the file system allows (255 bytes); pass a "
    "shorter --output",
}
FULL_OR_READ_ONLY = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)
AGAIN = "rerun the same command to resume"


@contextlib.contextmanager
def exclusive_dir(out: Path, busy: GazeVlaError) -> Iterator[None]:
    """Create `out` if needed and hold its lock while the block runs; `busy` is raised when another
    process holds it. Directories created here and still empty at the end are removed again."""
    created = [d for d in (out, *out.parents) if not d.exists()]  # what mkdir makes, deepest first
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise busy from None
        try:
            yield
        finally:
            for d in created:  # refused or failed before anything was written: leave no trace
                if not d.is_dir() or any(d.iterdir()):
                    break
                d.rmdir()
    finally:
        os.close(fd)


def check_output_file(path: Path, flag: str, error: type[GazeVlaError] = GazeVlaError) -> None:
    """An output that is one file (weights, a recording), refused before any work when it names a
    folder (or nothing: an empty path is the current folder)."""
    if not path.name or path.is_dir():
        raise error(f"{flag} {str(path)!r}: names a folder, not the file to write")


@contextlib.contextmanager
def output_errors(
    out: Path, error: type[GazeVlaError] = GazeVlaError, again: str = AGAIN, flag: str = "--output"
) -> Iterator[None]:
    """OSErrors about the output (its path, or a full / read-only file system) -> one `error` line;
    any other OSError (reading an input, a bug) passes through unchanged. `again` says how to carry on
    once the disk has room (annotate: the same command; fit: with --resume); `flag` is the command's
    output option (render and view: --out)."""
    try:
        yield
    except OSError as exc:
        name = exc.filename
        inside = name is not None and Path(os.path.abspath(name)).is_relative_to(os.path.abspath(out))
        if inside or exc.errno in FULL_OR_READ_ONLY:
            raise error(describe_os_error(out, exc, again, flag)) from exc
        raise


def describe_os_error(out: Path, exc: OSError, again: str = AGAIN, flag: str = "--output") -> str:
    where = exc.filename or out
    hint = HINTS.get(exc.errno or 0, "check the output directory").format(again=again)
    hint = hint.replace("--output", flag)
    return f"{out}: cannot write {where} ({exc.strerror or exc}); {hint}"
