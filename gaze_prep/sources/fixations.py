"""Imported human eye-tracking: fixation points -> per-frame Gaussian heatmaps.

The table (CSV or Parquet) has one row per fixation sample with the columns
`episode_index, frame_index | timestamp, camera, x, y`. `timestamp` is seconds from the episode's start
and is rounded to the nearest frame; `x, y` are pixels of that camera's frame (origin top-left) or
normalised to [0, 1]. Heatmaps follow GLC's labels (`gaze_prep.sources.labels`): a Gaussian of kernel 19
(sigma from OpenCV's rule, 3.2) at GLC's label scale, 64 pixels on the frame's shorter side, the pixel of
GLC's 64 x 64 map of its centre crop. Several samples in one frame add up.
Frames with no sample get a uniform map and `valid = False`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from gaze_prep.errors import SourceConfigError
from gaze_prep.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.sources.base import CameraGaze, EpisodeContext, GazeSource, sha256_file
from gaze_prep.sources.labels import gaussian_label, label_shape


class FixationsSource(GazeSource):
    """Gaussian heatmaps around recorded fixations."""

    name = "fixations"

    @dataclass
    class Config:
        """Args:
        file: the fixation table (.csv or .parquet).
        units: `pixels`, `normalized`, or `auto` (normalised when every x and y lies in [0, 1]).
        resolution: heatmap size on the frame's shorter side (GLC's label map of its crop: 64).
        kernel: Gaussian kernel size in heatmap pixels (GLC: 19); the Gaussian is cut off outside it.
        sigma: Gaussian sigma in heatmap pixels; 0 derives it from the kernel as OpenCV does.
        """

        file: Path | None = None
        units: str = "auto"
        resolution: int = 64
        kernel: int = 19
        sigma: float = 0.0

    def __init__(self, config: Config):
        super().__init__(config)
        if config.file is None:
            raise SourceConfigError("source 'fixations' needs the fixation table: --fixations FILE")
        if config.units not in ("auto", "pixels", "normalized"):
            raise SourceConfigError(f"--option units={config.units}: use pixels, normalized or auto")
        self._by_episode: dict[tuple[int, str], pa.Table] = {}

    def input_digests(self) -> dict[str, str]:
        return {"file": sha256_file(Path(self.config.file))}

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        table = _read_table(Path(self.config.file))
        path = self.config.file
        time_column = "frame_index" if "frame_index" in table.column_names else "timestamp"
        missing = {"episode_index", "camera", "x", "y", time_column} - set(table.column_names)
        if missing:
            raise SourceConfigError(
                f"{path}: missing column(s) {', '.join(sorted(missing))} (need episode_index, "
                "frame_index or timestamp, camera, x, y)"
            )
        unknown = set(table["camera"].to_pylist()) - {c.key for c in reader.cameras}
        if unknown:
            raise SourceConfigError(
                f"{path}: camera(s) {', '.join(sorted(map(str, unknown)))} are not in the "
                f"dataset (cameras: {', '.join(c.key for c in reader.cameras)})"
            )
        x = table["x"].to_numpy().astype(np.float64)
        y = table["y"].to_numpy().astype(np.float64)
        normalized = self.config.units == "normalized" or (
            self.config.units == "auto"
            and x.size > 0
            and x.min() >= 0
            and x.max() <= 1
            and y.min() >= 0
            and y.max() <= 1
        )
        if time_column == "timestamp":
            frame = np.rint(table["timestamp"].to_numpy().astype(np.float64) * reader.fps).astype(np.int64)
        else:
            frame = table["frame_index"].to_numpy().astype(np.int64)
        if not normalized:  # pixels -> [0, 1] with each camera's own frame size
            sizes = {c.key: (c.width, c.height) for c in reader.cameras}
            cams = table["camera"].to_pylist()
            x = x / np.array([sizes[c][0] for c in cams])
            y = y / np.array([sizes[c][1] for c in cams])
        self.normalized_input = normalized
        samples = pa.table(
            {
                "episode_index": table["episode_index"].cast(pa.int64()),
                "camera": table["camera"],
                "frame": frame,
                "x": x,
                "y": y,
            }
        )
        for (ep, cam), group in _group(samples):
            self._by_episode[(ep, cam)] = group

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        n = ctx.episode.length
        h, w = label_shape(camera, self.config.resolution)
        heatmaps = np.zeros((n, h, w), np.float32)
        samples = self._by_episode.get((ctx.episode.index, camera.key))
        if samples is not None:
            frames = samples["frame"].to_numpy()
            xs = samples["x"].to_numpy() * w
            ys = samples["y"].to_numpy() * h
            inside = (frames >= 0) & (frames < n) & (xs >= 0) & (xs <= w) & (ys >= 0) & (ys <= h)
            for t, cx, cy in zip(frames[inside], xs[inside], ys[inside], strict=True):
                heatmaps[t] += gaussian_label((h, w), cx, cy, self.config.kernel, self.config.sigma)
        valid = heatmaps.reshape(n, -1).sum(axis=1) > 0
        heatmaps[~valid] = 1.0
        return CameraGaze(heatmaps, valid)


def _read_table(path: Path) -> pa.Table:
    if not path.is_file():
        raise SourceConfigError(f"{path}: fixation table not found")
    try:
        if path.suffix.lower() == ".parquet":
            return pq.read_table(path)
        return pacsv.read_csv(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise SourceConfigError(f"{path}: cannot read the fixation table ({exc})")


def _group(samples: pa.Table):
    keys = samples.group_by(["episode_index", "camera"]).aggregate([]).to_pylist()
    for key in keys:
        mask = pc.and_(
            pc.equal(samples["episode_index"], key["episode_index"]),
            pc.equal(samples["camera"], key["camera"]),
        )
        yield (int(key["episode_index"]), str(key["camera"])), samples.filter(mask)
