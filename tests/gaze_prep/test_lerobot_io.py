"""The reader: metadata discovery, sequential decoding aligned with LeRobotDataset, clear errors."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from gaze_common.errors import DatasetError, EpisodeError
from gaze_common.lerobot_io import LeRobotReader
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS, square_center
from tests.support.prep import edit_info


def lerobot_frame(ds, index: int, key: str) -> np.ndarray:
    return (ds[index][key] * 255).round().byte().permute(1, 2, 0).numpy()


def decode_all(reader: LeRobotReader, key: str) -> np.ndarray:
    return np.concatenate(
        [np.concatenate(list(reader.iter_frames(ep, key, batch_size=5))) for ep in reader.episodes]
    )


def test_discovers_cameras_episodes_and_shared_video_files(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    assert [(c.key, c.height, c.width, c.kind) for c in reader.cameras] == [
        (k, h, w, "video") for k, (h, w) in TINY_CAMERAS.items()
    ]
    assert reader.fps == 10 and reader.total_frames == sum(TINY_LENGTHS)
    assert [e.length for e in reader.episodes] == TINY_LENGTHS
    # All four episodes live in one mp4 per camera, at increasing offsets: the case where offsets matter.
    key = "observation.images.front"
    assert len({e.video_files[key] for e in reader.episodes}) == 1
    offsets = [e.from_timestamps[key] for e in reader.episodes]
    assert offsets == sorted(offsets) and offsets[1] > 0


def test_every_frame_matches_lerobot_dataset(tiny_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = LeRobotReader.open(tiny_dataset)
    ds = LeRobotDataset("local/tiny", root=tiny_dataset, video_backend="pyav")
    for key, size in TINY_CAMERAS.items():
        frames = decode_all(reader, key)
        assert frames.shape == (sum(TINY_LENGTHS), *size, 3)
        for i in range(len(frames)):
            assert np.array_equal(frames[i], lerobot_frame(ds, i, key)), f"{key} frame {i}"
        # The content identifies the frame: the square sits where index i put it (so a shifted
        # alignment could not pass the equality above by accident).
        shift = 7 * list(TINY_CAMERAS).index(key)
        for i in (0, 12, 13, 42):
            x, y = square_center(i, size, shift)
            assert frames[i][int(y), int(x)].mean() > 120, f"{key} frame {i} has no square at ({x}, {y})"


def test_real_dataset_frames_match_lerobot_dataset(lingzu):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = LeRobotReader.open(lingzu)
    assert [c.key for c in reader.cameras] == ["image"]
    assert (reader.cameras[0].height, reader.cameras[0].width) == (480, 640)
    ds = LeRobotDataset("local/lingzu", root=lingzu, video_backend="pyav")
    for ep in reader.episodes[:3]:
        frames = np.concatenate(list(reader.iter_frames(ep, "image")))
        assert len(frames) == ep.length
        for offset in (0, 1, ep.length // 2, ep.length - 1):
            assert np.array_equal(frames[offset], lerobot_frame(ds, ep.from_index + offset, "image"))
        # neighbouring frames differ, so equality above pins the exact frame
        assert np.abs(frames[0].astype(int) - frames[ep.length // 2]).mean() > 0.1


def test_resized_decoding_keeps_alignment(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    ep = reader.episodes[2]
    full = np.concatenate(list(reader.iter_frames(ep, "observation.images.front")))
    small = np.concatenate(list(reader.iter_frames(ep, "observation.images.front", size=(24, 32))))
    assert small.shape == (ep.length, 24, 32, 3)
    # Area-averaged downscale of the same frames: close to a 2x2 mean of the full frames.
    pooled = full.reshape(ep.length, 24, 2, 32, 2, 3).mean(axis=(2, 4))
    assert np.abs(pooled - small).mean() < 6


def test_fingerprint_records_what_alignment_depends_on(tiny_dataset):
    fp = LeRobotReader.open(tiny_dataset).fingerprint()
    assert fp["episode_lengths"] == TINY_LENGTHS
    assert fp["cameras"] == {k: list(v) for k, v in TINY_CAMERAS.items()}
    assert fp["codebase_version"] == "v3.0" and fp["fps"] == 10 and fp["digest"].startswith("sha256:")


def test_reader_round_trips_through_plain_data(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    again = LeRobotReader.from_dict(json.loads(json.dumps(reader.to_dict())))
    assert again.fingerprint() == reader.fingerprint()
    ep = again.episodes[1]
    assert np.array_equal(
        np.concatenate(list(again.iter_frames(ep, "observation.images.wrist"))),
        np.concatenate(list(reader.iter_frames(reader.episodes[1], "observation.images.wrist"))),
    )


def test_v2_dataset_names_the_converter(tiny_dataset):
    edit_info(tiny_dataset, codebase_version="v2.1")
    with pytest.raises(DatasetError, match="v2.1.*convert_dataset_v21_to_v30"):
        LeRobotReader.open(tiny_dataset)


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset directory"):
        LeRobotReader.open(tmp_path / "nope")
    with pytest.raises(DatasetError, match="missing meta/info.json"):
        LeRobotReader.open(tmp_path)


def test_metadata_paths_may_not_escape_the_dataset(tiny_dataset):
    edit_info(tiny_dataset, video_path="../../{video_key}/file-{chunk_index:03d}-{file_index:03d}.mp4")
    with pytest.raises(DatasetError, match="points outside the dataset"):
        LeRobotReader.open(tiny_dataset)


def test_missing_video_and_empty_episode_are_named(lingzu):
    (lingzu / "videos/image/chunk-000/file-003.mp4").unlink()
    reader = LeRobotReader.open(lingzu)
    with pytest.raises(
        EpisodeError, match=r"episode 1: video file videos/image/chunk-000/file-003.mp4 is missing"
    ):
        reader.check_episode(reader.episodes[1], ["image"])
    reader.check_episode(reader.episodes[0], ["image"])  # the others are fine

    path = lingzu / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    lengths = table["length"].to_pylist()
    lengths[2] = 0
    pq.write_table(table.set_column(table.schema.get_field_index("length"), "length", [lengths]), path)
    reader = LeRobotReader.open(lingzu)
    with pytest.raises(EpisodeError, match="episode 2: has no frames"):
        reader.check_episode(reader.episodes[2], ["image"])


def test_unreadable_video_is_one_clear_error(lingzu):
    (lingzu / "videos/image/chunk-000/file-004.mp4").write_bytes(b"not a video" * 100)
    reader = LeRobotReader.open(lingzu)
    with pytest.raises(EpisodeError, match=r"episode 2: cannot decode .*file-004.mp4"):
        list(reader.iter_frames(reader.episodes[2], "image"))


def test_unknown_camera_lists_the_cameras(tiny_dataset):
    reader = LeRobotReader.open(tiny_dataset)
    with pytest.raises(
        DatasetError, match="no camera 'top'.*observation.images.front, observation.images.wrist"
    ):
        reader.camera("top")


def test_image_features_are_cameras_too(tmp_path):
    """Datasets stored with use_videos=False keep frames as images in the data parquet."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tests.support.datasets import square_frame

    root = tmp_path / "images"
    features = {
        "cam": {"dtype": "image", "shape": (24, 40, 3), "names": ["height", "width", "channels"]},
        "action": {"dtype": "float32", "shape": (1,), "names": ["a"]},
    }
    ds = LeRobotDataset.create("local/images", fps=5, features=features, root=root, use_videos=False)
    for ep in range(2):
        for t in range(4 + ep):
            ds.add_frame(
                {
                    "cam": square_frame(10 * ep + t, (24, 40)),
                    "action": np.zeros(1, np.float32),
                    "task": "look",
                }
            )
        ds.save_episode()
    ds.finalize()
    reader = LeRobotReader.open(root)
    assert [(c.key, c.kind, c.height, c.width) for c in reader.cameras] == [("cam", "image", 24, 40)]
    again = LeRobotDataset("local/images", root=root)
    for ep in reader.episodes:
        frames = np.concatenate(list(reader.iter_frames(ep, "cam", batch_size=3)))
        assert len(frames) == ep.length
        for t in range(ep.length):
            assert np.array_equal(frames[t], lerobot_frame(again, ep.from_index + t, "cam"))
    small = np.concatenate(list(reader.iter_frames(reader.episodes[0], "cam", size=(12, 20))))
    assert small.shape == (4, 12, 20, 3)
