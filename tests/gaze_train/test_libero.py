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
from tests.support.rendering import needs_gl

pytestmark = needs_gl

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"


@pytest.fixture(scope="module")
def libero_config(tmp_path_factory):
    os.environ["LIBERO_CONFIG_PATH"] = str(tmp_path_factory.mktemp("libero-config"))


@pytest.fixture(scope="module")
def libero_env(libero_config):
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


def test_sampled_scenes_are_seeded_and_never_the_benchmarks(libero_env):
    """Recording's scenes: drawn from the task's placement regions, the same for the same seed (resets
    in between included), different across seeds, and none of them a benchmark init state."""
    from gaze_train.sim.env import same_scene

    env = libero_env
    env.scenes = "sampled"
    try:
        states = {}
        for seed in (5, 6, 5):
            env.reset(seed)
            states.setdefault(seed, []).append(env.initial_state.copy())
            assert not env.overlaps_benchmark
    finally:
        env.scenes = "benchmark"
    (a, again), (b,) = states[5], states[6]
    assert same_scene(a, again[None]).all() and np.abs(a - again).max() == 0
    assert not same_scene(a, b[None]).any() and np.abs(a - b).max() > 0.005  # objects moved by mm-cm
    assert not same_scene(a, env.init_states).any() and not same_scene(b, env.init_states).any()
    env.reset(3)  # benchmark scenes are the init file's states
    assert same_scene(env.initial_state, env.init_states).tolist() == [i == 3 for i in range(50)]


def test_split_check_finds_benchmark_scenes_in_training_data():
    from gaze_train.sim.env import benchmark_init_states
    from gaze_train.splits import overlapping_jobs

    bench = benchmark_init_states("libero_spatial:2")
    jobs = [{"task": "libero_spatial:2", "seed": k} for k in range(4)]
    jobs.append({"task": "libero_spatial:3", "seed": 2})
    sampled = {"task": "libero_spatial", "scenes": "sampled", "episodes": []}
    sampled["episodes"] = [{"task": "libero_spatial:2", "seed": 0, "init_state": bench[2].tolist()}]
    assert overlapping_jobs(jobs, sampled) == [jobs[2]]  # only the task's own init state 2
    moved = bench[2].copy()
    moved[10] += 0.01  # the same layout with one object 1 cm away is another scene
    sampled["episodes"][0]["init_state"] = moved.tolist()
    assert overlapping_jobs(jobs, sampled) == []
    legacy = {"task": "libero_spatial:2", "episodes": [{"seed": 51}]}  # recorded on init state 51 % 50
    assert overlapping_jobs(jobs, legacy) == [jobs[1]]


@pytest.fixture(scope="module")
def spatial_demo(libero_config, tmp_path_factory):
    """A scripted LIBERO-Spatial task-1 demonstration at 64 px, in a sampled scene, rendered fast (what
    `make libero` records on CPU)."""
    from typer.testing import CliRunner

    from gaze_train.cli import app

    out = tmp_path_factory.mktemp("libero") / "spatial1"
    args = ["sim", "record", "--task", "libero_spatial:1", "--episodes", "1", "--out", str(out)]
    result = CliRunner().invoke(app, args + ["--size", "64", "--render-quality", "fast", "--no-progress"])
    assert result.exit_code == 0, result.stdout + result.stderr
    assert "Svt[info]" not in result.stdout + result.stderr
    assert "using task orders" not in result.stdout  # hf-libero's print on building a suite
    return out


@pytest.mark.slow
def test_libero_spatial_demonstration_records_and_replays(spatial_demo):
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from gaze_train.sim.env import benchmark_init_states, same_scene

    meta = json.loads((spatial_demo / "meta" / "sim.json").read_text())
    assert meta["scenes"] == "sampled" and len(meta["episodes"]) == 1 and meta["render_quality"] == "fast"
    bench = benchmark_init_states("libero_spatial:1")
    for e in meta["episodes"]:
        assert e["instruction"] == "pick up the black bowl next to the ramekin and place it on the plate"
        state = np.asarray(e["init_state"])
        assert state.shape == bench.shape[1:] and not same_scene(state, bench).any()
    # the encoder's banners went to the dataset's log, not the terminal
    assert (spatial_demo / "meta" / "record.log").is_file()
    replay = CliRunner().invoke(app, ["sim", "replay", str(spatial_demo)])
    assert replay.stdout.strip().splitlines()[-1] == "success rate: 100.0% (1/1)"


def test_libero_record_fit_eval_on_benchmark_scenes(spatial_demo, tmp_path):
    """The loop on LIBERO: kinematic gaze, a few training steps, evaluation on a benchmark init state
    that no training episode used (checked, and written in the result)."""
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from gaze_train.trainer import fit
    from tests.support.prep import cli
    from tests.support.train import tiny_fit

    sidecar_args = ["--source", "kinematic", "-o", "objects=observation.object_pos", "--patch-grid", "4"]
    cli("annotate", spatial_demo, *sidecar_args, "--no-progress")
    gaze = spatial_demo / "gaze" / "kinematic"
    run = fit(
        tiny_fit(spatial_demo, tmp_path / "run", str(gaze), steps=2, log_every=1, val_episodes=0),
        progress=False,
    )
    args = ["eval", str(run), "--suite", "libero_spatial:1", "--episodes-per-task", "1", "--max-steps", "3"]
    result = CliRunner().invoke(app, args + ["--no-progress"])
    assert result.exit_code == 0, result.stdout + result.stderr
    saved = json.loads((run / "eval" / "eval-libero_spatial-1-standard.json").read_text())
    assert saved["split"] == {
        "checked": True,
        "dataset": str(spatial_demo),
        "overlapping_episodes": 0,
        "overlapping": [],
    }
    assert saved["episodes"][0]["steps"] == 3 and saved["settings"]["size"] == 64
    assert saved["settings"]["render_quality"] == "fast"  # the dataset's, without being asked
    # images rendered another way than the training data's are refused, naming the dataset's quality
    refused = CliRunner().invoke(app, args + ["--render-quality", "full", "--no-progress"])
    assert refused.exit_code != 0
    text = refused.stdout + refused.stderr
    assert "recorded with fast rendering" in text and "Traceback" not in text
