"""`gaze-train sim calibrate`: camera calibration of a LIBERO suite, for public LeRobot LIBERO datasets.

Those datasets carry images and an 8-D state (eef position, axis-angle, gripper) but no calibration. The
scene knows it: the agentview camera is static, and the wrist camera is rigidly attached to the hand, so
its pose is written relative to the end effector and recomposed per frame from the state
(data_specs/calibration.md). Pass the file to kinematic gaze with `-o calibration=FILE`.
"""

from __future__ import annotations

import numpy as np

from gaze_common.camera import pose_matrix


def calibrate(
    suite: str, size: int = 256, cameras: dict[str, str] | None = None, task_index: int = 0
) -> dict:
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.libero_env import LiberoEnv

    env = LiberoEnv(SceneSettings(f"{suite}:{task_index}", cameras, size=size))
    obs = env.reset(0)
    world_eef = pose_matrix(
        obs["state"][None, :3].astype(np.float64), obs["state"][None, 3:6].astype(np.float64)
    )[0]
    out = {}
    for key, scene_camera in env.cameras.items():
        intrinsics, extrinsics = env.calibration(key)
        if scene_camera.startswith("robot0_eye_in_hand"):
            camera_in_eef = np.linalg.inv(world_eef) @ np.linalg.inv(extrinsics)
            ext = {"camera_in_eef": camera_in_eef.round(8).tolist(), "eef_pose": "observation.state[0:6]"}
        else:
            ext = extrinsics.round(8).tolist()
        out[key] = {"intrinsics": intrinsics.round(6).tolist(), "extrinsics": ext}
    env.close()
    return out
