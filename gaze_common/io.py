"""Atomic writes: a file appears complete under its final name, or not at all.

Every writer stages to a hidden sibling (`.NAME.tmp-PID`, so that globs such as `step-*` never see it and
two processes never share one) and renames it into place; on any exception (disk full, Ctrl-C) the
staged file is removed, so nothing half-written is left behind.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield the staging path for `path`; when the block ends without error it replaces `path`."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
