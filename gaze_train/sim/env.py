"""One environment layer over robosuite 1.4: offscreen images the right way up, an 8-D state in
lerobot's LIBERO convention, camera calibration, and the task's instruction and objects.

Images: MuJoCo renders bottom-up; frames are flipped to a top-left origin. Calibration is for the frames
as returned: intrinsics in their pixels, extrinsics world-to-camera with OpenCV axes (x right, y down,
z forward), as data_specs/calibration.md specifies.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported; osmesa also works (libosmesa6)

from dataclasses import dataclass, field  # noqa: E402

import numpy as np  # noqa: E402

from gaze_prep.errors import GazePrepError  # noqa: E402

# dataset key -> robosuite camera, following lerobot's LIBERO datasets (agentview + wrist)
DEFAULT_CAMERAS = {
    "observation.images.image": "agentview",
    "observation.images.wrist_image": "robot0_eye_in_hand",
}
PICKPLACE_OBJECTS = ("milk", "bread", "cereal", "can")


@dataclass(frozen=True)
class TaskSpec:
    """A task name resolved to a robosuite environment and an instruction."""

    name: str
    env_name: str
    instruction: str
    env_kwargs: dict = field(default_factory=dict)
    target: str = ""  # pickplace: the object to move


def resolve_task(name: str, seed: int = 0) -> TaskSpec:
    """`lift`, `stack`, `pickplace` (the object follows from the seed: language decides the target)
    or `pickplace:<object>`."""
    base, _, arg = name.partition(":")
    if base == "lift":
        return TaskSpec(name, "Lift", "pick up the red cube")
    if base == "stack":
        return TaskSpec(name, "Stack", "stack the red cube on the green cube")
    if base == "pickplace":
        target = arg or PICKPLACE_OBJECTS[seed % len(PICKPLACE_OBJECTS)]
        if target not in PICKPLACE_OBJECTS:
            raise GazePrepError(f"pickplace:{target}: objects are {', '.join(PICKPLACE_OBJECTS)}")
        return TaskSpec(name, "PickPlace", f"put the {target} in its bin", {"single_object_mode": 0}, target)
    raise GazePrepError(f"unknown task {name!r}: use lift, stack, pickplace or pickplace:<object>")


def axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3) of a unit quaternion in robosuite's (x, y, z, w) order."""
    q = np.asarray(quat_xyzw, np.float64)
    w = np.clip(q[3], -1.0, 1.0)
    s = np.sqrt(max(1.0 - w * w, 0.0))
    if s < 1e-8:
        return np.zeros(3)
    return q[:3] / s * 2.0 * np.arccos(w)


class SimEnv:
    """A robosuite task with offscreen cameras.

    Args:
        task: a task name (see `resolve_task`).
        cameras: dataset key -> scene camera name.
        size: square image size in pixels.
        control_freq: policy steps per second.
        max_steps: episode limit.
        render: False skips images (replay, physics-only benchmarks).
    """

    def __init__(
        self,
        task: str,
        cameras: dict[str, str] | None = None,
        size: int = 128,
        control_freq: int = 20,
        max_steps: int = 300,
        render: bool = True,
        seed: int = 0,
    ):
        import robosuite as suite
        from robosuite.controllers import load_controller_config

        self.task = task
        self.spec = resolve_task(task, seed)
        self.cameras = dict(cameras or DEFAULT_CAMERAS)
        self.size, self.control_freq, self.max_steps, self.render = size, control_freq, max_steps, render
        self.env = suite.make(
            self.spec.env_name,
            robots="Panda",
            controller_configs=load_controller_config(default_controller="OSC_POSE"),
            has_renderer=False,
            has_offscreen_renderer=render,
            use_camera_obs=render,
            camera_names=list(self.cameras.values()),
            camera_heights=size,
            camera_widths=size,
            control_freq=control_freq,
            horizon=max_steps,
            reward_shaping=False,
            ignore_done=True,
            hard_reset=False,
            **self.spec.env_kwargs,
        )
        self.steps = 0
        self.obs: dict = {}

    # ----------------------------------------------------------------------------------------- loop
    def reset(self, seed: int) -> dict:
        """Deterministic for a seed: robosuite 1.4 places objects with numpy's global RNG."""
        self.spec = resolve_task(self.task, seed)  # pickplace: the seed picks the object to move
        np.random.seed(seed)
        self.obs = self.env.reset()
        self.steps = 0
        return self.observation()

    def step(self, action: np.ndarray) -> dict:
        self.obs, _, _, _ = self.env.step(np.asarray(action, np.float64))
        self.steps += 1
        return self.observation()

    def success(self) -> bool:
        ok = bool(self.env._check_success())
        if self.spec.env_name == "PickPlace":  # only the object the instruction names has to be in its bin
            return bool(self.env.objects_in_bins[self.object_id(self.spec.target)])
        return ok

    # ------------------------------------------------------------------------------------- readouts
    def observation(self) -> dict:
        eef = np.asarray(self.obs["robot0_eef_pos"], np.float64)
        state = np.concatenate(
            [eef, axis_angle(self.obs["robot0_eef_quat"]), self.obs["robot0_gripper_qpos"]]
        )
        out = {"state": state.astype(np.float32), "eef_pos": eef, "objects": self.object_positions()}
        if self.render:
            for key, cam in self.cameras.items():
                out[key] = np.ascontiguousarray(
                    self.obs[f"{cam}_image"][::-1]
                )  # bottom-up -> top-left origin
        return out

    def object_id(self, name: str) -> int:
        return [o.name.lower() for o in self.env.objects].index(name)

    def object_positions(self) -> np.ndarray:
        """Task-relevant 3-D points: lift [cube]; stack [cubeA, cubeB]; pickplace [object, its bin]."""
        o = self.obs
        if self.spec.env_name == "Lift":
            return np.asarray(o["cube_pos"], np.float64)[None]
        if self.spec.env_name == "Stack":
            return np.stack([o["cubeA_pos"], o["cubeB_pos"]]).astype(np.float64)
        i = self.object_id(self.spec.target)
        name = self.env.objects[i].name
        return np.stack([o[f"{name}_pos"], self.env.target_bin_placements[i]]).astype(np.float64)

    def calibration(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(intrinsics 3x3, world-to-camera 4x4 in OpenCV axes) for the frames of dataset camera `key`."""
        sim = self.env.sim
        cid = sim.model.camera_name2id(self.cameras[key])
        f = 0.5 * self.size / np.tan(np.radians(sim.model.cam_fovy[cid]) / 2)
        intrinsics = np.array([[f, 0, self.size / 2], [0, f, self.size / 2], [0, 0, 1.0]])
        # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
        rot = sim.data.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        extrinsics = np.eye(4)
        extrinsics[:3, :3] = rot.T
        extrinsics[:3, 3] = -rot.T @ sim.data.cam_xpos[cid]
        return intrinsics, extrinsics

    def close(self) -> None:
        self.env.close()
