"""Range checks of the annotate settings, run before the dataset is read and before anything is written.

A value out of range used to surface as a crash inside a worker (after `.work/` was created, which then
blocked the corrected rerun) or as a sidecar of all-invalid rows; here it is one line naming the flag.
The bounds and choices are declared on the settings' fields (`gaze_prep.settings`) and checked by
`gaze_common.settings_cli.check`, as `gaze-train`'s are; source options are checked by each source's
`limits` (gaze_prep/sources/base.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from gaze_common import settings_cli
from gaze_prep.errors import GazePrepError
from gaze_prep.settings import AnnotateRun, AnnotateSettings

if TYPE_CHECKING:
    from gaze_common.lerobot_io import LeRobotReader


def check_settings(settings: AnnotateSettings) -> None:
    """Bounds of --patch-grid, --window, --sigma and --heatmap-size, and every choice."""
    settings_cli.check(settings, GazePrepError)


def check_workers(workers: int) -> None:
    settings_cli.check(AnnotateRun(workers=workers), GazePrepError)


def check_grid_fits(grid: int, reader: LeRobotReader, cameras: list[str]) -> None:
    """A token must see at least one pixel of every annotated camera."""
    for key in cameras:
        cam = reader.camera(key)
        if grid > min(cam.height, cam.width):
            raise GazePrepError(
                f"--patch-grid {grid}: camera {key} is {cam.width}x{cam.height}; the grid can be at most "
                f"{min(cam.height, cam.width)} tokens per side"
            )
