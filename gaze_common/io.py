"""Atomic writes: a file appears complete under its final name, or not at all.

Every writer stages to a hidden sibling (`.NAME.tmp-PID`, so that globs such as `step-*` never see it and
two processes never share one) and renames it into place; on any exception (disk full, Ctrl-C) the
staged file is removed, so nothing half-written is left behind.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from gaze_common.errors import GazeVlaError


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


def read_jsonl(path: Path) -> list[Any]:
    """The rows of a JSON-lines file that is appended to as work finishes (metrics, journals). Its last
    line may be torn (the process was killed or the disk filled mid-write): that row is dropped, as if
    it had never been written; an unreadable line before the last is damage, refused in one line."""
    lines = path.read_text(errors="replace").splitlines()
    rows = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if number == len(lines):
                break
            raise GazeVlaError(
                f"{path}: line {number} is not JSON (the file was edited or damaged); remove that line"
            )
    return rows


def sha256_file(path: Path) -> str:
    """`sha256:HEX` of a file, read in 1 MiB blocks (checkpoints, calibrations, GLC weights)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return "sha256:" + digest.hexdigest()
