"""lerobot's AV1 encoder leaves a root process real-time; `normal_scheduling` undoes it (gaze_common.process)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from gaze_common.process import normal_scheduling


def encode_a_few_frames(path) -> None:
    """What LeRobotDataset.save_episode does to the calling thread: encode with libsvtav1."""
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libsvtav1", rate=10)
        stream.width, stream.height, stream.pix_fmt = 64, 64, "yuv420p"
        for _ in range(3):
            frame = av.VideoFrame.from_ndarray(np.zeros((64, 64, 3), np.uint8), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def test_normal_scheduling_undoes_the_encoders_real_time_priority(tmp_path):
    encode_a_few_frames(tmp_path / "x.mp4")
    if os.sched_getscheduler(0) == os.SCHED_OTHER:
        pytest.skip("the encoder left this process's scheduler alone (not root): nothing to undo here")
    assert os.sched_getscheduler(0) == os.SCHED_FIFO
    normal_scheduling()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_normal_scheduling_leaves_a_normal_process_normal():
    normal_scheduling()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
