"""Simulation: scenes render on CPU, calibration projects onto the right pixels, the recorder writes a
real LeRobot dataset that replays to 100 %, and kinematic gaze on it leads the hand."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from gaze_common.lerobot_io import LeRobotReader
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources.kinematic import project
from tests.support.prep import arrays, cli
from tests.support.rendering import needs_gl
from tests.support.train import one_line, train_cli

pytestmark = needs_gl

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"


@pytest.fixture(scope="module")
def lift_env():
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(SceneSettings("lift", size=96))
    yield env
    env.close()


def test_scene_renders_upright_and_projection_hits_the_cube(lift_env):
    obs = lift_env.reset(3)
    image = obs[AGENT]
    assert image.shape == (96, 96, 3) and image.dtype == np.uint8
    k, e = lift_env.calibration(AGENT)
    uv, in_front = project(obs["objects"][:1], k[None], e[None])
    (u, v) = uv[0]
    assert in_front[0] and 0 <= u < 96 and 0 <= v < 96
    r, g, b = image[int(v), int(u)].astype(int)
    # red dominates on the cube's lit and shaded faces alike; the table and the robot are grey
    assert r > 60 and r > 1.8 * g and r > 1.8 * b, (
        f"pixel ({u:.0f}, {v:.0f}) is {image[int(v), int(u)]}, not the red cube"
    )
    # the table is below the cube: upright images have it in the lower part of the frame
    assert image[90].mean() > image[2].mean() - 40


def test_wrist_camera_moves_with_the_hand(lift_env):
    lift_env.reset(0)
    _, e0 = lift_env.calibration(WRIST)
    for _ in range(5):
        lift_env.step(np.array([1, 0, 0, 0, 0, 0, -1], np.float32))
    _, e1 = lift_env.calibration(WRIST)
    assert not np.allclose(e0, e1)
    _, a0 = lift_env.calibration(AGENT)
    assert np.allclose(a0, lift_env.calibration(AGENT)[1])  # agentview is static


def test_fast_rendering_drops_multisampling_and_keeps_the_scene(lift_env):
    """`fast` remakes the render context without multisampling (the context MuJoCo actually uses, not
    only the model's setting) and turns reflections off; the scene and its layout stay the same."""
    import mujoco

    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    full_ctx = lift_env.sim._render_context_offscreen
    assert full_ctx.con.offSamples > 0 and full_ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 1
    full = lift_env.reset(3)[AGENT].astype(float)
    fast_env = RobosuiteEnv(SceneSettings("lift", size=96, quality="fast"))
    try:
        ctx = fast_env.sim._render_context_offscreen
        assert ctx.con.offSamples == 0 and ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
        fast = fast_env.reset(3)[AGENT].astype(float)
    finally:
        fast_env.close()
    difference = np.abs(full - fast)
    assert difference.max() > 0  # other images: this is why eval follows the dataset's quality
    assert difference.mean() < 8  # the same scene from the same camera, edges aside


def test_a_camera_the_scene_lacks_is_one_line_that_names_the_scenes_cameras():
    """`sim record --cameras KEY=nocam` (and eval on such a dataset) was robosuite's traceback."""
    from gaze_train.errors import SimError
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    with pytest.raises(SimError, match=r"^lift: the scene has no camera 'nocam' \(it has .*agentview") as err:
        RobosuiteEnv(SceneSettings("lift", {AGENT: "agentview", WRIST: "nocam"}, size=32))
    assert "robot0_eye_in_hand" in str(err.value) and "--cameras KEY=SCENE_CAMERA" in str(err.value)


def test_tasks_and_language():
    from gaze_train.sim.robosuite_env import resolve_task

    assert resolve_task("pickplace", seed=2).instruction == "put the cereal in its bin"
    assert resolve_task("pickplace:can").target == "can"
    with pytest.raises(Exception, match="unknown task 'push'"):
        resolve_task("push")


def record_lift(out):
    """Two scripted lift episodes at 64 px from seed 5."""
    return train_cli(
        "sim",
        "record",
        "--task",
        "lift",
        "--episodes",
        "2",
        "--out",
        out,
        "--size",
        "64",
        "--seed",
        "5",
        "--no-progress",
    )


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "lift"
    result = record_lift(out)
    assert "kept 2 of" in result.stdout
    return out


def test_recorded_dataset_is_a_lerobot_dataset(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/lift", root=recorded, video_backend="pyav")
    item = ds[3]
    assert item[AGENT].shape == (3, 64, 64) and item["observation.state"].shape == (8,)
    assert item["task"] == "pick up the red cube"
    meta = json.loads((recorded / "meta" / "sim.json").read_text())
    assert [e["seed"] for e in meta["episodes"]] == [5, 6]
    cams = json.loads((recorded / "meta" / "cameras.json").read_text())
    assert set(cams) == {AGENT, WRIST}


def test_replay_reproduces_every_episode(recorded):
    lines = train_cli("sim", "replay", recorded).stdout.strip().splitlines()
    assert lines[-1] == "success rate: 100.0% (2/2)"
    assert train_cli("sim", "replay", recorded, "--episodes", "1:").stdout.splitlines() == [
        "episode 1: success",
        "success rate: 100.0% (1/1)",
    ]
    # a selection that names no recorded episode, or is no selection, is one line (it was a traceback,
    # or "0/0" for an episode the dataset does not have)
    for bad, why in (("7", r"episode\(s\) \[7\] not in the dataset"), ("0-1", "use indices and ranges")):
        result = train_cli("sim", "replay", recorded, "--episodes", bad, expect=2)
        assert re.fullmatch(f"error: --episodes '{bad}': .*{why}.*", one_line(result)), result.stderr


def test_kinematic_gaze_on_recorded_data_leads_the_gripper(recorded, tmp_path):
    out = tmp_path / "kin"
    cli("annotate", recorded, "--source", "kinematic", "--output", out, "--window", "0", "--no-progress")
    assert validate(out, LeRobotReader.open(recorded).fingerprint()) == []
    reader = LeRobotReader.open(recorded)
    ep = reader.episode(0)
    table = reader.episode_table(ep)
    eef = np.asarray(table["observation.eef_pos"].to_pylist())
    cube = np.asarray(table["observation.object_pos"].to_pylist())[0]
    k = np.asarray(table["observation.cam0.intrinsics"].to_pylist()).reshape(-1, 3, 3)
    e = np.asarray(table["observation.cam0.extrinsics"].to_pylist()).reshape(-1, 4, 4)
    cube_px = project(cube[None], k[:1], e[:1])[0][0]
    hand_px = project(eef, k, e)[0]
    grid = arrays(out)["patches"][ep.from_index : ep.to_index, 0].reshape(-1, 16, 16)
    peak = np.stack(np.unravel_index(grid.reshape(len(grid), -1).argmax(1), (16, 16)), axis=1)[:, ::-1]
    peak_px = (peak + 0.5) * 64 / 16
    gaze_on_cube = np.flatnonzero(np.linalg.norm(peak_px - cube_px, axis=1) < 6)
    hand_on_cube = np.flatnonzero(np.linalg.norm(hand_px - cube_px, axis=1) < 6)
    gripper = np.asarray(table["observation.gripper"].to_pylist()).reshape(ep.length, -1)[:, 0]
    grasp = int(np.flatnonzero(gripper > 0)[0])
    assert gaze_on_cube[0] == 0  # the eyes are on the cube from the first frame
    assert hand_on_cube[0] > 5 and gaze_on_cube[0] < hand_on_cube[0] <= grasp + 1


def test_record_refuses_an_existing_directory(tmp_path):
    result = train_cli("sim", "record", "--task", "lift", "--episodes", "1", "--out", tmp_path, expect=2)
    assert "exists" in result.stderr


def test_recording_is_repeatable_for_a_seed(recorded, tmp_path):
    """Same seeds, same scenes, same episodes kept. Trajectories agree to about a millimetre, not to the
    bit: robosuite 1.4 + MuJoCo differ at the 1e-3 level between processes (seen with one BLAS thread
    and without rendering too), which contact dynamics then amplify. Within one process, resets are
    exact (the gripper's accumulated command is cleared at reset)."""
    again = tmp_path / "again"
    record_lift(again)
    first, second = (json.loads((d / "meta" / "sim.json").read_text())["episodes"] for d in (recorded, again))
    assert [e["seed"] for e in first] == [e["seed"] for e in second]
    a, b = LeRobotReader.open(recorded), LeRobotReader.open(again)
    for ep in range(2):
        sa = np.asarray(a.episode_table(a.episode(ep))["observation.state"].to_pylist())
        sb = np.asarray(b.episode_table(b.episode(ep))["observation.state"].to_pylist())
        n = min(len(sa), len(sb))
        assert abs(len(sa) - len(sb)) <= 2 and np.abs(sa[:n, :3] - sb[:n, :3]).max() < 0.01


def test_resets_are_exact_within_a_process():
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.experts import run_expert
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(SceneSettings("lift", render=False))
    runs = []
    for _ in range(2):
        states: list[np.ndarray] = []
        run_expert(env, 7, on_step=lambda obs, action, states=states: states.append(obs["state"].copy()))
        runs.append(np.array(states))
    assert np.array_equal(runs[0], runs[1])
