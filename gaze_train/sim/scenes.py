"""`make_env`: the scene for a task name, a robosuite one or a LIBERO one (`gaze_train.sim.tasks`)."""

from __future__ import annotations

from gaze_train.sim.env import SceneSettings, SimEnv
from gaze_train.sim.tasks import TaskName


def make_env(settings: SceneSettings) -> SimEnv:
    """The scene `settings` describe: a LIBERO task's or a robosuite one's."""
    if TaskName.parse(settings.task).libero is not None:
        from gaze_train.sim.libero_env import LiberoEnv

        return LiberoEnv(settings)
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    return RobosuiteEnv(settings)
