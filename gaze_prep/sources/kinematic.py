"""Kinematic gaze: where a person would look, from the robot's own motion. No network, no weights.

Eye-hand coordination studies of manipulation find that people fixate the grasp site before the hand
arrives, then the place site before release. So the gaze target at time t is the end-effector position
at the *next* grasp or release event (or at t + lookahead when no event follows); with object positions
recorded, a grasp target snaps to the object nearest the hand at the grasp. The 3-D target is projected
into each camera with its calibration (see data_specs/calibration.md) and drawn as a Gaussian; a target
behind the camera or outside the frame gives a uniform map with `valid = false`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from gaze_common.camera import pose_matrix
from gaze_common.errors import EpisodeError
from gaze_common.io import sha256_file
from gaze_common.lerobot_io import CameraInfo, LeRobotReader
from gaze_prep.errors import SourceConfigError
from gaze_prep.sources.base import (
    AT_LEAST_ONE,
    NON_NEGATIVE,
    POSITIVE,
    CameraGaze,
    EpisodeContext,
    GazeSource,
    aspect_shape,
    feature_rows,
)


@dataclass(frozen=True)
class FeatureKey:
    """`-o eef=KEY` and its kin: a feature, or a slice of a vector feature (`observation.state[0:3]`,
    `observation.state[6]`, `observation.state[7:]`; public LIBERO datasets keep eef pose and gripper
    inside the state). Indices count from 0; `stop` None is the feature's end."""

    name: str
    start: int = 0
    stop: int | None = None

    @classmethod
    def parse(cls, key: str, where: str) -> FeatureKey:
        """`where` names the key's origin in messages (`-o eef=...`, `meta/cameras.json ...`)."""
        name, bracket, index = key.partition("[")
        if not bracket:
            return cls(name)
        start, colon, stop = index.removesuffix("]").partition(":")
        try:
            lo = int(start) if start or not colon else 0
            hi = (int(stop) if stop else None) if colon else lo + 1
        except ValueError:
            raise SourceConfigError(f"{where}: a slice is FEATURE[i], FEATURE[i:j] or FEATURE[i:] (integers)")
        if not key.endswith("]") or lo < 0 or (hi is not None and hi <= lo):
            raise SourceConfigError(
                f"{where}: a slice is FEATURE[i], FEATURE[i:j] or FEATURE[i:] with 0 <= i < j"
            )
        return cls(name, lo, hi)

    def width(self, size: int) -> int:
        """How many values per frame the key selects from a feature of `size` values."""
        return min(size if self.stop is None else self.stop, size) - self.start


def column(table: pa.Table, key: str, width: int | None = None, where: str = "") -> np.ndarray:
    """The feature `key` names (`FeatureKey`), as `[n, width]` float64; `where` names the key's origin
    in messages (default: the key)."""
    where = where or repr(key)
    feature = FeatureKey.parse(key, where)
    if feature.name not in table.column_names:
        raise SourceConfigError(f"{where}: no column {feature.name!r} in the data")
    values = feature_rows(table, feature.name)[:, feature.start : feature.stop]
    if width is not None and values.shape[1] != width:
        raise SourceConfigError(f"{where}: {values.shape[1]} value(s) per frame, expected {width}")
    return values


_NOT_NUMERIC = ("video", "image", "string")
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # every dataset's


def check_feature(
    features: dict[str, dict], option: str, key: str, width: int | None = None, multiple: int = 1
) -> None:
    """`-o option=key` against the features meta/info.json declares, before any episode is read: a
    numeric feature, a slice inside it, `width` values per frame (or a multiple of `multiple`)."""
    where = f"-o {option}={key}"
    feature = FeatureKey.parse(key, where)
    spec = features.get(feature.name)
    if spec is None or spec.get("dtype") in _NOT_NUMERIC:
        numeric = [
            k for k, f in features.items() if f.get("dtype") not in _NOT_NUMERIC and k not in _BOOKKEEPING
        ]
        what = "no feature" if spec is None else f"a {spec.get('dtype')} feature,"
        raise SourceConfigError(
            f"{where}: meta/info.json declares {what} {feature.name!r} (numeric features: "
            f"{', '.join(numeric) or 'none'}); pass -o {option}=FEATURE, a slice like FEATURE[0:3] allowed"
        )
    if not spec.get("shape"):
        return  # no declared size to check against: the data decides, per episode
    size = int(np.prod(spec["shape"]))
    n = feature.width(size)
    if feature.start >= size or (feature.stop or 0) > size:
        raise SourceConfigError(
            f"{where}: {feature.name!r} has {size} values per frame (indices 0 to {size - 1})"
        )
    if (width is not None and n != width) or n % multiple:
        expected = f"{width}" if width is not None else f"a multiple of {multiple}"
        raise SourceConfigError(
            f"{where}: {n} value(s) per frame, expected {expected}; pass a slice that has them, "
            f"e.g. -o {option}={feature.name}[0:{width or multiple}]"
        )


def gripper_events(gripper: np.ndarray) -> np.ndarray:
    """Frames where the gripper changes state (closes or opens), from a signal thresholded at the
    midpoint of its range in the episode. Empty when it never changes."""
    lo, hi = float(gripper.min()), float(gripper.max())
    if hi - lo < 1e-6:
        return np.zeros(0, np.int64)
    closed = gripper > (lo + hi) / 2
    return np.flatnonzero(closed[1:] != closed[:-1]) + 1


def gaze_targets(
    eef: np.ndarray, events: np.ndarray, lookahead_frames: int, objects: np.ndarray | None = None
) -> np.ndarray:
    """`[n, 3]` world targets: the hand's position at the next event after t, else at t + lookahead."""
    n = len(eef)
    targets = eef[np.minimum(np.arange(n) + lookahead_frames, n - 1)].copy()
    previous = 0
    for e in events:
        site = eef[e]
        if objects is not None:  # snap to the object nearest the hand at the event
            points = objects[e].reshape(-1, 3)
            site = points[np.argmin(np.linalg.norm(points - eef[e], axis=1))]
        targets[previous:e] = site
        previous = e
    return targets


def project(
    points: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points `[n, 3]` -> pixels `[n, 2]` (x right, y down, origin top-left) and in-front flags.

    `extrinsics` `[n, 4, 4]` map world to camera coordinates (OpenCV: x right, y down, z forward);
    `intrinsics` `[n, 3, 3]` are in pixels of the stored frames.
    """
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    cam = np.einsum("nij,nj->ni", extrinsics, homogeneous)[:, :3]
    in_front = cam[:, 2] > 1e-6
    pix = np.einsum("nij,nj->ni", intrinsics, cam)
    uv = pix[:, :2] / np.where(in_front, pix[:, 2], 1.0)[:, None]
    return uv, in_front


class KinematicSource(GazeSource):
    """Gaussian heatmaps at the projected upcoming grasp / release site."""

    name = "kinematic"
    limits = {
        "lookahead": NON_NEGATIVE,
        "sigma_deg": POSITIVE,
        "sigma_px": NON_NEGATIVE,
        "resolution": AT_LEAST_ONE,
    }

    @dataclass
    class Config(GazeSource.Config):
        """Args:
        eef: feature with the end-effector position (3 values, world frame, metres).
        gripper: feature with the gripper signal (its first value; any monotonic open/close signal).
        objects: optional feature with task-relevant object positions (3 * K values, world frame).
        lookahead: seconds ahead of the hand when no grasp or release follows.
        sigma_deg: Gaussian sigma in degrees of visual angle (through the camera's focal length).
        sigma_px: Gaussian sigma in pixels of the frame; overrides sigma_deg when > 0.
        resolution: heatmap size on the frame's longer side.
        calibration: camera file to use instead of the dataset's meta/cameras.json (e.g. from
            `gaze-train sim calibrate` for a public LIBERO dataset).
        """

        eef: str = "observation.eef_pos"
        gripper: str = "observation.gripper"
        objects: str = ""
        lookahead: float = 0.5
        sigma_deg: float = 3.0
        sigma_px: float = 0.0
        resolution: int = 64
        calibration: Path | None = None

    config: Config

    def input_digests(self) -> dict[str, str]:
        return {"calibration": sha256_file(Path(self.config.calibration))} if self.config.calibration else {}

    def _feature_options(self) -> list[tuple[str, str, int | None]]:
        """(option, feature key, values per frame) of each feature this source reads."""
        cfg = self.config
        return [("eef", cfg.eef, 3), ("gripper", cfg.gripper, None)] + (
            [("objects", cfg.objects, None)] if cfg.objects else []
        )

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        if reader.meta is not None:  # the planning process: checked once, before the job starts
            for option, key, width in self._feature_options():
                check_feature(reader.meta.features, option, key, width, 3 if option == "objects" else 1)
        self.static: dict[str, dict] = {}
        path = (
            Path(self.config.calibration)
            if self.config.calibration
            else reader.root / "meta" / "cameras.json"
        )
        if self.config.calibration and not path.is_file():
            raise SourceConfigError(f"{path}: calibration file not found")
        if path.is_file():
            self.static = json.loads(path.read_text())

    def _calibration(self, ctx: EpisodeContext, camera: CameraInfo) -> tuple[np.ndarray, np.ndarray]:
        """Per camera, `meta/cameras.json` gives each matrix inline (static camera) or names the per-frame
        feature that holds it (moving camera)."""
        n = ctx.episode.length
        entry = self.static.get(camera.key)
        if entry is None:
            raise EpisodeError(
                ctx.episode.index,
                f"camera {camera.key!r} has no calibration in meta/cameras.json; "
                "see data_specs/calibration.md",
            )
        matrices = []
        for name, shape in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
            value = entry[name]
            if isinstance(value, dict):  # a camera fixed to the hand: pose in the eef frame + the eef pose
                where = f"meta/cameras.json ({camera.key} {name}, eef_pose {value['eef_pose']!r})"
                eef_pose = column(ctx.table, value["eef_pose"], 6, where)
                cam_in_eef = np.asarray(value["camera_in_eef"], np.float64).reshape(4, 4)
                world_cam = pose_matrix(eef_pose[:, :3], eef_pose[:, 3:]) @ cam_in_eef
                matrices.append(np.linalg.inv(world_cam))
            elif isinstance(value, str):
                if value not in ctx.table.column_names:
                    raise EpisodeError(
                        ctx.episode.index,
                        f"meta/cameras.json names feature {value!r} for the "
                        f"{name} of {camera.key!r}, but the data has no such column",
                    )
                where = f"meta/cameras.json ({camera.key} {name} {value!r})"
                matrices.append(column(ctx.table, value, shape[0] * shape[1], where).reshape(n, *shape))
            else:
                matrices.append(np.broadcast_to(np.asarray(value, np.float64).reshape(shape), (n, *shape)))
        return matrices[0], matrices[1]

    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        table, cfg = ctx.table, self.config
        for option, key, _ in self._feature_options():  # an episode whose data file lacks a column
            if key.partition("[")[0] not in table.column_names:
                raise EpisodeError(ctx.episode.index, f"no column {key!r} for kinematic gaze (-o {option})")
        eef = column(table, cfg.eef, 3, f"-o eef={cfg.eef}")
        gripper = column(table, cfg.gripper, where=f"-o gripper={cfg.gripper}")[:, 0]
        objects = column(table, cfg.objects, where=f"-o objects={cfg.objects}") if cfg.objects else None
        if objects is not None and objects.shape[1] % 3:  # a dataset whose info.json gives no shape
            raise EpisodeError(
                ctx.episode.index,
                f"-o objects={cfg.objects}: {objects.shape[1]} values per frame, not x, y, z",
            )
        lookahead = max(0, round(cfg.lookahead * ctx.reader.fps))
        targets = gaze_targets(eef, gripper_events(gripper), lookahead, objects)
        intrinsics, extrinsics = self._calibration(ctx, camera)
        uv, in_front = project(targets, intrinsics, extrinsics)
        h, w = aspect_shape(camera, cfg.resolution)
        scale = w / camera.width  # heatmap pixels per frame pixel
        inside = (
            in_front
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < camera.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < camera.height)
        )
        sigma = cfg.sigma_px if cfg.sigma_px > 0 else intrinsics[:, 0, 0] * np.tan(np.radians(cfg.sigma_deg))
        sigma = np.broadcast_to(np.asarray(sigma, np.float64) * scale, (len(uv),))
        ys, xs = np.arange(h) + 0.5, np.arange(w) + 0.5
        cx, cy = uv[:, 0] * scale, uv[:, 1] * scale
        gy = np.exp(-((ys[None] - cy[:, None]) ** 2) / (2 * sigma[:, None] ** 2))
        gx = np.exp(-((xs[None] - cx[:, None]) ** 2) / (2 * sigma[:, None] ** 2))
        heat = (gy[:, :, None] * gx[:, None, :]).astype(np.float32)
        heat[~inside] = 1.0
        return CameraGaze(heat, inside)
