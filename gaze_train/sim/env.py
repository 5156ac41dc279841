"""The scene interface both benchmarks share: offscreen images the right way up, an 8-D state in
lerobot's LIBERO convention, camera calibration, and the task's instruction and objects.

`SimEnv` holds what robosuite and LIBERO scenes have in common (LIBERO's environments are robosuite
ones underneath); `gaze_train.sim.robosuite_env` and `gaze_train.sim.libero_env` build their own scenes,
and `gaze_train.sim.scenes.make_env` picks one for a task name.

Images: MuJoCo renders bottom-up; frames are flipped to a top-left origin. Calibration is for the frames
as returned: intrinsics in their pixels, extrinsics world-to-camera with OpenCV axes (x right, y down,
z forward), as data_specs/calibration.md specifies.

Importing this module sets no environment variable: `MUJOCO_GL` is chosen when a scene is built.
"""

from __future__ import annotations

import gc
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaze_train.choices import RenderQuality, choose
from gaze_train.errors import SimError
from gaze_train.sim.meta import SceneSource
from gaze_train.sim.tasks import TaskName


def use_offscreen_gl() -> None:
    """Pick MuJoCo's offscreen GL unless the user chose one: EGL (Mesa llvmpipe on CPU, the GPU driver
    elsewhere), OSMesa when no EGL library is installed. MuJoCo and robosuite read `MUJOCO_GL` when first
    imported, so every scene builder calls this before importing them (not this module's import)."""
    import ctypes.util

    gl = "egl" if ctypes.util.find_library("EGL") or not ctypes.util.find_library("OSMesa") else "osmesa"
    os.environ.setdefault("MUJOCO_GL", gl)


# dataset key -> robosuite camera, following lerobot's LIBERO datasets (agentview + wrist)
DEFAULT_CAMERAS = {
    "observation.images.image": "agentview",
    "observation.images.wrist_image": "robot0_eye_in_hand",
}


@dataclass(frozen=True)
class SceneSettings:
    """How to build a scene: what `make_env`, `RobosuiteEnv` and `LiberoEnv` take.

    Args:
        task: a task name (`gaze_train.sim.tasks`).
        cameras: dataset key -> scene camera name (None: `DEFAULT_CAMERAS`).
        size: square image size in pixels.
        control_freq: policy steps per second.
        max_steps: episode limit (None: the benchmark's, 300 for robosuite tasks, the suite's for LIBERO).
        render: False skips images (replay, physics-only benchmarks).
        seed: the seed the first task spec is resolved with (pickplace: it picks the object).
        scenes: LIBERO: the benchmark's init states or freshly sampled placements (`LiberoEnv`); a
            robosuite scene follows the seed alone.
        quality: how the cameras render (`RenderQuality`); `fast` gives other images than `full`, so a
            policy is evaluated with the quality its dataset was recorded with.
    """

    task: str
    cameras: dict[str, str] | None = None
    size: int = 128
    control_freq: int = 20
    max_steps: int | None = None
    render: bool = True
    seed: int = 0
    scenes: SceneSource = SceneSource.benchmark
    quality: RenderQuality = RenderQuality.full

    def __post_init__(self) -> None:  # callers pass strings from JSON and flags
        object.__setattr__(self, "scenes", choose(SceneSource, self.scenes, "scenes"))
        object.__setattr__(self, "quality", choose(RenderQuality, self.quality, "render quality"))


@dataclass(frozen=True)
class TaskSpec:
    """A task name resolved to a simulator environment and an instruction."""

    name: str
    env_name: str  # robosuite's environment class; "LIBERO" for LIBERO tasks
    instruction: str
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    target: str = ""  # pick / pickplace: the cube or object to move


def fast_rendering(sim: Any) -> None:
    """Render `sim`'s offscreen cameras without multisampling or reflections (`RenderQuality.fast`).

    On a CPU rasteriser (Mesa llvmpipe) a LIBERO camera image costs about as much at 64 px as at 128 px:
    the time goes to 4x multisampling and to drawing the scene twice for the reflective floor, not to
    pixels. MuJoCo sizes the multisample buffers when a render context is made, and robosuite made one
    with the scene, so that context is made again here (as robosuite does when the image size grows).
    """
    import mujoco

    context = sim._render_context_offscreen
    sim.model._model.vis.quality.offsamples = 0
    context.gl_ctx.make_current()
    context.con.free()
    context._set_mujoco_context_and_buffers()
    context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3) of a unit quaternion in robosuite's (x, y, z, w) order."""
    q = np.asarray(quat_xyzw, np.float64)
    w = np.clip(q[3], -1.0, 1.0)
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-8:
        return np.zeros(3)
    return q[:3] / s * 2.0 * np.arccos(w)


class SimEnv:
    """A scene with offscreen cameras, built from `SceneSettings`; subclasses build it (`_build`), name
    its task (`_resolve`), reset it, judge success and list its objects. `max_steps` is the settings'
    limit resolved by the subclass (its benchmark's default when the settings give none)."""

    # How returned frames relate to MuJoCo's bottom-up render: robosuite flips rows; LIBERO's convention
    # (lerobot's LIBERO datasets) flips rows and columns, which mirrors the view left-right.
    mirror_columns = False

    def __init__(self, settings: SceneSettings, max_steps: int):
        use_offscreen_gl()
        self.settings = settings
        self.task = settings.task
        self.task_name = TaskName.parse(settings.task)
        self.quality = settings.quality
        self.spec = self._resolve(settings.seed)
        self.cameras = dict(settings.cameras or DEFAULT_CAMERAS)
        self.size, self.control_freq, self.render = settings.size, settings.control_freq, settings.render
        self.max_steps = max_steps
        refused = ""
        try:
            self.env = self._build()
        except ValueError as exc:
            if not self._unknown_cameras(str(exc)):
                raise
            refused = str(exc)  # raised below, once the half-built scene is no longer referenced
        if refused:
            raise self._camera_refusal(refused)
        if self.render and self.quality is RenderQuality.fast:
            fast_rendering(self.sim)
        self.steps = 0
        self.obs: dict = {}
        self._draw = True  # whether the cameras render during the next simulator call (`_drawing`)
        self.frames_fresh = False  # whether `obs` holds images rendered by the last simulator call
        if self.render:
            with self._drawing(False):  # robosuite calls a new sensor once to learn its shape
                self._gate_cameras()

    def _unknown_cameras(self, refusal: str) -> list[str]:
        """The cameras robosuite's refusal names ("Current sensor for observable X_image is invalid.")."""
        return [cam for cam in self.cameras.values() if f"observable {cam}_image " in refusal]

    def _camera_refusal(self, refusal: str) -> SimError:
        """A camera the scene lacks, as one line naming the cameras it has (or, when they all exist, the
        render failure robosuite reported as a camera's)."""
        gc.collect()  # the half-built scene's render context, freed while EGL is up, not noisily at exit
        self.render = False  # the scene without cameras, built again to list the ones it has
        self.env = self._build()
        have = list(self.sim.model.camera_names)
        self.close()
        missing = [cam for cam in self._unknown_cameras(refusal) if cam not in have]
        if not missing:  # the cameras exist; rendering them failed (e.g. a frame too large for the GPU)
            return SimError(
                f"{self.task}: the cameras could not render {self.size}x{self.size} frames ({refusal})"
            )
        return SimError(
            f"{self.task}: the scene has no camera {missing[0]!r} (it has {', '.join(have)}); "
            "pass --cameras KEY=SCENE_CAMERA,... with those"
        )

    # ------------------------------------------------------------------------- what subclasses give
    def _resolve(self, seed: int) -> TaskSpec:
        """The task's spec for an episode of `seed`."""
        raise NotImplementedError

    def _build(self) -> Any:
        """The simulator environment for `self.spec`."""
        raise NotImplementedError

    def reset(self, seed: int, init_state: np.ndarray | None = None) -> dict:
        """The episode's first observation; the same for the same seed (and `init_state`)."""
        raise NotImplementedError

    def success(self) -> bool:
        raise NotImplementedError

    def object_positions(self) -> np.ndarray:
        """Task-relevant 3-D points [K, 3]."""
        raise NotImplementedError

    @property
    def robosuite_env(self) -> Any:
        """The robosuite environment itself (LIBERO wraps it once more)."""
        return self.env

    # ----------------------------------------------------------------------------------------- loop
    @property
    def sim(self) -> Any:
        return self.robosuite_env.sim

    @property
    def instruction(self) -> str:
        return self.spec.instruction

    def _clear_gripper_command(self) -> None:
        # A soft reset keeps the Panda gripper's accumulated command from the previous episode; clear it
        # so an episode depends on its seed alone (record and replay rely on it).
        for robot in self.robosuite_env.robots:
            robot.gripper.current_action = np.zeros(robot.gripper.dof)

    def _gate_cameras(self) -> None:
        """Let `_drawing` decide whether the camera observables render, without touching their clocks.

        robosuite samples every observable once per step, at the first physics substep (and on forced
        updates at reset), so a step's images show the scene as the previous step left it. Switching an
        observable off and on resets its sampling clock, and rendering explicitly after the step's physics
        shows a later instant: either would give other images than the scene's own. So the observables stay
        on and only their sensor is wrapped: while drawing is off it returns a black placeholder instead of
        rendering, and `observation()` leaves the images out, so a placeholder never reaches a caller.
        """
        from robosuite.utils.observables import sensor

        env = self.robosuite_env
        for cam in self.cameras.values():
            name = f"{cam}_image"
            draw = env._observables[name]._sensor
            blank = np.zeros((self.size, self.size, 3), np.uint8)

            def gated(obs_cache: dict, draw: Any = draw, blank: np.ndarray = blank) -> np.ndarray:
                return draw(obs_cache) if self._draw else blank

            env.modify_observable(name, "sensor", sensor(modality=draw.__modality__)(gated))

    @contextmanager
    def _drawing(self, on: bool) -> Iterator[None]:
        """Simulator calls inside render their cameras only when `on` (and the scene renders at all)."""
        before, self._draw = self._draw, on
        try:
            yield
        finally:
            self._draw = before
        self.frames_fresh = on and self.render

    def step(self, action: np.ndarray, render: bool = True) -> dict:
        """One control step; `render=False` runs its physics without rendering the cameras, and the
        observation then carries no images (state, objects and success are the same either way)."""
        with self._drawing(render):
            self.obs, _, _, _ = self.env.step(np.asarray(action, np.float64))
        self.steps += 1
        return self.observation()

    # ------------------------------------------------------------------------------------- readouts
    def observation(self) -> dict:
        eef = np.asarray(self.obs["robot0_eef_pos"], np.float64)
        state = np.concatenate(
            [eef, axis_angle(self.obs["robot0_eef_quat"]), self.obs["robot0_gripper_qpos"]]
        )
        out = {"state": state.astype(np.float32), "eef_pos": eef, "objects": self.object_positions()}
        if self.frames_fresh:
            for key, cam in self.cameras.items():
                out[key] = self.frame(self.obs[f"{cam}_image"])
        return out

    def scale_lights(self, rgb: tuple[float, float, float]) -> dict:
        """Multiply every light's diffuse colour by `rgb` (relative to the scene's own lights) and return
        the observation rendered again under them."""
        model = self.sim.model
        if not hasattr(self, "_lights"):
            self._lights = model.light_diffuse.copy()
        model.light_diffuse[:] = self._lights * np.asarray(rgb)
        if self.render:  # changed lights show only in a new render of the same state
            with self._drawing(True):
                self.obs = self.robosuite_env._get_observations(force_update=True)
        return self.observation()

    def frame(self, raw: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(raw[::-1, ::-1] if self.mirror_columns else raw[::-1])

    def calibration(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(intrinsics 3x3, world-to-camera 4x4 in OpenCV axes) for the frames of dataset camera `key`."""
        sim = self.sim
        cid = sim.model.camera_name2id(self.cameras[key])
        f = 0.5 * self.size / np.tan(np.radians(sim.model.cam_fovy[cid]) / 2)
        fx = -f if self.mirror_columns else f  # u' = W - u for mirrored frames
        intrinsics = np.array([[fx, 0, self.size / 2], [0, f, self.size / 2], [0, 0, 1.0]])
        # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
        rot = sim.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = rot.T
        extrinsics[:3, 3] = -rot.T @ sim.data.cam_xpos[cid]
        return intrinsics, extrinsics

    def close(self) -> None:
        self.env.close()
