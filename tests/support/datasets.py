"""Real LeRobot v3.0 datasets for the tests, and the facts about them the tests check against.

- `build_tiny_dataset`: built with `LeRobotDataset.create`: two cameras of different sizes, four episodes
  that share one mp4 per camera (so per-episode time offsets matter), frames whose content encodes the
  global index (a bright square that moves with it), actions = the square's next position, a constant
  state (so a policy can only learn the actions through its vision).
- `record_libero_args`: the `gaze-train sim record` of the tests' LIBERO demonstrations.
- `LINGZU`: ../shared/datasets/lingzu-teleop-5ep, a dataset from the wild (one 640x480 camera called
  `image`, one episode per file, MPEG-4 video).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

# ../shared/datasets next to the checkout; GAZE_VLA_DATASETS points elsewhere if needed.
SHARED = Path(
    os.environ.get("GAZE_VLA_DATASETS", Path(__file__).resolve().parents[2].parent / "shared" / "datasets")
)
LINGZU = SHARED / "lingzu-teleop-5ep"
TINY_LENGTHS = [12, 7, 15, 9]
TINY_CAMERAS = {"observation.images.front": (48, 64), "observation.images.wrist": (32, 32)}
TINY_FPS = 10


def square_frame(index: int, size: tuple[int, int], shift: int = 0) -> np.ndarray:
    """A dark frame with a bright 8x8 square whose position depends on the global index."""
    h, w = size
    frame = np.full((h, w, 3), 30, np.uint8)
    y = (index * 3 + shift) % (h - 8)
    x = (index * 5 + shift) % (w - 8)
    frame[y : y + 8, x : x + 8] = (230, 200, 60)
    return frame


def square_center(index: int, size: tuple[int, int], shift: int = 0) -> tuple[float, float]:
    """Pixel centre (x, y) of the square drawn by `square_frame`."""
    h, w = size
    return ((index * 5 + shift) % (w - 8) + 4.0, (index * 3 + shift) % (h - 8) + 4.0)


def build_tiny_dataset(root: Path) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        key: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for key, (h, w) in TINY_CAMERAS.items()
    }
    features["observation.state"] = {"dtype": "float32", "shape": (2,), "names": ["x", "y"]}
    features["action"] = {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}
    ds = LeRobotDataset.create("local/tiny", fps=TINY_FPS, features=features, root=root, use_videos=True)
    index = 0
    for ep, length in enumerate(TINY_LENGTHS):
        for _ in range(length):
            frame = {
                key: square_frame(index, size, shift=7 * c)
                for c, (key, size) in enumerate(TINY_CAMERAS.items())
            }
            # A state that says nothing about the frame: the actions can only be read from the images.
            frame["observation.state"] = np.zeros(2, np.float32)
            # Where the square goes next in the front view: actions that the images determine.
            frame["action"] = (
                np.array(square_center(index + 1, TINY_CAMERAS["observation.images.front"]), np.float32) / 64
            )
            frame["task"] = f"move the square ({ep % 2})"
            ds.add_frame(frame)
            index += 1
        ds.save_episode()
    ds.finalize()
    return root


def record_libero_args(out: Path, episodes: int) -> list[str]:
    """`gaze-train sim record` of `libero_recording`'s kind: task 1 from seed 1 (seed 2's scene is solved
    too), 64 px, fast rendering."""
    args = ["sim", "record", "--task", "libero_spatial:1", "--episodes", str(episodes), "--seed", "1"]
    return [*args, "--size", "64", "--render-quality", "fast", "--out", str(out)]
