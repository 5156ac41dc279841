"""Readable terminal output for the simulation commands: one progress bar per stage, and the chatter of
lower libraries (SVT-AV1's `Svt[info]` banners, FFmpeg's `[mp4 @ ...]` lines, Hugging Face datasets'
per-episode `Map` bars) sent to a log file instead.

The encoders write to file descriptor 2 from C, below Python's `sys.stderr`, so `native_output_to`
points that descriptor at the log while it is active; rich's bars write to stdout and keep drawing.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path


def silence_library_bars() -> None:
    """Hugging Face datasets draws a `Map` bar per saved episode; lerobot calls it once per episode."""
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    try:
        import datasets

        datasets.disable_progress_bars()
    except ImportError:  # pragma: no cover - lerobot always brings datasets
        pass
    try:
        import av.logging

        av.logging.set_level(av.logging.ERROR)  # FFmpeg's per-file info lines
    except ImportError:  # pragma: no cover
        pass


@contextlib.contextmanager
def native_output_to(log: Path | None) -> Iterator[None]:
    """Send what C libraries write to stderr into `log` (appended) while the block runs."""
    if log is None:
        yield
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(log, "ab") as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def all_output_to(log: str) -> None:
    """Point this process's stdout and stderr (Python's and C's alike: descriptors 1 and 2) at `log`
    for good; for worker processes, whose results travel through queues."""
    sink = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(sink, 1)
    os.dup2(sink, 2)
    os.close(sink)


def rate_text(done: int, seconds: float) -> str:
    """Episodes per minute so far (the bar's own speed estimate is per second and jumpy at this scale)."""
    return f"{60 * done / seconds:.1f} ep/min" if done and seconds > 0 else "- ep/min"
