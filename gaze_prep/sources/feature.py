"""Recorded eye-tracking stored in the dataset itself: a per-frame gaze feature.

Some LeRobot datasets carry the operator's gaze as a feature: normalised `(x, y)` in [0, 1] (origin
top-left) per camera and frame, e.g. `observation.gaze` with `2 * C` values laid out
`x_0, y_0, x_1, y_1, ...` for the cameras named by `-o cameras=` (default: every camera of the dataset,
in its order). Each point is drawn as a GLC label (`gaze_prep.sources.labels`), as `fixations` draws
imported tables. A frame whose value is missing (null, NaN) or outside the frame gets a uniform map
and `valid = False`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaze_common.errors import EpisodeError
from gaze_common.lerobot_io import CameraInfo, LeRobotReader, _read_info
from gaze_prep.errors import SourceConfigError
from gaze_prep.sources.base import CameraGaze, EpisodeContext, GazeSource, feature_rows
from gaze_prep.sources.labels import gaussian_label, label_shape


class FeatureSource(GazeSource):
    """GLC-style Gaussian labels around a gaze point recorded as a dataset feature."""

    name = "feature"

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        key: the dataset feature holding normalised (x, y) per camera, e.g. observation.gaze.
        cameras: comma-separated camera keys in the feature's (x, y) order (default: all, dataset order).
        resolution: heatmap size on the frame's shorter side (GLC's label map of its crop: 64).
        kernel: Gaussian kernel size in heatmap pixels (GLC: 19); the Gaussian is cut off outside it.
        sigma: Gaussian sigma in heatmap pixels; 0 derives it from the kernel as OpenCV does.
        """

        key: str = ""
        cameras: str = ""
        resolution: int = 64
        kernel: int = 19
        sigma: float = 0.0

    config: Config

    def __init__(self, config: Config):
        super().__init__(config)
        if not config.key:
            raise SourceConfigError("source 'feature' needs the gaze feature: -o key=observation.gaze")
        self._slot: dict[str, int] = {}

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        features = _read_info(reader.root).get("features", {})
        key = self.config.key
        if key not in features:
            numeric = [k for k, f in features.items() if f.get("dtype") in ("float32", "float64")]
            raise SourceConfigError(
                f"{reader.root}: no feature {key!r} (numeric features: {', '.join(numeric) or 'none'})"
            )
        order = [c for c in self.config.cameras.split(",") if c] or [c.key for c in reader.cameras]
        unknown = set(order) - {c.key for c in reader.cameras}
        if unknown:
            raise SourceConfigError(
                f"-o cameras: {', '.join(sorted(unknown))} not in the dataset "
                f"(cameras: {', '.join(c.key for c in reader.cameras)})"
            )
        width = int(np.prod(features[key].get("shape", [0])))
        if width != 2 * len(order):
            raise SourceConfigError(
                f"feature {key!r} has {width} values per frame; (x, y) for the cameras "
                f"{', '.join(order)} needs {2 * len(order)} (name them with -o cameras=...)"
            )
        self._slot = {camera: i for i, camera in enumerate(order)}

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        n = ctx.episode.length
        h, w = label_shape(camera, self.config.resolution)
        heatmaps = np.ones((n, h, w), np.float32)
        if camera.key not in self._slot:  # the feature has no gaze for this camera
            return CameraGaze(heatmaps, np.zeros(n, bool))
        if self.config.key not in ctx.table.column_names:
            raise EpisodeError(ctx.episode.index, f"the data has no column {self.config.key!r}")
        xy = feature_rows(ctx.table, self.config.key)
        if xy.shape[1] == 0:  # every row null: no gaze in this episode
            xy = np.full((n, 2 * len(self._slot)), np.nan)
        if xy.shape[1] != 2 * len(self._slot):
            raise EpisodeError(
                ctx.episode.index,
                f"feature {self.config.key!r} has {xy.shape[1]} values per frame in the data, "
                f"{2 * len(self._slot)} in meta/info.json; the data file disagrees with its metadata",
            )
        x, y = xy[:, 2 * self._slot[camera.key]], xy[:, 2 * self._slot[camera.key] + 1]
        valid = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= 1) & (y >= 0) & (y <= 1)
        for t in np.flatnonzero(valid):
            heatmaps[t] = gaussian_label((h, w), x[t] * w, y[t] * h, self.config.kernel, self.config.sigma)
        return CameraGaze(heatmaps, valid)
