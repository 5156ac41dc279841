"""LIBERO scenes (`libero_spatial:<id>`...), through hf-libero's benchmark and bddl files.

hf-libero is readied offline and without prompts by `gaze_train.sim.libero_setup` (as `make install`
does), so the project and stock lerobot read the same scenes; nothing here touches the environment
variables at import time.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from gaze_train.errors import SimError
from gaze_train.sim.env import SceneSettings, SimEnv, TaskSpec
from gaze_train.sim.meta import SceneSource
from gaze_train.sim.tasks import LiberoSuite, TaskName

SCENE_TOLERANCE = 1e-3  # two flattened states closer than this (max |difference|) are the same scene
SETTLE_STEPS = 10  # steps with the gripper open before an episode's first observation


def setup_libero() -> None:
    """Make `import libero.libero` work offline and without prompts: the assets linked into hf-libero's
    package and LIBERO's config written, as `make install` does (`gaze_train.sim.libero_setup`), so the
    project and stock lerobot read the same scenes."""
    from gaze_train.sim.libero_setup import install

    install()


def same_scene(state: np.ndarray, others: np.ndarray, tol: float = SCENE_TOLERANCE) -> np.ndarray:
    """Which of `others` [N, D] is the scene of `state` [D]: flattened MuJoCo states (time, qpos, qvel)
    compared without their time entry. Sampled placements differ by centimetres, so 1 mm is unambiguous."""
    others = np.atleast_2d(np.asarray(others, np.float64))
    state = np.asarray(state, np.float64)
    if others.shape[1] != state.shape[0]:
        return np.zeros(len(others), bool)
    return np.abs(others[:, 1:] - state[None, 1:]).max(axis=1) < tol


def _libero_task(task: str) -> tuple[LiberoSuite, int]:
    name = TaskName.parse(task)
    if name.libero is None:
        raise SimError(f"{task}: a robosuite task, not a LIBERO one (build it with make_env)")
    return name.libero, name.index


def benchmark_init_states(task: str) -> np.ndarray:
    """The benchmark's fixed init states [50, D] of `<suite>:<id>`, without building its scene."""
    suite, index = _libero_task(task)
    return np.asarray(libero_suite(suite).get_task_init_states(index))


def libero_suite(name: LiberoSuite) -> Any:
    """hf-libero's benchmark object for suite `name`; it prints its task order on stdout, which we drop."""
    import contextlib
    import io

    setup_libero()
    from libero.libero import benchmark

    with contextlib.redirect_stdout(io.StringIO()):
        return benchmark.get_benchmark_dict()[str(name)]()


class LiberoEnv(SimEnv):
    """A LIBERO task (`libero_spatial:<id>`...) with the benchmark's bddl file (`SceneSettings`;
    `max_steps` defaults to the suite's).

    Scenes (`scenes`):
    - `benchmark`: `reset(seed)` uses the benchmark's init state `seed % 50`, so seeds 0..49 are the
      benchmark's own evaluation episodes (what `eval` runs).
    - `sampled`: `reset(seed)` draws fresh object placements from the task's own placement regions (the
      bddl file's regions, through hf-libero's samplers, as LIBERO does when no init state is set), seeded
      and reproducible; `overlaps_benchmark` says whether the draw happens to be a benchmark init state
      (recording skips those). What `sim record` uses.
    Either way `initial_state` is the episode's flattened MuJoCo state before the settling steps, in the
    layout of LIBERO's init files.
    """

    mirror_columns = True

    def __init__(self, settings: SceneSettings):
        self.scenes = settings.scenes
        if self.scenes is SceneSource.seed:
            raise SimError(f"scenes={self.scenes}: expected benchmark or sampled")
        suite_name, self.task_index = _libero_task(settings.task)
        suite = libero_suite(suite_name)
        if self.task_index >= suite.n_tasks:
            raise SimError(f"{settings.task}: {suite_name} has tasks 0..{suite.n_tasks - 1}")
        self.lib_task = suite.get_task(self.task_index)
        self.init_states = suite.get_task_init_states(self.task_index)
        super().__init__(settings, settings.max_steps or suite_name.max_steps)
        # Fixtures (cabinet, stove...) are placed by editing the compiled model's body poses, and objects
        # on a fixture's region are placed from its site positions: a soft reset would place them relative
        # to the previous episode's fixtures. Resets start from the model file's poses, so a seed alone
        # decides the scene.
        import mujoco

        xml_model = mujoco.MjModel.from_xml_string(self.robosuite_env.model.get_xml())
        self._fixture_poses = (xml_model.body_pos.copy(), xml_model.body_quat.copy())
        self.initial_state = np.zeros(0)
        self.overlaps_benchmark = False

    def _resolve(self, seed: int) -> TaskSpec:
        return TaskSpec(self.task, "LIBERO", self.lib_task.language)

    def _build(self) -> Any:
        from libero.libero import get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        bddl = os.path.join(
            get_libero_path("bddl_files"), self.lib_task.problem_folder, self.lib_task.bddl_file
        )
        if self.render:
            return OffScreenRenderEnv(
                bddl_file_name=bddl,
                camera_heights=self.size,
                camera_widths=self.size,
                camera_names=list(self.cameras.values()),
                control_freq=self.control_freq,
                hard_reset=False,  # a hard reset rebuilds the model (~1 s); see _restore_fixtures
            )
        # physics only (replay, experts' success rates): about 10x faster than rendering two cameras
        from libero.libero.envs.env_wrapper import ControlEnv

        return ControlEnv(
            bddl_file_name=bddl,
            use_camera_obs=False,
            has_offscreen_renderer=False,
            camera_names=list(self.cameras.values()),
            control_freq=self.control_freq,
            hard_reset=False,
        )

    @property
    def robosuite_env(self) -> Any:
        return self.env.env

    def _restore_fixtures(self) -> None:
        model = self.sim.model._model
        model.body_pos[:], model.body_quat[:] = self._fixture_poses

    def reset(self, seed: int, init_state: np.ndarray | None = None) -> dict:
        """A benchmark or sampled scene (see the class), or `init_state` (a recorded episode's) when given;
        the fixtures follow the seed either way, as in LIBERO's own evaluation."""
        self._restore_fixtures()
        self.env.seed(seed)
        # Only the last settling step's images are the episode's first observation: the reset, the init
        # state and the other settling steps sample the cameras too (11 renders), but nothing reads them.
        with self._drawing(False):
            self.env.reset()
            self._clear_gripper_command()
            if init_state is not None:
                self.env.set_init_state(np.asarray(init_state, np.float64))
            elif self.scenes == SceneSource.benchmark:  # `scenes` may be reassigned a string: ==, not is
                self.env.set_init_state(self.init_states[seed % len(self.init_states)])
        self.initial_state = self.env.get_sim_state().copy()
        self.overlaps_benchmark = bool(same_scene(self.initial_state, self.init_states).any())
        # Objects are placed slightly above their supports; let them settle, as LIBERO's own evaluation
        # does, before the episode's first observation (these steps are not part of the episode).
        for i in range(SETTLE_STEPS):
            with self._drawing(i == SETTLE_STEPS - 1):
                self.obs, _, _, _ = self.env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        self.steps = 0
        return self.observation()

    def success(self) -> bool:
        return bool(self.env.check_success())

    def object_positions(self) -> np.ndarray:
        names = self.robosuite_env.obj_of_interest
        return np.stack([self.obs[f"{name}_pos"] for name in names]).astype(np.float64)
