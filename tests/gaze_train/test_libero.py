"""LIBERO scenes through hf-libero: offline set-up, lerobot's image convention, calibration that lands on
the objects, and the suite calibration file for public datasets (slow: building a LIBERO scene ~15 s)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gaze_common.camera import pose_matrix
from gaze_prep.sources.kinematic import project
from tests.support.rendering import needs_gl

pytestmark = needs_gl

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"


@pytest.fixture(scope="module")
def libero_config(tmp_path_factory):
    os.environ["LIBERO_CONFIG_PATH"] = str(tmp_path_factory.mktemp("libero-config"))


@pytest.fixture(scope="module")
def libero_env(libero_config):
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.libero_env import LiberoEnv

    env = LiberoEnv(SceneSettings("libero_spatial:0", size=96))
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


def test_suite_calibration_file_recomposes_the_wrist_camera(libero_env, tmp_path):
    """`gaze-train sim calibrate` writes the suite's calibration as JSON; what it wrote puts the static
    camera where the scene has it and recomposes the wrist camera from the state. (One calibration: each
    builds its own LIBERO scene.)"""
    from typer.testing import CliRunner

    from gaze_train.cli import app

    out = tmp_path / "cameras.json"
    result = CliRunner().invoke(
        app, ["sim", "calibrate", "--suite", "libero_spatial", "--out", str(out), "--size", "96"]
    )
    assert result.exit_code == 0, result.stdout
    cal = json.loads(out.read_text())
    assert cal[WRIST]["extrinsics"]["eef_pose"] == "observation.state[0:6]"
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
    code = "from gaze_train.sim.libero_env import setup_libero; setup_libero()"
    env = {**os.environ, "LIBERO_ASSETS": str(tmp_path / "none"), "LIBERO_CONFIG_PATH": str(tmp_path)}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert result.returncode != 0 and "install the libero extra" in result.stderr
    assert not (tmp_path / "config.yaml").exists()


def test_sampled_scenes_are_seeded_and_never_the_benchmarks(libero_env):
    """Recording's scenes: drawn from the task's placement regions, the same for the same seed (resets
    in between included), different across seeds, and none of them a benchmark init state."""
    from gaze_train.sim.libero_env import same_scene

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
    from gaze_train.evaluation.results import EpisodeJob
    from gaze_train.evaluation.splits import overlapping_jobs
    from gaze_train.sim.libero_env import benchmark_init_states
    from gaze_train.sim.meta import SimMeta

    bench = benchmark_init_states("libero_spatial:2")
    jobs = [EpisodeJob("libero_spatial:2", k, False) for k in range(4)]
    jobs.append(EpisodeJob("libero_spatial:3", 2, False))
    scene = {"cameras": {}, "size": 64, "control_freq": 20, "max_steps": 280}
    sampled = {"task": "libero_spatial", "tasks": ["libero_spatial:2"], "scenes": "sampled"} | scene
    sampled["episodes"] = [{"episode_index": 0, "task": "libero_spatial:2", "seed": 0}]
    sampled["episodes"][0]["init_state"] = bench[2].tolist()
    assert overlapping_jobs(jobs, SimMeta.from_json(sampled)) == [jobs[2]]  # the task's own init state 2
    moved = bench[2].copy()
    moved[10] += 0.01  # the same layout with one object 1 cm away is another scene
    sampled["episodes"][0]["init_state"] = moved.tolist()
    assert overlapping_jobs(jobs, SimMeta.from_json(sampled)) == []
    legacy = {"task": "libero_spatial:2", "episodes": [{"episode_index": 0, "seed": 51}]} | scene
    assert overlapping_jobs(jobs, SimMeta.from_json(legacy)) == [jobs[1]]  # on init state 51 % 50


@pytest.fixture(scope="module")
def spatial_demo(libero_config, libero_recording, tmp_path_factory):
    """This module's copy of the session's LIBERO-Spatial task-1 recording (conftest), which its tests
    annotate."""
    return shutil.copytree(libero_recording, tmp_path_factory.mktemp("libero") / "spatial1")


@pytest.mark.slow
def test_libero_spatial_demonstration_records_and_replays(spatial_demo):
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from gaze_train.sim.libero_env import benchmark_init_states, same_scene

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


@pytest.mark.slow
@pytest.mark.e2e
@pytest.mark.usefixtures("reset_accelerate")
def test_lerobot_eval_runs_a_gaze_trained_smolvla_export_on_libero(spatial_demo, tmp_path, monkeypatch):
    """lerobot's own evaluation of a gaze-trained policy: `lerobot-train --policy.type=gaze_smolvla` on
    the recorded LIBERO-Spatial task-1 demonstration, `gaze-train export`, then stock `lerobot-eval
    --env.type=libero` on that task for one episode capped at 3 steps, the env's cameras mapped to the
    dataset's names; lerobot writes its eval_info.json (and the episode's video). lerobot-train runs
    in-process (its own main; starting the installed command is test_plugin_smolvla's, and costs ~50 s
    of imports), lerobot-eval as the installed command."""
    pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
    import av
    import pyarrow.parquet as pq
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from tests.support.prep import cli
    from tests.support.tiny_vlm import write_tiny_smolvlm

    sidecar = spatial_demo / "gaze" / "kinematic-8-pad-bottomright"  # SmolVLA's 8x8 grid and geometry
    cli(
        "annotate", spatial_demo, "--source", "kinematic", "-o", "objects=observation.object_pos",
        "--patch-grid", "8", "--geometry", "pad-bottomright", "--workers", "1", "--output", sidecar,
        "--no-progress",
    )  # fmt: skip
    tasks = list(pq.read_table(spatial_demo / "meta" / "tasks.parquet").to_pandas().index.astype(str))
    vlm = write_tiny_smolvlm(tmp_path / "vlm", tasks)
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    env.setdefault("MUJOCO_GL", "egl")

    def run(*command: str) -> subprocess.CompletedProcess:
        done = subprocess.run(command, capture_output=True, text=True, env=env, cwd=tmp_path, timeout=900)
        assert done.returncode == 0, done.stderr[-3000:]
        return done

    from lerobot.scripts import lerobot_train

    out = tmp_path / "train"
    monkeypatch.setattr(sys, "argv", [
        "lerobot-train", "--policy.type=gaze_smolvla", f"--policy.vlm_model_name={vlm}",
        "--policy.load_vlm_weights=false", "--policy.train_expert_only=false",
        f"--policy.gaze_sidecar={sidecar}", "--policy.gaze_lambda=0.1", "--policy.push_to_hub=false",
        "--dataset.repo_id=local/libero", f"--dataset.root={spatial_demo}", "--steps=2", "--batch_size=2",
        f"--output_dir={out}", "--num_workers=0",
    ])  # fmt: skip
    lerobot_train.main()
    exported = tmp_path / "smolvla"
    result = CliRunner().invoke(app, ["export", str(out), "--out", str(exported)])
    assert result.exit_code == 0, result.output
    run(sys.executable, "-m", "gaze_train.sim.libero_setup")  # what make install runs

    mapping = '{"agentview_image": "image", "robot0_eye_in_hand_image": "wrist_image"}'
    report = tmp_path / "eval"
    run(
        str(bin_dir / "lerobot-eval"), f"--policy.path={exported}", "--policy.device=cpu",
        "--env.type=libero", "--env.task=libero_spatial", "--env.task_ids=[1]", "--env.episode_length=3",
        f"--env.camera_name_mapping={mapping}", "--env.observation_height=64", "--env.observation_width=64",
        "--env.hard_reset=false", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={report}",
    )  # fmt: skip
    info = json.loads((report / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    (task,) = info["per_task"]
    assert (task["task_group"], task["task_id"]) == ("libero_spatial", 1)
    assert len(task["metrics"]["successes"]) == 1
    (video,) = task["metrics"]["video_paths"]
    with av.open(video) as container:  # one frame per step: the episode ran the policy's 3 actions
        assert sum(1 for _ in container.decode(video=0)) == 3

    # The mapping is needed: lerobot's env calls the wrist camera image2, and lerobot-eval refuses a
    # policy whose cameras the env does not offer.
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.policies.utils import validate_visual_features_consistency

    policy = PreTrainedConfig.from_pretrained(exported)
    mapped = LiberoEnvConfig(task="libero_spatial", camera_name_mapping=json.loads(mapping))
    validate_visual_features_consistency(policy, env_to_policy_features(mapped))
    with pytest.raises(ValueError, match="wrist_image"):
        validate_visual_features_consistency(
            policy, env_to_policy_features(LiberoEnvConfig(task="libero_spatial"))
        )
