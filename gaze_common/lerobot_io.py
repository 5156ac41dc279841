"""Read a local LeRobot v3.0 dataset the way gaze-prep needs it: metadata, per-episode tables, and
each episode's frames decoded sequentially, once.

LeRobot's own `LeRobotDatasetMetadata` parses the metadata (so the format contract is lerobot's), but
frames are not fetched through `LeRobotDataset[i]`: random access re-seeks for every item (about 110
items/s here) while one forward pass over an episode runs at the decoder's full speed. The frame picked
for each row is the one `LeRobotDataset` would pick (nearest decoded frame to `from_timestamp +
timestamp`, PyAV `rgb24` conversion); `tests/gaze_prep/test_lerobot_io.py` checks this against `LeRobotDataset`.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gaze_common.errors import DatasetError, EpisodeError
from gaze_common.hub import stay_offline

CONVERTER_HINT = (
    "convert it with lerobot's converter: "
    "python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id=<repo_id> --root=<dir>"
)


@dataclass(frozen=True)
class CameraInfo:
    """One visual feature of the dataset (any key of dtype video or image)."""

    key: str
    height: int
    width: int
    kind: str  # "video" (frames in mp4 files) or "image" (encoded images inside the data parquet)


@dataclass(frozen=True)
class EpisodeInfo:
    """Where one episode lives: its global index range, data file and per-camera video file."""

    index: int
    length: int
    from_index: int  # first global `index` of the episode (inclusive)
    to_index: int  # one past the last global index
    tasks: tuple[str, ...]
    data_file: str  # relative to the dataset root
    video_files: dict[str, str]  # camera key -> mp4 path relative to the dataset root
    from_timestamps: dict[str, float]  # camera key -> the episode's start time inside its mp4


def _safe_relative(root: Path, relative: str, what: str) -> str:
    """Refuse metadata paths that would escape the dataset directory (absolute paths, `..`).

    The check is on the path as written, not on where symlinks lead: a dataset may keep its files as
    links (a hub cache does), and those are the dataset owner's choice, not the metadata's."""
    if Path(relative).is_absolute() or not Path(os.path.normpath(root / relative)).is_relative_to(
        os.path.normpath(root)
    ):
        raise DatasetError(f"{root}: {what} path {relative!r} from the metadata points outside the dataset")
    return relative


class LeRobotReader:
    """A local LeRobot v3.0 dataset opened read-only and offline.

    `LeRobotReader.open(root)` parses the metadata with lerobot. The parsed layout is plain data
    (`to_dict` / `from_dict`), so worker processes rebuild the reader from it without importing lerobot
    (and torch) again: that import alone costs 12-20 s per process on these CPUs.
    """

    def __init__(
        self,
        root: Path,
        codebase_version: str,
        fps: int,
        total_frames: int,
        cameras: list[CameraInfo],
        episodes: list[EpisodeInfo],
    ):
        self.root = root
        self.codebase_version = codebase_version
        self.fps = fps
        self.total_frames = total_frames
        self.cameras = cameras
        self.episodes = episodes
        self.meta: Any = None  # set by `open`; a reader rebuilt with `from_dict` has none
        self.unreadable: dict[str, str] = {}  # data file -> why it cannot be read (`check_data`)

    @classmethod
    def open(cls, root: str | Path) -> LeRobotReader:
        root = Path(root).expanduser()
        info = _read_info(root)
        version = str(info.get("codebase_version", "unknown"))
        if not version.startswith("v3"):
            raise DatasetError(
                f"{root} is a LeRobot {version} dataset; gaze-prep reads v3.0 only; " + CONVERTER_HINT
            )
        _check_metadata_files(root)
        # Local datasets only: never let lerobot fall back to the hub for a missing file.
        stay_offline()
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        try:
            meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
        except Exception as exc:  # lerobot raises many types; the user needs the file and the reason
            raise DatasetError(f"{root}: lerobot cannot read the metadata ({type(exc).__name__}: {exc})")
        cameras = _cameras(meta.features)
        episodes = _episodes(root, meta, cameras)
        reader = cls(root, version, int(meta.fps), int(meta.total_frames), cameras, episodes)
        reader.meta = meta  # lerobot's parsed metadata, for callers in this process (not in to_dict)
        return reader

    def to_dict(self) -> dict[str, Any]:
        return {
            "root": str(self.root),
            "codebase_version": self.codebase_version,
            "fps": self.fps,
            "total_frames": self.total_frames,
            "cameras": [asdict(c) for c in self.cameras],
            "episodes": [asdict(e) for e in self.episodes],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LeRobotReader:
        episodes = [EpisodeInfo(**{**e, "tasks": tuple(e["tasks"])}) for e in d["episodes"]]
        return cls(
            Path(d["root"]),
            d["codebase_version"],
            d["fps"],
            d["total_frames"],
            [CameraInfo(**c) for c in d["cameras"]],
            episodes,
        )

    def camera(self, key: str) -> CameraInfo:
        for cam in self.cameras:
            if cam.key == key:
                return cam
        known = ", ".join(c.key for c in self.cameras) or "none"
        raise DatasetError(f"{self.root}: no camera {key!r} in this dataset (cameras: {known})")

    def episode(self, index: int) -> EpisodeInfo:
        for ep in self.episodes:
            if ep.index == index:
                return ep
        raise DatasetError(f"{self.root}: no episode {index} (the dataset has {len(self.episodes)})")

    def fingerprint(self) -> dict[str, Any]:
        """What a sidecar must agree with to be aligned with this dataset, plus a digest of it."""
        body = {
            "codebase_version": self.codebase_version,
            "fps": self.fps,
            "total_frames": self.total_frames,
            "total_episodes": len(self.episodes),
            "episode_lengths": [ep.length for ep in self.episodes],
            # Where each episode sits in the global index: equal lengths do not mean equal rows.
            "episode_ranges": [[ep.from_index, ep.to_index] for ep in self.episodes],
            "cameras": {c.key: [c.height, c.width] for c in self.cameras},
        }
        return {**body, "digest": fingerprint_digest(body)}

    # ------------------------------------------------------------------------------------------ checks
    def check_data(self) -> None:
        """meta/info.json against the data, before any work: `total_frames` must be the frames the
        episodes hold (a wrong count leaves sidecar rows unwritten or overruns them) and `fps` must be
        the rate of the timestamp column (sources that measure motion in frames per second depend on
        it). Reads only the index columns of each data file; a file that cannot be read is
        remembered, and `check_episode` refuses its episodes (so --skip-errors annotates the rest)."""
        info = self.root / "meta" / "info.json"
        # Against where the episodes end in the global index: an episode whose own length is wrong
        # is that episode's problem, named by check_episode.
        end = max((ep.to_index for ep in self.episodes), default=0)
        if end != self.total_frames:
            raise DatasetError(
                f"{info}: total_frames is {self.total_frames}, but the {len(self.episodes)} episodes of "
                f"meta/episodes hold {end} frames; correct total_frames in meta/info.json (or copy the "
                "dataset again)"
            )
        for data_file in sorted({ep.data_file for ep in self.episodes}):
            try:
                table = _read_index_columns(self.root / data_file)
            except DatasetError as exc:
                self.unreadable[data_file] = str(exc)
                continue
            self._check_fps(info, data_file, table)

    def _check_fps(self, info: Path, data_file: str, table: pa.Table) -> None:
        if "timestamp" not in table.column_names:
            return
        episode = table["episode_index"].to_numpy()
        order = np.lexsort((table["frame_index"].to_numpy(), episode))
        times = table["timestamp"].to_numpy().astype(np.float64)[order]
        episode = episode[order]
        same = episode[1:] == episode[:-1]
        steps = np.diff(times)
        for index in np.unique(episode[1:][same]):
            step = float(np.median(steps[same & (episode[1:] == index)]))
            # 5 %: timestamps of recorded data jitter, a wrong fps is off by a whole factor.
            if not step > 0 or abs(step * self.fps - 1) > 0.05:
                rate = f"{1 / step:.4g} frames per second" if step > 0 else "not forward in time"
                raise DatasetError(
                    f"{info}: fps is {self.fps}, but the timestamps of episode {int(index)} in {data_file} "
                    f"are {rate}; correct fps in meta/info.json (or the timestamp column)"
                )

    def check_episode(self, ep: EpisodeInfo, cameras: list[str]) -> None:
        """Problems detectable without decoding, so a job can refuse before writing anything."""
        if ep.length <= 0:
            raise EpisodeError(ep.index, "has no frames (length 0 in meta/episodes)")
        if ep.to_index - ep.from_index != ep.length:
            raise EpisodeError(
                ep.index,
                f"index range {ep.from_index}:{ep.to_index} disagrees with length "
                f"{ep.length} in meta/episodes",
            )
        if not (self.root / ep.data_file).is_file():
            raise EpisodeError(ep.index, f"data file {ep.data_file} is missing")
        if ep.data_file in self.unreadable:
            raise EpisodeError(ep.index, self.unreadable[ep.data_file])
        for key in cameras:
            cam = self.camera(key)
            if cam.kind != "video":
                continue
            if key not in ep.video_files:
                raise EpisodeError(ep.index, f"camera {key!r} has no video entry in meta/episodes")
            if not (self.root / ep.video_files[key]).is_file():
                raise EpisodeError(ep.index, f"video file {ep.video_files[key]} is missing")

    # ------------------------------------------------------------------------------------------- data
    def episode_table(self, ep: EpisodeInfo) -> pa.Table:
        """The episode's rows of its data parquet (image columns excluded), sorted by frame_index."""
        try:
            table = _read_data_file(
                self.root / ep.data_file, tuple(c.key for c in self.cameras if c.kind == "image")
            )
        except DatasetError as exc:  # a damaged file fails its episodes, not the job (--skip-errors)
            raise EpisodeError(ep.index, str(exc)) from exc
        rows = table.filter(pa.compute.equal(table["episode_index"], ep.index)).sort_by("frame_index")
        if rows.num_rows != ep.length:
            raise EpisodeError(
                ep.index, f"{ep.data_file} holds {rows.num_rows} rows, meta/episodes says {ep.length}"
            )
        return rows

    def iter_frames(
        self, ep: EpisodeInfo, camera: str, batch_size: int = 64, size: tuple[int, int] | None = None
    ) -> Iterator[np.ndarray]:
        """Yield the episode's frames of one camera in order, as uint8 arrays `[b, H, W, 3]`.

        `size=(h, w)` resizes (area averaging) inside the decoder's colour conversion, which costs less
        than converting at full resolution: sources that work on small images ask for them.
        """
        cam = self.camera(camera)
        if cam.kind == "image":
            yield from self._iter_image_frames(ep, cam, batch_size, size)
            return
        timestamps = self.episode_table(ep)["timestamp"].to_numpy().astype(np.float64)
        targets = ep.from_timestamps[camera] + timestamps
        yield from decode_sequential(
            self.root / ep.video_files[camera],
            targets,
            self.fps,
            ep.index,
            (cam.height, cam.width),
            batch_size,
            size,
        )

    def _iter_image_frames(
        self, ep: EpisodeInfo, cam: CameraInfo, batch_size: int, size: tuple[int, int] | None
    ) -> Iterator[np.ndarray]:
        import cv2
        from PIL import Image

        try:
            with _damaged_data(self.root / ep.data_file):
                table = pq.read_table(
                    self.root / ep.data_file, columns=["episode_index", "frame_index", cam.key]
                )
        except DatasetError as exc:
            raise EpisodeError(ep.index, str(exc)) from exc
        rows = table.filter(pa.compute.equal(table["episode_index"], ep.index)).sort_by("frame_index")
        cells = rows[cam.key].to_pylist()
        for start in range(0, len(cells), batch_size):
            batch = []
            for cell in cells[start : start + batch_size]:
                if cell.get("bytes") is not None:
                    image = Image.open(io.BytesIO(cell["bytes"]))
                else:
                    image = Image.open(self.root / _safe_relative(self.root, cell["path"], "image"))
                rgb = np.asarray(image.convert("RGB"))
                if size is not None:
                    rgb = cv2.resize(rgb, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                batch.append(rgb)
            yield np.stack(batch)


def _read_info(root: Path) -> dict[str, Any]:
    info_path = root / "meta" / "info.json"
    if root.is_file():
        raise DatasetError(
            f"{root}: is a file, not a dataset directory (the folder that holds meta/info.json)"
        )
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    if not info_path.is_file():
        raise DatasetError(f"{root}: not a LeRobot dataset (missing meta/info.json)")
    try:
        return json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{info_path}: invalid JSON ({exc})")


def _check_metadata_files(root: Path) -> None:
    """lerobot reports a missing metadata file as a failed hub download; say which file is missing."""
    episodes = root / "meta" / "episodes"
    if not episodes.is_dir() or not any(episodes.rglob("*.parquet")):
        raise DatasetError(
            f"{root}: the dataset is incomplete: meta/episodes/ (the per-episode metadata parquet files) "
            "is missing or empty; copy the whole dataset directory again"
        )
    if not (root / "meta" / "tasks.parquet").is_file():
        raise DatasetError(
            f"{root}: the dataset is incomplete: meta/tasks.parquet is missing; copy the whole dataset "
            "directory again"
        )


def _cameras(features: dict[str, dict]) -> list[CameraInfo]:
    cameras = []
    for key, feature in features.items():
        if feature.get("dtype") not in ("video", "image"):
            continue
        names = list(feature.get("names") or [])
        shape = list(feature["shape"])
        # Features declare (height, width, channels) or (channels, height, width) via their names.
        if names[:1] == ["channels"]:
            _, height, width = shape
        else:
            height, width, _ = shape
        cameras.append(CameraInfo(key, int(height), int(width), feature["dtype"]))
    return cameras


def _episodes(root: Path, meta: Any, cameras: list[CameraInfo]) -> list[EpisodeInfo]:
    if meta.episodes is None:
        return []
    episodes = []
    for row in meta.episodes.to_list():
        data_file = meta.data_path.format(
            chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
        )
        video_files, from_ts = {}, {}
        for cam in cameras:
            chunk = row.get(f"videos/{cam.key}/chunk_index")
            if cam.kind != "video" or chunk is None:
                continue  # a video camera without an entry is reported by check_episode
            path = meta.video_path.format(
                video_key=cam.key, chunk_index=chunk, file_index=row[f"videos/{cam.key}/file_index"]
            )
            video_files[cam.key] = _safe_relative(root, path, "video")
            from_ts[cam.key] = float(row[f"videos/{cam.key}/from_timestamp"])
        episodes.append(
            EpisodeInfo(
                index=int(row["episode_index"]),
                length=int(row["length"]),
                from_index=int(row["dataset_from_index"]),
                to_index=int(row["dataset_to_index"]),
                tasks=tuple(row.get("tasks") or ()),
                data_file=_safe_relative(root, data_file, "data"),
                video_files=video_files,
                from_timestamps=from_ts,
            )
        )
    return sorted(episodes, key=lambda e: e.index)


def fingerprint_digest(body: dict[str, Any]) -> str:
    canonical = json.dumps({k: body[k] for k in sorted(body) if k != "digest"}, sort_keys=True)
    return "sha256:" + hashlib.sha256(canonical.encode()).hexdigest()


@functools.lru_cache(maxsize=2)
def _read_data_file(path: Path, image_columns: tuple[str, ...]) -> pa.Table:
    # Data files hold many episodes; workers walk contiguous episode ranges, so caching the last file
    # read turns one parquet read per episode into one per file.
    with _damaged_data(path):
        schema = pq.read_schema(path)
        return pq.read_table(path, columns=[n for n in schema.names if n not in image_columns])


def _read_index_columns(path: Path) -> pa.Table:
    with _damaged_data(path):
        names = pq.read_schema(path).names
        return pq.read_table(path, columns=[c for c in INDEX_COLUMNS if c in names])


INDEX_COLUMNS = ("episode_index", "frame_index", "timestamp")


@contextlib.contextmanager
def _damaged_data(path: Path) -> Iterator[None]:
    """A data parquet that pyarrow cannot read (truncated, bit rot) as one line naming it."""
    try:
        yield
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(
            f"data file {path} cannot be read ({type(exc).__name__}: {exc}); the file is damaged: copy "
            "the dataset again"
        ) from exc


def decode_sequential(
    path: Path,
    targets: np.ndarray,
    fps: int,
    episode_index: int,
    size: tuple[int, int],
    batch_size: int = 64,
    out_size: tuple[int, int] | None = None,
) -> Iterator[np.ndarray]:
    """Decode the frames nearest to `targets` (seconds, ascending) with one seek and a forward pass.

    The nearest-frame rule and the `rgb24` conversion are those of lerobot's PyAV decoder, so a row
    gets the same pixels `LeRobotDataset` returns for it.
    """
    import av

    height, width = size
    oh, ow = out_size or size
    convert: dict[str, Any] = {"format": "rgb24"}
    if out_size is not None:
        convert.update(width=ow, height=oh, interpolation="AREA")
    max_gap = 1.0 / fps  # farther than one frame period means the video and the timestamps disagree
    n = len(targets)
    batch = np.empty((min(batch_size, n), oh, ow, 3), dtype=np.uint8)
    filled = 0
    j = 0
    prev: tuple[float, Any] | None = None
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            time_base = stream.time_base
            if time_base is None:
                raise EpisodeError(episode_index, f"{path.name}: the video stream has no time base")
            container.seek(round(targets[0] / time_base) - 1, backward=True, any_frame=False, stream=stream)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * time_base)
                # Assign every target that lies before this frame to the nearer of (prev, this frame).
                while j < n and targets[j] <= t:
                    pick = frame
                    if prev is not None and abs(targets[j] - prev[0]) <= abs(t - targets[j]):
                        pick, t_pick = prev[1], prev[0]
                    else:
                        t_pick = t
                    if abs(t_pick - targets[j]) > max_gap:
                        raise EpisodeError(
                            episode_index,
                            f"{path.name}: no frame near t={targets[j]:.3f}s (nearest {t_pick:.3f}s)",
                        )
                    if (pick.height, pick.width) != (height, width):
                        raise EpisodeError(
                            episode_index,
                            f"{path.name} has {pick.width}x{pick.height} "
                            f"frames, metadata says {width}x{height}",
                        )
                    batch[filled] = pick.to_ndarray(**convert)
                    filled += 1
                    j += 1
                    if filled == len(batch):
                        yield batch  # handed over: the next batch gets a fresh buffer
                        batch = np.empty((min(batch_size, max(n - j, 1)), oh, ow, 3), np.uint8)
                        filled = 0
                if j >= n:
                    break
                prev = (t, frame)
            # Targets after the last decoded frame take the last frame, if it is near enough.
            while j < n and prev is not None and abs(targets[j] - prev[0]) <= max_gap:
                batch[filled] = prev[1].to_ndarray(**convert)
                filled += 1
                j += 1
                if filled == len(batch):
                    yield batch
                    batch = np.empty((min(batch_size, max(n - j, 1)), oh, ow, 3), np.uint8)
                    filled = 0
    except av.error.FFmpegError as exc:
        raise EpisodeError(episode_index, f"cannot decode {path} ({exc})")
    if j < n:
        raise EpisodeError(episode_index, f"{path} ends before the episode does (decoded {j} of {n} frames)")
    if filled:
        yield batch[:filled]
