"""LIBERO scenes through hf-libero: offline set-up, lerobot's image convention, calibration that lands on
the objects, and the suite calibration file for public datasets (slow: building a LIBERO scene ~15 s)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from gaze_prep.sources.kinematic import pose_matrix, project

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"


@pytest.fixture(scope="module")
def libero_env(tmp_path_factory):
    os.environ["LIBERO_CONFIG_PATH"] = str(tmp_path_factory.mktemp("libero-config"))
    from gaze_train.sim.env import LiberoEnv

    env = LiberoEnv("libero_spatial:0", size=96)
    yield env
    env.close()


def test_scene_and_calibration_land_on_the_objects(libero_env):
    obs = libero_env.reset(0)
    assert libero_env.instruction.startswith("pick up the black bowl") and obs["state"].shape == (8,)
    image = obs[AGENT]
    k, e = libero_env.calibration(AGENT)
    (bowl, plate), front = project(obs["objects"], np.stack([k, k]), np.stack([e, e]))
    assert front.all()
    bowl_px = image[int(bowl[1]), int(bowl[0])].astype(int)
    plate_px = image[int(plate[1]), int(plate[0])].astype(int)
    assert bowl_px.mean() < 80, f"black bowl pixel is {bowl_px}"
    assert plate_px.mean() > 140, f"white plate pixel is {plate_px}"
    # lerobot's convention mirrors columns; the calibration knows it (negative fx)
    assert k[0, 0] < 0 < k[1, 1]


def test_suite_calibration_recomposes_the_wrist_camera(libero_env, tmp_path):
    from gaze_train.sim.calibrate import calibrate

    cal = calibrate("libero_spatial", size=96)
    assert set(cal) == {AGENT, WRIST}
    assert np.allclose(cal[AGENT]["extrinsics"], libero_env.calibration(AGENT)[1], atol=1e-6)
    libero_env.reset(3)
    for _ in range(4):
        obs = libero_env.step(np.array([0.5, -0.3, 0.2, 0, 0, 0.2, -1], np.float32))
    state = obs["state"].astype(np.float64)[None]
    world_cam = pose_matrix(state[:, :3], state[:, 3:6])[0] @ np.asarray(
        cal[WRIST]["extrinsics"]["camera_in_eef"]
    )
    assert np.allclose(np.linalg.inv(world_cam), libero_env.calibration(WRIST)[1], atol=1e-3)


def test_missing_assets_name_the_extra(tmp_path):
    code = "from gaze_train.sim.env import setup_libero; setup_libero()"
    env = {**os.environ, "LIBERO_ASSETS": str(tmp_path / "none"), "LIBERO_CONFIG_PATH": str(tmp_path)}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert result.returncode != 0 and "install the libero extra" in result.stderr
    assert not (tmp_path / "config.yaml").exists()


def test_calibration_file_is_json(libero_env, tmp_path):
    from typer.testing import CliRunner

    from gaze_train.cli import app

    out = tmp_path / "cameras.json"
    result = CliRunner().invoke(
        app, ["sim", "calibrate", "--suite", "libero_spatial", "--out", str(out), "--size", "96"]
    )
    assert result.exit_code == 0, result.stdout
    assert json.loads(out.read_text())[WRIST]["extrinsics"]["eef_pose"] == "observation.state[0:6]"


def test_libero_spatial_demonstration_records_and_replays(libero_env, tmp_path):
    from typer.testing import CliRunner

    from gaze_train.cli import app

    out = tmp_path / "spatial1"
    runner = CliRunner()
    result = runner.invoke(
        app,
        [
            "sim",
            "record",
            "--task",
            "libero_spatial:1",
            "--episodes",
            "1",
            "--out",
            str(out),
            "--size",
            "64",
            "--no-progress",
        ],
    )
    assert result.exit_code == 0, result.stdout + result.stderr
    meta = json.loads((out / "meta" / "sim.json").read_text())
    assert (
        meta["episodes"][0]["instruction"]
        == "pick up the black bowl next to the ramekin and place it on the plate"
    )
    replay = runner.invoke(app, ["sim", "replay", str(out)])
    assert replay.stdout.strip().splitlines()[-1] == "success rate: 100.0% (1/1)"
