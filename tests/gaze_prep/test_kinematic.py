"""Kinematic gaze: events from the gripper, targets ahead of the hand, projection through calibration."""

from __future__ import annotations

import json
import re

import numpy as np
import pyarrow as pa
import pytest

from gaze_common.errors import EpisodeError
from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.errors import SourceConfigError
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources import build_source
from gaze_prep.sources.base import EpisodeContext
from gaze_prep.sources.kinematic import check_feature, column, gaze_targets, gripper_events, project
from tests.support.prep import arrays, cli

FRONT, WRIST = "observation.images.front", "observation.images.wrist"
K_FRONT = np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])  # 64 x 48 frames, camera at the origin
OBJECT, PLACE, AWAY = np.array([0.3, -0.1, 2.0]), np.array([-0.2, 0.3, 1.5]), np.array([0.6, 0.6, 2.5])
START = np.array([-0.5, 0.2, 2.0])


def pixel(point: np.ndarray) -> np.ndarray:
    p = K_FRONT @ point
    return p[:2] / p[2]


def trajectory(n: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Reach the object (frames 0-10), grasp at 10, carry to the place site (10-20), release at 20, leave."""
    t = np.arange(n)
    eef = np.where(
        (t <= 10)[:, None],
        START + (OBJECT - START) * (t / 10)[:, None],
        np.where(
            (t <= 20)[:, None],
            OBJECT + (PLACE - OBJECT) * ((t - 10) / 10)[:, None],
            PLACE + (AWAY - PLACE) * ((t - 20) / 9)[:, None],
        ),
    )
    gripper = ((t >= 10) & (t < 20)).astype(np.float32)
    return eef, gripper


@pytest.fixture(scope="module")
def pick_place(tmp_path_factory):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("kin") / "pick"
    wrist_k, wrist_e = "observation.cam1.intrinsics", "observation.cam1.extrinsics"
    features = {
        FRONT: {"dtype": "video", "shape": (48, 64, 3), "names": ["height", "width", "channels"]},
        WRIST: {"dtype": "video", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "observation.eef_pos": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "observation.gripper": {"dtype": "float32", "shape": (1,), "names": ["g"]},
        "observation.object_pos": {"dtype": "float32", "shape": (6,), "names": None},
        wrist_k: {"dtype": "float32", "shape": (9,), "names": None},
        wrist_e: {"dtype": "float32", "shape": (16,), "names": None},
        "action": {"dtype": "float32", "shape": (1,), "names": ["a"]},
    }
    ds = LeRobotDataset.create("local/pick", fps=10, features=features, root=root, use_videos=True)
    eef, gripper = trajectory()
    k_wrist = np.array([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]], np.float32)
    for t in range(len(eef)):
        # the wrist camera rides 0.5 m behind the hand, looking along +z
        e = np.eye(4, dtype=np.float32)
        e[:3, 3] = -(eef[t] - np.array([0, 0, 0.5]))
        ds.add_frame(
            {
                FRONT: np.full((48, 64, 3), 40, np.uint8),
                WRIST: np.full((32, 32, 3), 40, np.uint8),
                "observation.eef_pos": eef[t].astype(np.float32),
                "observation.gripper": gripper[t : t + 1],
                "observation.object_pos": np.concatenate([OBJECT + [0.02, 0, 0], [5.0, 5.0, 5.0]]).astype(
                    np.float32
                ),
                wrist_k: k_wrist.ravel(),
                wrist_e: e.ravel(),
                "action": np.zeros(1, np.float32),
                "task": "pick and place",
            }
        )
    ds.save_episode()
    ds.finalize()
    calibration = {
        FRONT: {"intrinsics": K_FRONT.tolist(), "extrinsics": np.eye(4).tolist()},  # static, inline
        WRIST: {"intrinsics": wrist_k, "extrinsics": wrist_e},  # moving: per-frame features
    }
    (root / "meta" / "cameras.json").write_text(json.dumps(calibration))
    return root


def test_events_and_targets():
    eef, gripper = trajectory()
    events = gripper_events(gripper)
    assert events.tolist() == [10, 20]
    targets = gaze_targets(eef, events, lookahead_frames=3)
    assert np.allclose(targets[:10], OBJECT) and np.allclose(targets[10:20], PLACE)
    assert np.allclose(targets[22], eef[25]) and np.allclose(targets[-1], eef[-1])
    assert gripper_events(np.zeros(5)).size == 0


def test_projection_convention():
    uv, front = project(np.array([OBJECT, [0, 0, -1.0]]), np.stack([K_FRONT] * 2), np.stack([np.eye(4)] * 2))
    assert np.allclose(uv[0], [38, 22]) and front.tolist() == [True, False]


def peak(heat: np.ndarray, frame_hw) -> np.ndarray:
    r, c = np.unravel_index(np.argmax(heat), heat.shape)
    return np.array([(c + 0.5) * frame_hw[1] / heat.shape[1], (r + 0.5) * frame_hw[0] / heat.shape[0]])


def test_gaze_leads_the_hand(pick_place):
    reader = LeRobotReader.open(pick_place)
    source = build_source("kinematic", {"sigma_px": "2", "lookahead": "0.3"})
    source.prepare(reader, [FRONT])
    ctx = EpisodeContext(reader, reader.episode(0))
    gaze = source.predict(ctx, reader.camera(FRONT))
    assert gaze.valid.all() and gaze.heatmaps.shape == (30, 48, 64)
    peaks = np.array([peak(h, (48, 64)) for h in gaze.heatmaps])
    eef, _ = trajectory()
    hand = np.array([pixel(p) for p in eef])
    site = pixel(OBJECT)
    gaze_there = np.flatnonzero(np.linalg.norm(peaks - site, axis=1) < 1.5)
    hand_there = np.flatnonzero(np.linalg.norm(hand - site, axis=1) < 1.5)
    assert gaze_there[0] == 0 and hand_there[0] >= 9  # the eyes are at the grasp site long before the hand
    assert np.linalg.norm(peaks[15] - pixel(PLACE)) < 1.5  # while carrying: looking at the place site


def test_objects_sharpen_the_grasp_target(pick_place):
    reader = LeRobotReader.open(pick_place)
    source = build_source("kinematic", {"sigma_px": "2", "objects": "observation.object_pos"})
    source.prepare(reader, [FRONT])
    gaze = source.predict(EpisodeContext(reader, reader.episode(0)), reader.camera(FRONT))
    assert np.linalg.norm(peak(gaze.heatmaps[3], (48, 64)) - pixel(OBJECT + [0.02, 0, 0])) < 1.0


def test_moving_camera_and_off_screen_targets(pick_place):
    reader = LeRobotReader.open(pick_place)
    source = build_source("kinematic", {"sigma_px": "1"})
    source.prepare(reader, [WRIST])
    gaze = source.predict(EpisodeContext(reader, reader.episode(0)), reader.camera(WRIST))
    # the wrist camera sits 0.5 m behind the hand; on the last frame the target is the hand itself
    # (no event follows, the look-ahead is clamped at the episode's end): the image centre
    assert gaze.valid[-1] and np.linalg.norm(peak(gaze.heatmaps[-1], (32, 32)) - [16, 16]) < 1.5
    # early on the grasp site is 0.8 m to the side at 0.5 m depth: outside the 32 px frame -> invalid, uniform
    assert not gaze.valid[0] and np.ptp(gaze.heatmaps[0]) == 0


def test_annotate_with_kinematic_gaze(pick_place, tmp_path):
    out = tmp_path / "kin"
    cli(
        "annotate", pick_place, "--source", "kinematic", "--output", out, "-o", "sigma_deg=4", "--no-progress"
    )
    assert validate(out, LeRobotReader.open(pick_place).fingerprint()) == []
    assert arrays(out)["valid"][:, 0].all()


def test_missing_calibration_is_named(pick_place, tmp_path):
    reader = LeRobotReader.open(pick_place)
    source = build_source("kinematic")
    source.static = {}
    with pytest.raises(EpisodeError, match="no calibration in meta/cameras.json.*calibration.md"):
        source.predict(EpisodeContext(reader, reader.episode(0)), reader.camera(FRONT))
    source = build_source("kinematic", {"eef": "observation.hand"})
    with pytest.raises(
        SourceConfigError, match="-o eef=observation.hand: meta/info.json declares no feature"
    ):
        source.prepare(reader, [FRONT])  # the planning process: before the job
    worker = LeRobotReader.from_dict(reader.to_dict())  # a worker's reader has no lerobot metadata
    source.prepare(worker, [FRONT])
    with pytest.raises(EpisodeError, match=r"no column 'observation.hand' for kinematic gaze \(-o eef\)"):
        source.predict(EpisodeContext(worker, worker.episode(0)), worker.camera(FRONT))


def test_a_feature_key_reads_and_checks_the_same_values():
    """`column` (reading an episode) and `check_feature` (meta/info.json, before the job) parse a key
    one way: what one accepts the other accepts with the same width; what is malformed both refuse."""
    state = pa.array([[float(i + 10 * r) for i in range(8)] for r in range(2)], pa.list_(pa.float32()))
    table = pa.table({"observation.state": state})
    features = {"observation.state": {"dtype": "float32", "shape": [8]}, "video": {"dtype": "video"}}
    for key, values in {
        "observation.state[2]": [2],
        "observation.state[1:4]": [1, 2, 3],
        "observation.state[5:]": [5, 6, 7],
        "observation.state": list(range(8)),
    }.items():
        assert column(table, key)[0].tolist() == values, key
        check_feature(features, "gripper", key, len(values))
    refused = {
        "observation.state[-1]": "with 0 <= i < j",
        "observation.state[3:3]": "with 0 <= i < j",
        "observation.state[a]": "(integers)",
        "observation.state[2": "with 0 <= i < j",
    }
    for key, why in refused.items():
        with pytest.raises(SourceConfigError, match=re.escape(why)):
            column(table, key)
        with pytest.raises(SourceConfigError, match=re.escape(f"-o eef={key}: a slice is FEATURE[i]")):
            check_feature(features, "eef", key)
    checks = {
        (
            "eef",
            "observation.state[6:]",
            3,
        ): "-o eef=observation.state[6:]: 2 value(s) per frame, expected 3; "
        "pass a slice that has them, e.g. -o eef=observation.state[0:3]",
        ("eef", "observation.state[7:10]", 3): "'observation.state' has 8 values per frame (indices 0 to 7)",
        ("eef", "video[0:3]", 3): "meta/info.json declares a video feature, 'video' (numeric features: "
        "observation.state)",
        ("objects", "observation.state[0:4]", None): "4 value(s) per frame, expected a multiple of 3",
    }
    for (option, key, width), message in checks.items():
        with pytest.raises(SourceConfigError, match=re.escape(message)):
            check_feature(features, option, key, width, 3 if option == "objects" else 1)
    check_feature({"observation.state": {"dtype": "float32"}}, "eef", "observation.state[0:3]", 3)  # no shape
