"""Step time of a simulator scene with two cameras: `--render-quality fast` against the scene's own
rendering, and against no cameras at all, measured in one process and one run.

    python bench/render_quality.py [--task libero_spatial:0] [--size 64] [--steps 20] [--rounds 2]

Each round builds the scene once per setting (full, fast, then physics only) and times `--steps` zero-action
steps after a reset; the settings alternate round by round, so drifting CPU clocks hit them alike. Also
prints how far a fast frame is from a full one (mean absolute difference of the agentview image, 0-255):
fast images are other images, which is why `eval` follows the dataset's quality.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()


def step_time(task: str, size: int, steps: int, quality: str | None) -> tuple[float, np.ndarray | None]:
    """Seconds per step (quality None: no cameras) and the last agentview frame."""
    from gaze_train.choices import RenderQuality
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.scenes import make_env

    look = RenderQuality(quality or "full")
    env = make_env(SceneSettings(task, size=size, render=quality is not None, quality=look))
    try:
        obs = env.reset(0)
        start = time.perf_counter()
        for _ in range(steps):
            obs = env.step(np.zeros(7))
        return (time.perf_counter() - start) / steps, obs.get("observation.images.image")
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="libero_spatial:0")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    times: dict[str, list[float]] = {"full": [], "fast": [], "none": []}
    frames: dict[str, np.ndarray] = {}
    for r in range(args.rounds):
        settings = ["full", "fast"] if r % 2 == 0 else ["fast", "full"]
        for quality in [*settings, "none"]:
            dt, frame = step_time(args.task, args.size, args.steps, None if quality == "none" else quality)
            times[quality].append(dt)
            if frame is not None:
                frames[quality] = frame.astype(np.float64)
    full, fast, none = (statistics.median(times[k]) for k in ("full", "fast", "none"))
    print(f"{args.task}, 2 cameras at {args.size} px, {args.steps} steps x {args.rounds} rounds per setting")
    print(f"step: full {full * 1e3:.0f} ms   fast {fast * 1e3:.0f} ms   no cameras {none * 1e3:.0f} ms")
    print(
        f"fast / full: {fast / full:.2f}   frame difference: {np.abs(frames['full'] - frames['fast']).mean():.1f}"
    )


if __name__ == "__main__":
    main()
