"""What the collection page offers: one item per chosen episode and camera, with the video to play.

Everything the page may ask for is decided here, from the dataset's metadata: an item is addressed by its
number in this list, and the server maps that number to the one video file (and the time range inside it)
that the metadata names. No path, time range or camera key is taken from the browser.

Browsers play H.264, VP8, VP9 and AV1 (LeRobot encodes AV1 by default). A video in another codec (the
MPEG-4 Part 2 of older datasets) is re-encoded once per item into AV1 under the output directory, from the
frames `LeRobotReader` decodes (the ones every other command sees), so frame i is shown at i / fps.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from gaze_common.episodes import parse_episodes
from gaze_common.errors import DatasetError
from gaze_common.io import atomic_path
from gaze_common.lerobot_io import LeRobotReader

PLAYABLE = frozenset({"h264", "vp8", "vp9", "av1"})  # what Chromium and Firefox decode in <video>
TRANSCODE_CODEC = "libsvtav1"  # the encoder lerobot itself uses, in PyAV's wheels


@dataclass(frozen=True)
class CollectItem:
    """One episode of one camera, as the page plays it.

    Args:
        id: the item's number; the page names items by it and nothing else.
        episode: the dataset's episode_index.
        camera: the camera key.
        task: the instruction shown before the video.
        length: frames in the episode.
        width, height: the camera's frame size (the page keeps this aspect ratio).
        video: the file served for this item (the dataset's own, or its re-encoded copy).
        start: where the episode starts inside `video`, in seconds.
    """

    id: int
    episode: int
    camera: str
    task: str
    length: int
    width: int
    height: int
    video: Path
    start: float

    def public(self, fps: int) -> dict[str, object]:
        """What the page is told about the item (no file path)."""
        return {
            "id": self.id,
            "episode": self.episode,
            "camera": self.camera,
            "task": self.task,
            "length": self.length,
            "width": self.width,
            "height": self.height,
            "start": self.start,
            "fps": fps,
            "video": f"/video/{self.id}",
        }


@dataclass(frozen=True)
class CollectPlan:
    reader: LeRobotReader
    items: list[CollectItem]

    @property
    def fps(self) -> int:
        return self.reader.fps

    def item(self, item_id: int) -> CollectItem | None:
        return self.items[item_id] if 0 <= item_id < len(self.items) else None


def video_codec(path: Path) -> str:
    """The canonical codec name of a file's first video stream (`av1`, `h264`, `mpeg4`, ...)."""
    import av

    try:
        with av.open(str(path)) as container:
            name = str(container.streams.video[0].codec_context.codec.canonical_name)
    except (av.FFmpegError, IndexError, OSError) as exc:
        raise DatasetError(f"{path}: cannot read the video ({exc}); copy the dataset again")
    return name


def build_plan(
    reader: LeRobotReader,
    episodes: str | None,
    cameras: list[str] | None,
    cache: Path,
    transcode: bool = True,
) -> CollectPlan:
    """The items for `--episodes` x `--cameras` (default: all episodes, every video camera).

    A video the browser cannot play is re-encoded into `cache` (once; kept for the next start), or
    refused with `transcode=False`."""
    keys = cameras or [c.key for c in reader.cameras if c.kind == "video"]
    for key in keys:
        if reader.camera(key).kind != "video":
            raise DatasetError(
                f"--cameras {key}: this camera stores images in the data files, not a video; the page "
                "plays videos only"
            )
    if not keys:
        raise DatasetError(f"{reader.root}: the dataset has no video camera to show")
    chosen = parse_episodes(episodes, [ep.index for ep in reader.episodes])
    codecs: dict[Path, str] = {}
    items: list[CollectItem] = []
    for index in chosen:
        ep = reader.episode(index)
        for key in keys:
            if key not in ep.video_files:
                raise DatasetError(f"episode {index}: meta/episodes names no video for camera {key}")
            cam = reader.camera(key)
            video, start = reader.root / ep.video_files[key], ep.from_timestamps[key]
            if video not in codecs:
                codecs[video] = video_codec(video)
            if codecs[video] not in PLAYABLE:
                if not transcode:
                    raise DatasetError(
                        f"{video}: {codecs[video]} video does not play in a browser (it plays "
                        f"{', '.join(sorted(PLAYABLE))}); leave out --no-transcode to re-encode it"
                    )
                video, start = transcoded(reader, index, key, cache), 0.0
            task = "; ".join(ep.tasks) or "(no instruction in the dataset)"
            items.append(
                CollectItem(len(items), index, key, task, ep.length, cam.width, cam.height, video, start)
            )
    return CollectPlan(reader, items)


def transcoded(reader: LeRobotReader, episode: int, camera: str, cache: Path) -> Path:
    """The episode's frames of one camera re-encoded to AV1 at the dataset's fps (made once)."""
    import av
    import numpy as np

    out = cache / f"episode-{episode:06d}.{safe_name(camera)}.mp4"
    if out.is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    ep = reader.episode(episode)
    with atomic_path(out) as tmp, av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream(TRANSCODE_CODEC, rate=reader.fps)
        assert isinstance(stream, av.VideoStream)
        cam = reader.camera(camera)
        stream.width, stream.height = cam.width // 2 * 2, cam.height // 2 * 2
        stream.pix_fmt = "yuv420p"
        stream.options = {"preset": "10", "g": str(2 * reader.fps)}
        for batch in reader.iter_frames(ep, camera):
            for frame in batch:
                picture = np.ascontiguousarray(frame[: stream.height, : stream.width])
                for packet in stream.encode(av.VideoFrame.from_ndarray(picture, format="rgb24")):
                    container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return out


def safe_name(key: str) -> str:
    """A camera key as a file name part (`observation.images.front` stays as it is)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", key)
