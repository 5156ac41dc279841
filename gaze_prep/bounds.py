"""Range checks of the annotate settings, run before the dataset is read and before anything is written.

A value out of range used to surface as a crash inside a worker (after `.work/` was created, which then
blocked the corrected rerun) or as a sidecar of all-invalid rows; here it is one line naming the flag.
Source options are checked by each source's `limits` (gaze_prep/sources/base.py).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from gaze_prep.errors import GazePrepError

if TYPE_CHECKING:
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_prep.settings import AnnotateSettings

MAX_HEATMAP_SIZE = 1024  # float16 [frames, cameras, S, S]: 2 MB per frame and camera at this size


def check_settings(settings: AnnotateSettings) -> None:
    """Bounds of --patch-grid, --window, --sigma and --heatmap-size."""
    if settings.grid < 1:
        raise GazePrepError(f"--patch-grid {settings.grid}: must be >= 1")
    if settings.window < 0:
        raise GazePrepError(f"--window {settings.window}: must be >= 0 (0 = no temporal window)")
    if not math.isfinite(settings.sigma) or settings.sigma <= 0:
        raise GazePrepError(f"--sigma {settings.sigma}: must be > 0 (frames)")
    if not 0 <= settings.heatmap_size <= MAX_HEATMAP_SIZE:
        raise GazePrepError(
            f"--heatmap-size {settings.heatmap_size}: must be 0 (not stored) .. {MAX_HEATMAP_SIZE}"
        )


def check_workers(workers: int) -> None:
    if workers < 1:
        raise GazePrepError(f"--workers {workers}: must be >= 1")


def check_grid_fits(grid: int, reader: LeRobotReader, cameras: list[str]) -> None:
    """A token must see at least one pixel of every annotated camera."""
    for key in cameras:
        cam = reader.camera(key)
        if grid > min(cam.height, cam.width):
            raise GazePrepError(
                f"--patch-grid {grid}: camera {key} is {cam.width}x{cam.height}; the grid can be at most "
                f"{min(cam.height, cam.width)} tokens per side"
            )
