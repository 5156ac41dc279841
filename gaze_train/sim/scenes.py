"""`make_env`: the scene for a task name, a robosuite one or a LIBERO one (`gaze_train.sim.tasks`)."""

from __future__ import annotations

from gaze_train.choices import RenderQuality
from gaze_train.sim.env import SimEnv
from gaze_train.sim.meta import SceneSource
from gaze_train.sim.tasks import TaskName


def make_env(
    task: str,
    cameras: dict[str, str] | None = None,
    size: int = 128,
    control_freq: int = 20,
    max_steps: int | None = None,
    render: bool = True,
    seed: int = 0,
    scenes: str = SceneSource.benchmark,
    quality: str = RenderQuality.full,
) -> SimEnv:
    """`scenes`: see LiberoEnv (robosuite scenes follow the seed alone); `quality`: see SimEnv;
    `max_steps`: the benchmark's default when None."""
    if TaskName.parse(task).libero is not None:
        from gaze_train.sim.libero_env import LiberoEnv

        return LiberoEnv(task, cameras, size, control_freq, max_steps, render, seed, scenes, quality)
    from gaze_train.sim.robosuite_env import MAX_STEPS, RobosuiteEnv

    return RobosuiteEnv(task, cameras, size, control_freq, max_steps or MAX_STEPS, render, seed, quality)
