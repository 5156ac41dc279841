"""Reading and checking a fixation table before any heatmap is drawn.

Every row is checked; rows that cannot be placed are dropped and counted by reason (`notes`, printed
with the plan), never guessed at:
- x or y missing, non-numeric or not finite;
- an episode the dataset does not have, or a frame outside its episode;
- a point outside the frame (after the units are resolved).
`units=auto` decides pixels vs normalised on the rows with finite coordinates only, so one NaN row no
longer turns a normalised table into pixels, and off-frame rows count for neither (`_looks_normalized`).
A table with no usable row is refused.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.errors import SourceConfigError

NEEDED = "episode_index, frame_index or timestamp, camera, x, y"


@dataclass
class FixationTable:
    samples: pa.Table  # episode_index, camera, frame, x, y (x, y normalised to [0, 1])
    normalized_input: bool
    dropped: dict[str, int] = field(default_factory=dict)  # reason -> rows
    total: int = 0
    units: str = "auto"

    def notes(self) -> list[str]:
        read = "normalized" if self.normalized_input else "pixels"
        units = f"x/y read as {read}" + (" (units=auto)" if self.units == "auto" else "")
        if not self.dropped:
            return [f"fixations: all {self.total} rows used, {units}"]
        reasons = ", ".join(f"{n} {why}" for why, n in self.dropped.items())
        kept = self.samples.num_rows
        return [f"fixations: {kept} of {self.total} rows used, {units}; dropped {reasons}"]


def read_table(path: Path) -> pa.Table:
    if not path.is_file():
        raise SourceConfigError(f"{path}: fixation table not found")
    try:
        if path.suffix.lower() == ".parquet":
            return pq.read_table(path)
        return pacsv.read_csv(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise SourceConfigError(f"{path}: cannot read the fixation table ({exc})")


def load_fixations(path: Path, reader: LeRobotReader, units: str) -> FixationTable:
    table = read_table(path)
    time_column = "frame_index" if "frame_index" in table.column_names else "timestamp"
    missing = {"episode_index", "camera", "x", "y", time_column} - set(table.column_names)
    if missing:
        raise SourceConfigError(f"{path}: missing column(s) {', '.join(sorted(missing))} (need {NEEDED})")
    if table.num_rows == 0:
        raise SourceConfigError(f"{path}: the fixation table has no rows")
    cams = [str(c) if c is not None else None for c in table["camera"].to_pylist()]
    unknown = set(cams) - {c.key for c in reader.cameras}
    if unknown:
        raise SourceConfigError(
            f"{path}: camera(s) {', '.join(sorted(map(str, unknown)))} are not in the "
            f"dataset (cameras: {', '.join(c.key for c in reader.cameras)})"
        )
    cameras = cast(list[str], cams)  # None would be in `unknown`: every row names a known camera
    x, y = _numbers(table["x"]), _numbers(table["y"])
    episode, when = _numbers(table["episode_index"]), _numbers(table[time_column])
    dropped: dict[str, int] = {}

    def drop(mask: np.ndarray, why: str) -> None:
        n = int((mask & keep).sum())
        if n:
            dropped[why] = n
        keep[mask] = False

    keep = np.ones(table.num_rows, bool)
    drop(~(np.isfinite(x) & np.isfinite(y)), "with missing or non-numeric x/y")
    drop(~np.isfinite(episode) | (episode != np.round(episode)), "with a bad episode_index")
    lengths = {ep.index: ep.length for ep in reader.episodes}
    ep_int = np.where(keep, episode, -1).astype(np.int64)
    drop(~np.isin(ep_int, list(lengths)), "of episodes the dataset does not have")
    if time_column == "timestamp":
        frame = np.rint(np.where(np.isfinite(when), when, -1) * reader.fps)
    else:
        frame = np.where(np.isfinite(when) & (when == np.round(when)), when, -1)
    frame = frame.astype(np.int64)
    length = np.array([lengths.get(int(e), 0) for e in ep_int])
    drop((frame < 0) | (frame >= length), f"with a {time_column} outside the episode")
    normalized = units == "normalized" or (units == "auto" and _looks_normalized(x, y, keep))
    if not normalized:  # pixels -> [0, 1] with each camera's own frame size
        sizes = {c.key: (c.width, c.height) for c in reader.cameras}
        x = x / np.array([sizes[c][0] for c in cameras])
        y = y / np.array([sizes[c][1] for c in cameras])
    with np.errstate(invalid="ignore"):
        drop(~((x >= 0) & (x <= 1) & (y >= 0) & (y <= 1)), "outside the frame")
    if not keep.any():
        reasons = ", ".join(f"{n} {why}" for why, n in dropped.items())
        raise SourceConfigError(f"{path}: no usable fixation in {table.num_rows} rows ({reasons})")
    idx = np.flatnonzero(keep)
    samples = pa.table(
        {
            "episode_index": ep_int[idx],
            "camera": pa.array([cams[i] for i in idx], pa.string()),
            "frame": frame[idx],
            "x": x[idx],
            "y": y[idx],
        }
    )
    return FixationTable(samples, bool(normalized), dropped, table.num_rows, units)


PIXEL_EVIDENCE = 2.0  # a coordinate beyond twice the frame, read as normalised, is a pixel


def _looks_normalized(x: np.ndarray, y: np.ndarray, keep: np.ndarray) -> bool:
    """units=auto: normalised unless more placeable rows look like pixels than lie in [0, 1]^2.

    Only rows that are evidence count. A row in the unit square is evidence for normalised (a pixel
    table has almost no point inside its top-left pixel); a row beyond 2 is evidence for pixels (no
    tracker reports gaze a whole frame off screen). Off-frame rows of a normalised table (negative, or
    a little past 1) are neither: they are invalid rows, and must not turn the table into pixels."""
    with np.errstate(invalid="ignore"):
        unit_square = keep & (x >= 0) & (x <= 1) & (y >= 0) & (y <= 1)
        pixels = keep & (x >= 0) & (y >= 0) & ((x > PIXEL_EVIDENCE) | (y > PIXEL_EVIDENCE))
    return bool(unit_square.sum() >= pixels.sum())


def _numbers(column: pa.ChunkedArray) -> np.ndarray:
    """float64 values, NaN where a cell is null or not a number (a CSV column of text is parsed)."""
    if pa.types.is_integer(column.type) or pa.types.is_floating(column.type):
        return pc.cast(column, pa.float64()).to_numpy(zero_copy_only=False).astype(np.float64)
    out = np.full(len(column), np.nan)
    for i, value in enumerate(column.to_pylist()):
        with contextlib.suppress(TypeError, ValueError):
            out[i] = float(value)
    return out


def group_samples(samples: pa.Table) -> Iterator[tuple[tuple[int, str], pa.Table]]:
    keys = samples.group_by(["episode_index", "camera"]).aggregate([]).to_pylist()
    for key in keys:
        mask = pc.and_(
            pc.equal(samples["episode_index"], key["episode_index"]),
            pc.equal(samples["camera"], key["camera"]),
        )
        yield (int(key["episode_index"]), str(key["camera"])), samples.filter(mask)
