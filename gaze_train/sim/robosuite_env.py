"""robosuite 1.4 scenes (Panda, OSC_POSE delta control): `lift`, `stack`, `pick`, `pickplace`.

`pick` is the Stack scene's two cubes with an instruction that names one of them; `pickplace` moves one
object of the PickPlace scene into its bin. Without a `:<colour>` / `:<object>` the seed picks it, so
language decides the target. robosuite places objects with numpy's global RNG: the seed is the scene.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from gaze_train.errors import SimError
from gaze_train.sim.env import SceneSettings, SimEnv, TaskSpec
from gaze_train.sim.tasks import RobosuiteTask, TaskName

MAX_STEPS = 300


def resolve_task(name: str, seed: int = 0) -> TaskSpec:
    """A robosuite task name (`gaze_train.sim.tasks`) for an episode of `seed` -> its environment."""
    task = TaskName.parse(name)
    target = task.target_for(seed)
    if task.robosuite is RobosuiteTask.lift:
        return TaskSpec(name, "Lift", "pick up the red cube")
    if task.robosuite is RobosuiteTask.stack:
        return TaskSpec(name, "Stack", "stack the red cube on the green cube")
    if task.robosuite is RobosuiteTask.pick:  # the Stack scene's two cubes; the instruction names one
        return TaskSpec(name, "Stack", f"pick up the {target} cube", target=target)
    if task.robosuite is RobosuiteTask.pickplace:
        return TaskSpec(name, "PickPlace", f"put the {target} in its bin", {"single_object_mode": 0}, target)
    raise SimError(f"{name}: a LIBERO task, not a robosuite one (build it with make_env)")


class RobosuiteEnv(SimEnv):
    """A robosuite task with offscreen cameras (`SceneSettings`; the scene follows the seed alone)."""

    def __init__(self, settings: SceneSettings):
        super().__init__(settings, settings.max_steps or MAX_STEPS)

    def _resolve(self, seed: int) -> TaskSpec:
        return resolve_task(self.task, seed)

    def _build(self) -> Any:
        import robosuite as suite
        from robosuite.controllers import load_controller_config

        return suite.make(
            self.spec.env_name,
            robots="Panda",
            controller_configs=load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=self.render,
            use_camera_obs=self.render,
            camera_names=list(self.cameras.values()),
            camera_heights=self.size,
            camera_widths=self.size,
            control_freq=self.control_freq,
            horizon=self.max_steps,
            reward_shaping=False,
            ignore_done=True,
            hard_reset=False,
            **self.spec.env_kwargs,
        )

    def reset(self, seed: int, init_state: np.ndarray | None = None) -> dict:
        """Deterministic for a seed: robosuite 1.4 places objects with numpy's global RNG (`init_state`
        is for LIBERO scenes; robosuite ones are their seed)."""
        self.spec = self._resolve(seed)  # pickplace: the seed picks the object to move
        np.random.seed(seed)
        with self._drawing(True):
            self.obs = self.env.reset()
        self._clear_gripper_command()
        self.steps = 0
        return self.observation()

    def success(self) -> bool:
        # pick: the named cube's centre more than 4 cm above the table top. Resting, the centre is at the
        # half size (red 2 cm, green 2.5 cm), so this is a lift of 2 cm (red) or 1.5 cm (green).
        task = self.task_name.robosuite
        if task is RobosuiteTask.pick:
            table = self.env.model.mujoco_arena.table_offset[2]
            return bool(self.object_positions()[0][2] > table + 0.04)
        ok = bool(self.env._check_success())
        if task is RobosuiteTask.pickplace:  # only the object the instruction names has to be in its bin
            return bool(self.env.objects_in_bins[self.object_id(self.spec.target)])
        return ok

    def object_id(self, name: str) -> int:
        return [o.name.lower() for o in self.env.objects].index(name)

    def object_positions(self) -> np.ndarray:
        """Task-relevant 3-D points: lift [cube]; stack [cubeA, cubeB]; pick [named cube, other cube];
        pickplace [object, its bin]."""
        o, task = self.obs, self.task_name.robosuite
        if task is RobosuiteTask.lift:
            return np.asarray(o["cube_pos"], np.float64)[None]
        if task in (RobosuiteTask.stack, RobosuiteTask.pick):
            cubes = [o["cubeA_pos"], o["cubeB_pos"]]
            if self.spec.target == "green":  # pick: the named cube first
                cubes.reverse()
            return np.stack(cubes).astype(np.float64)
        i = self.object_id(self.spec.target)
        name = self.env.objects[i].name
        return np.stack([o[f"{name}_pos"], self.env.target_bin_placements[i]]).astype(np.float64)
