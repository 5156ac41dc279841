"""The one protocol every gaze source implements.

A source turns one episode of one camera into per-frame heatmaps `H[t, h, w] >= 0` that span the whole
frame (any resolution; the aspect ratio should follow the frame's so that pad geometries land right),
plus a per-frame `valid` flag (False where the source has no opinion, e.g. no fixation recorded).
Sources take what they need from the `EpisodeContext`: decoded frames (saliency, GLC), the episode's
table of state/actions (kinematic), or their own input file (fixations). Frames are decoded only when a
source asks for them, so sources that need none never pay for decoding.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa

from gaze_common.lerobot_io import CameraInfo, EpisodeInfo, LeRobotReader
from gaze_prep.errors import GazeValueError, SourceConfigError


@dataclass
class EpisodeContext:
    """What a source may look at for one episode. Frames are decoded lazily, once per camera."""

    reader: LeRobotReader
    episode: EpisodeInfo
    batch_size: int = 64

    def frames(self, camera: str, size: tuple[int, int] | None = None) -> Iterator[np.ndarray]:
        """The camera's frames in order, uint8 `[b, H, W, 3]` batches; `size=(h, w)` resizes them."""
        return self.reader.iter_frames(self.episode, camera, self.batch_size, size)

    @cached_property
    def table(self) -> pa.Table:
        """The episode's rows of the data parquet (state, actions, timestamps...), by frame_index."""
        return self.reader.episode_table(self.episode)


def feature_rows(table: pa.Table, name: str) -> np.ndarray:
    """A per-frame feature column of the episode's table as `[n, width]` float64.

    A null row (or null values) reads as NaN: sources treat a frame without a value as having no gaze,
    and a null in a part of the vector a source does not use costs nothing. Rows of unequal length are
    refused in one line naming the frame: the data file disagrees with its own feature shape."""
    rows = table[name].to_pylist()
    lengths = {len(np.ravel(r)) for r in rows if r is not None}
    width = max(lengths, default=0)
    if len(lengths) > 1:
        frames = table["frame_index"].to_pylist() if "frame_index" in table.column_names else range(len(rows))
        t, bad = next(
            (t, r) for t, r in zip(frames, rows, strict=True) if r is not None and len(np.ravel(r)) != width
        )
        episode = table["episode_index"][0].as_py() if "episode_index" in table.column_names else "?"
        raise SourceConfigError(
            f"episode {episode}: feature {name!r} has {len(np.ravel(bad))} values at frame {t} and {width} "
            "at others; the data file is inconsistent: fix or re-record the episode (or --skip-errors)"
        )
    out = np.full((len(rows), width), np.nan)
    for t, row in enumerate(rows):
        if row is not None:
            out[t] = np.array(row, dtype=np.float64).ravel()  # None values -> NaN; [C, 2] rows flatten
    return out


@dataclass
class CameraGaze:
    """A source's answer for one camera of one episode."""

    heatmaps: np.ndarray  # [n_frames, h, w] float32, >= 0, covering the full frame
    valid: np.ndarray  # [n_frames] bool


class GazeSource(ABC):
    """Base class of gaze sources. Subclasses set `name`, `Config` and implement `predict`.

    The source is built from its `Config` dataclass (every field documented there); the config is
    recorded verbatim in the sidecar manifest, so a sidecar says exactly how it was made.
    """

    name: ClassVar[str]

    @dataclass
    class Config:
        pass

    # Bounds of the numeric options (name -> Bound), checked when the source is built: before the
    # dataset is read, so a bad value is one line and nothing is written.
    limits: ClassVar[dict[str, Bound]] = {}

    def __init__(self, config: Config):
        self.config = config
        check_limits(self.name, config, self.limits)

    @classmethod
    def from_options(cls, options: dict[str, str]) -> GazeSource:
        """Build from `--option key=value` strings, coerced to the Config field types."""
        fields = {f.name: f for f in dataclasses.fields(cls.Config)}
        hints = typing.get_type_hints(cls.Config)
        values: dict[str, Any] = {}
        for key, raw in options.items():
            if key not in fields:
                known = ", ".join(fields) or "none"
                raise SourceConfigError(f"source {cls.name!r} has no option {key!r} (options: {known})")
            values[key] = _coerce(raw, hints[key], f"--option {key}")
        try:
            return cls(cls.Config(**values))
        except TypeError as exc:
            raise SourceConfigError(f"source {cls.name!r}: {exc}")

    def prepare(self, reader: LeRobotReader, cameras: list[str]) -> None:
        """Called once per process before the first episode: load files or models, check inputs."""
        return None  # most sources need nothing

    def describe(self) -> dict[str, Any]:
        """The manifest's `source` entry: name, config, and sha256 of any input files."""
        config = {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self.config).items()
        }
        return {"name": self.name, "config": config, "inputs": self.input_digests()}

    def input_digests(self) -> dict[str, str]:
        """sha256 of the files this source reads (checkpoints, fixation tables), keyed by option."""
        return {}

    def notes(self) -> list[str]:
        """Lines about the inputs worth telling the user after `prepare` (e.g. rows dropped)."""
        return []

    def runtime_record(self) -> dict[str, Any]:
        """What this process chose while running that changes speed, not results (GLC's CPU batch
        shape): the manifest's `runtime` lists one such record per worker process. Empty: none."""
        return {}

    # How many episodes the runner hands to `predict_many` at once (a source that batches across
    # episodes raises it; results do not depend on it).
    episodes_per_call: int = 1

    @abstractmethod
    def predict(self, ctx: EpisodeContext, camera: CameraInfo) -> CameraGaze:
        """Heatmaps for every frame of `ctx.episode` seen by `camera`."""

    def predict_many(self, items: list[tuple[EpisodeContext, CameraInfo]]) -> list[CameraGaze]:
        """Several (episode, camera) pairs at once; sources that batch work across them override this."""
        return [self.predict(ctx, camera) for ctx, camera in items]


@dataclass(frozen=True)
class Bound:
    """`low <= value` (`low < value` when `open_low`) and `value <= high`; None = unbounded."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False

    def holds(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.open_low else value < self.low):
            return False
        return self.high is None or value <= self.high

    def __str__(self) -> str:
        low = None if self.low is None else f"{'>' if self.open_low else '>='} {self.low:g}"
        high = None if self.high is None else f"<= {self.high:g}"
        return " and ".join(x for x in (low, high) if x)


POSITIVE = Bound(0, open_low=True)
NON_NEGATIVE = Bound(0)
AT_LEAST_ONE = Bound(1)


def check_limits(source: str, config: Any, limits: dict[str, Bound]) -> None:
    """Refuse NaN/infinite floats and values outside `limits`, naming the option and its bound."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        bound = limits.get(f.name)
        if not math.isfinite(value) or (bound is not None and not bound.holds(value)):
            must = f"must be {bound}" if bound is not None else "must be a finite number"
            raise SourceConfigError(f"source {source!r}: --option {f.name}={value} {must}")


def check_gaze(gaze: CameraGaze, n_frames: int, where: str) -> None:
    """The source contract, enforced: right length, finite, non-negative. Never a silent distribution."""
    h = gaze.heatmaps
    if h.ndim != 3 or h.shape[0] != n_frames or gaze.valid.shape != (n_frames,):
        raise GazeValueError(
            f"{where}: expected heatmaps [{n_frames}, h, w] and valid [{n_frames}], got "
            f"{list(h.shape)} and {list(gaze.valid.shape)}"
        )
    bad = ~np.isfinite(h)
    if bad.any():
        frame = int(np.argwhere(bad.any(axis=(1, 2)))[0, 0])
        raise GazeValueError(f"{where}: heatmap of frame {frame} contains NaN or infinite values")
    if (h < 0).any():
        frame = int(np.argwhere((h < 0).any(axis=(1, 2)))[0, 0])
        raise GazeValueError(f"{where}: heatmap of frame {frame} has negative values (min {h.min():.3g})")


def _coerce(raw: str, hint: Any, what: str) -> Any:
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if raw.lower() in ("none", "null", ""):
            return None
        hint = options[0]
    try:
        if hint is bool:
            if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(raw)
            return raw.lower() in ("true", "1", "yes")
        if hint in (int, float, str, Path):
            return hint(raw)
    except ValueError:
        raise SourceConfigError(f"{what}: {raw!r} is not a valid {getattr(hint, '__name__', hint)}")
    return raw


def aspect_shape(camera: CameraInfo, long_side: int) -> tuple[int, int]:
    """A heatmap shape with the camera's aspect ratio and `long_side` pixels on its longer side."""
    scale = long_side / max(camera.height, camera.width)
    return max(1, round(camera.height * scale)), max(1, round(camera.width * scale))
