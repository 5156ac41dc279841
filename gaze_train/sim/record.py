"""`gaze-train sim record`: scripted demonstrations into a real LeRobot v3.0 dataset, and `sim replay`.

Besides cameras, state and actions, each frame carries what gaze needs (data_specs/calibration.md): the
end-effector position, the gripper command, task-relevant object positions and every camera's
calibration (features named in `meta/cameras.json`). `meta/sim.json` records the task, the scene settings and each episode's seed, so
`sim replay` can rebuild the scene and step the recorded actions. Only successful episodes are kept.
Actions are rounded to float32 *before* they are applied, so the stored actions are exactly the ones
the simulator saw. Replay in a new process follows the recorded trajectory to about a millimetre (not
bit for bit: robosuite/MuJoCo differ at the 1e-3 level between processes) and reaches the same outcome.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gaze_prep.errors import GazePrepError

SIM_META = "sim.json"


@dataclass
class RecordSummary:
    out: Path
    kept: int
    attempts: int
    frames: int


def _features(env, n_objects: int) -> dict:
    f: dict = {}
    for key in env.cameras:
        f[key] = {
            "dtype": "video",
            "shape": (env.size, env.size, 3),
            "names": ["height", "width", "channels"],
        }
    f["observation.state"] = {
        "dtype": "float32",
        "shape": (8,),
        "names": ["x", "y", "z", "ax", "ay", "az", "gripper_left", "gripper_right"],
    }
    f["action"] = {
        "dtype": "float32",
        "shape": (7,),
        "names": ["dx", "dy", "dz", "dax", "day", "daz", "gripper"],
    }
    f["observation.eef_pos"] = {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]}
    f["observation.gripper"] = {"dtype": "float32", "shape": (1,), "names": ["command"]}
    f["observation.object_pos"] = {"dtype": "float32", "shape": (3 * n_objects,), "names": None}
    for i, _ in enumerate(env.cameras):  # names without "image": lerobot's stats would take them for images
        f[f"observation.cam{i}.intrinsics"] = {"dtype": "float32", "shape": (9,), "names": None}
        f[f"observation.cam{i}.extrinsics"] = {"dtype": "float32", "shape": (16,), "names": None}
    return f


def _calibration_index(env) -> dict:
    """meta/cameras.json: every camera's calibration lives in per-frame features (the wrist camera moves)."""
    return {
        key: {"intrinsics": f"observation.cam{i}.intrinsics", "extrinsics": f"observation.cam{i}.extrinsics"}
        for i, key in enumerate(env.cameras)
    }


def record(
    task: str,
    episodes: int,
    out: Path,
    cameras: dict[str, str] | None = None,
    size: int = 128,
    seed: int = 0,
    max_steps: int = 300,
    max_attempts: int | None = None,
    control_freq: int = 20,
    progress: bool = True,
) -> RecordSummary:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from gaze_train.sim.env import make_env
    from gaze_train.sim.experts import ScriptedExpert, run_expert

    out = Path(out)
    if out.exists():
        raise GazePrepError(
            f"{out} exists; LeRobotDataset.create needs a new directory (remove it or pick another)"
        )
    env = make_env(task, cameras, size=size, control_freq=control_freq, max_steps=max_steps, seed=seed)
    ScriptedExpert(env)  # refuses tasks without an expert before anything is written
    n_objects = len(env.reset(seed)["objects"])
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    ds = LeRobotDataset.create(
        f"local/{out.name}",
        fps=env.control_freq,
        features=_features(env, n_objects),
        root=tmp,
        use_videos=True,
        robot_type="panda",
    )
    kept: list[dict] = []
    attempts = 0
    max_attempts = max_attempts or 4 * episodes
    columns = [
        TextColumn(f"[bold]record[/] {task}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[attempts]} attempts"),
        TimeRemainingColumn(),
    ]
    with Progress(*columns, disable=not progress) as bar:
        job = bar.add_task("", total=episodes, attempts=0)
        while len(kept) < episodes and attempts < max_attempts:
            episode_seed = seed + attempts
            attempts += 1
            frames: list[dict] = []

            def keep(obs: dict, action: np.ndarray, frames: list[dict] = frames) -> None:
                frame = {key: obs[key] for key in env.cameras}
                frame.update(
                    {
                        "observation.state": obs["state"],
                        "action": action.astype(np.float32),
                        "observation.eef_pos": obs["eef_pos"].astype(np.float32),
                        "observation.gripper": action[-1:].astype(np.float32),
                        "observation.object_pos": obs["objects"].ravel().astype(np.float32),
                    }
                )
                for i, key in enumerate(env.cameras):
                    k, e = env.calibration(key)
                    frame[f"observation.cam{i}.intrinsics"] = k.ravel().astype(np.float32)
                    frame[f"observation.cam{i}.extrinsics"] = e.ravel().astype(np.float32)
                frames.append(frame)

            success, steps = run_expert(env, episode_seed, on_step=keep)
            bar.update(job, attempts=attempts)
            if not success:
                continue
            for frame in frames:
                ds.add_frame({**frame, "task": env.spec.instruction})
            ds.save_episode()
            kept.append(
                {
                    "episode_index": len(kept),
                    "seed": episode_seed,
                    "steps": steps,
                    "instruction": env.spec.instruction,
                }
            )
            bar.update(job, completed=len(kept))
    ds.finalize()
    env.close()
    if not kept:
        shutil.rmtree(tmp)
        raise GazePrepError(f"the scripted expert succeeded in none of {attempts} attempts at {task!r}")
    meta = {
        "task": task,
        "cameras": env.cameras,
        "size": size,
        "control_freq": env.control_freq,
        "max_steps": max_steps,
        "episodes": kept,
        "attempts": attempts,
    }
    (tmp / "meta" / SIM_META).write_text(json.dumps(meta, indent=2) + "\n")
    (tmp / "meta" / "cameras.json").write_text(json.dumps(_calibration_index(env), indent=2) + "\n")
    tmp.rename(out)  # the dataset appears complete or not at all
    return RecordSummary(out, len(kept), attempts, sum(e["steps"] for e in kept))


def read_sim_meta(dataset: str | Path) -> dict:
    """`meta/sim.json` of a dataset written by `record` (task, cameras, seeds...)."""
    path = Path(dataset) / "meta" / SIM_META
    if not path.is_file():
        raise GazePrepError(
            f"{dataset}: no meta/{SIM_META}; only datasets from `gaze-train sim record` can be replayed"
        )
    return json.loads(path.read_text())


def recorded_actions(reader, episode_index: int) -> np.ndarray:
    """The actions of one episode `[T, A]`, exactly as the simulator received them."""
    table = reader.episode_table(reader.episode(episode_index))
    return np.asarray(table["action"].to_pylist(), np.float32)


def replay(dataset: Path, episodes: list[int] | None = None) -> list[tuple[int, bool]]:
    """Re-run each episode's recorded actions from its seed; success per episode."""
    from gaze_prep.lerobot_io import LeRobotReader
    from gaze_train.sim.env import make_env

    meta = read_sim_meta(dataset)
    reader = LeRobotReader.open(dataset)
    env = make_env(
        meta["task"],
        meta["cameras"],
        size=meta["size"],
        control_freq=meta["control_freq"],
        max_steps=meta["max_steps"],
        render=False,
    )
    results = []
    for info in meta["episodes"]:
        if episodes is not None and info["episode_index"] not in episodes:
            continue
        actions = recorded_actions(reader, info["episode_index"])
        env.reset(info["seed"])
        for action in actions:
            env.step(action)
        results.append((info["episode_index"], env.success()))
    env.close()
    return results
