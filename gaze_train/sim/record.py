"""`gaze-train sim record`: scripted demonstrations into a real LeRobot v3.0 dataset, and `sim replay`.

Besides cameras, state and actions, each frame carries what gaze needs (data_specs/calibration.md): the
end-effector position, the gripper command, task-relevant object positions and every camera's
calibration (features named in `meta/cameras.json`). `meta/sim.json` (`gaze_train.sim.meta`) records the
task, the scene settings and each episode's seed, so `sim replay` can rebuild the scene and step the
recorded actions. Only successful episodes are kept.
Actions are rounded to float32 *before* they are applied, so the stored actions are exactly the ones
the simulator saw. Replay in a new process follows the recorded trajectory to about a millimetre (not
bit for bit: robosuite/MuJoCo differ at the 1e-3 level between processes) and reaches the same outcome.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gaze_common.process import normal_scheduling
from gaze_train.choices import RenderQuality, choose
from gaze_train.errors import SimError
from gaze_train.sim.meta import RecordedEpisode, SceneSource, SimMeta
from gaze_train.sim.tasks import TaskName, parse_suite

if TYPE_CHECKING:
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_train.sim.env import SimEnv


@dataclass
class RecordSummary:
    out: Path
    kept: int
    attempts: int
    frames: int


def _features(frame: dict, cameras: dict[str, str], size: int, n_objects: int) -> dict:
    f: dict = {}
    for key in cameras:
        f[key] = {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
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
    for i, _ in enumerate(cameras):  # names without "image": lerobot's stats would take them for images
        f[f"observation.cam{i}.intrinsics"] = {"dtype": "float32", "shape": (9,), "names": None}
        f[f"observation.cam{i}.extrinsics"] = {"dtype": "float32", "shape": (16,), "names": None}
    return f


def _calibration_index(env: SimEnv) -> dict:
    """meta/cameras.json: every camera's calibration lives in per-frame features (the wrist camera moves)."""
    return {
        key: {"intrinsics": f"observation.cam{i}.intrinsics", "extrinsics": f"observation.cam{i}.extrinsics"}
        for i, key in enumerate(env.cameras)
    }


@dataclass
class RecordSettings:
    """What every recording process needs to build its scenes (picklable, for spawned workers)."""

    cameras: dict[str, str] | None
    size: int
    max_steps: int
    control_freq: int
    quality: RenderQuality = RenderQuality.full

    def __post_init__(self) -> None:  # a bad quality fails here, before any scene is built in a worker
        self.quality = choose(RenderQuality, self.quality, "quality")


class _Recorder:
    """One process's scenes (one per task, built on first use) and the scripted expert that runs them."""

    def __init__(self, s: RecordSettings):
        self.s = s
        self.envs: dict[str, SimEnv] = {}

    def env(self, task: str) -> SimEnv:
        if task not in self.envs:
            from gaze_train.sim.env import SceneSettings
            from gaze_train.sim.scenes import make_env

            s = self.s
            # LIBERO: fresh placements from the task's regions, never the benchmark's init states
            self.envs[task] = make_env(
                SceneSettings(
                    task,
                    s.cameras,
                    s.size,
                    s.control_freq,
                    s.max_steps,
                    scenes=SceneSource.sampled,
                    quality=s.quality,
                )
            )
        return self.envs[task]

    def run(self, job: dict) -> dict:
        """One expert episode; its frames only when it succeeded in a scene no benchmark episode uses."""
        from gaze_train.sim.experts import run_expert

        task, seed = job["task"], job["seed"]
        env = self.env(task)
        frames: list[dict] = []

        def keep(obs: dict, action: np.ndarray) -> None:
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

        success, steps = run_expert(env, seed, on_step=keep)
        overlaps = bool(getattr(env, "overlaps_benchmark", False))
        out = {
            "task": task,
            "seed": seed,
            "success": success and not overlaps,
            "overlaps_benchmark": overlaps,
            "steps": steps,
            "instruction": env.spec.instruction,
            "frames": frames if success and not overlaps else None,
            "cameras": env.cameras,
            "calibration_index": _calibration_index(env),
        }
        initial = getattr(env, "initial_state", None)
        if initial is not None:
            out["init_state"] = [float(x) for x in initial]
        return out

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def _pool_recorder(settings: dict) -> _Recorder:
    return _Recorder(RecordSettings(**settings))


class _LocalRunner:
    """The pool's interface in this process (one worker)."""

    def __init__(self, worker: _Recorder):
        self.worker = worker

    def in_order(self, jobs: list[dict]) -> Iterator[dict]:
        return map(self.worker.run, jobs)

    def __exit__(self, *_: object) -> None:
        self.worker.close()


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
    workers: int = 1,
    quality: RenderQuality = RenderQuality.full,
) -> RecordSummary:
    """`episodes` successful demonstrations per task (`task` may name a LIBERO suite or a list).

    Attempts of a task use seeds seed, seed + 1, ...; each task keeps its first `episodes` successful
    seeds, so the dataset is the same for any number of `workers` (spawned processes, each with its own
    renderer and one scene per task). Episodes are written in rounds, task by task. `quality` (how the
    cameras render) is kept in meta/sim.json, and `eval` renders a policy's scenes the same way.
    """
    import time

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from gaze_common.progress import progress_bar
    from gaze_train.sim.quiet import native_output_to, rate_text, silence_library_bars

    out = Path(out)
    if out.exists():
        raise SimError(
            f"{out} exists; LeRobotDataset.create needs a new directory (remove it or pick another)"
        )
    tasks = [str(t) for t in parse_suite(task)]  # a suite (its ten tasks), a list or one task
    if not tasks:
        raise SimError("--task names no task")
    from gaze_train.sim.experts import check_expert

    for t in tasks:  # refuse tasks without an expert before a scene is built or anything written
        check_expert(t)
    settings = RecordSettings(cameras, size, max_steps, control_freq, quality)
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    log = out.with_name(out.name + ".record.log")  # moved into meta/ once the dataset is complete
    silence_library_bars()
    max_attempts = max_attempts or 4 * episodes
    kept: list[RecordedEpisode] = []
    count = {t: 0 for t in tasks}
    tried = {t: 0 for t in tasks}
    skipped = 0
    ds = None
    first: dict = {}
    if workers > 1:
        from dataclasses import asdict

        from gaze_train.sim.pool import ScenePool

        runner: ScenePool | _LocalRunner = ScenePool(_pool_recorder, (asdict(settings),), workers, log)
    else:
        runner = _LocalRunner(_Recorder(settings))
    failed = None
    label = f"record {task}" + (f" ({workers} workers)" if workers > 1 else "")
    started = time.perf_counter()
    try:
        with progress_bar(label, progress, "{task.fields[attempts]} attempts", "{task.fields[rate]}") as bar:
            job = bar.add_task("", total=episodes * len(tasks), attempts=0, rate=rate_text(0, 0))
            while True:
                jobs = []
                for t in tasks:
                    n = min(episodes - count[t], max_attempts - tried[t])
                    jobs += [{"task": t, "seed": seed + tried[t] + k} for k in range(max(n, 0))]
                    tried[t] += max(n, 0)
                if not jobs:
                    break
                for result in runner.in_order(jobs):
                    skipped += int(result["overlaps_benchmark"])
                    t = result["task"]
                    bar.update(job, attempts=sum(tried.values()))
                    if not result["success"] or count[t] >= episodes:
                        continue
                    frames = result.pop("frames")
                    if ds is None:
                        first = result
                        n_objects = len(frames[0]["observation.object_pos"]) // 3
                        ds = LeRobotDataset.create(
                            f"local/{out.name}",
                            fps=control_freq,
                            features=_features(frames[0], result["cameras"], size, n_objects),
                            root=tmp,
                            use_videos=True,
                            robot_type="panda",
                        )
                    elif len(frames[0]["observation.object_pos"]) != 3 * n_objects:
                        raise SimError(
                            f"{t}: {len(frames[0]['observation.object_pos']) // 3} objects of interest, "
                            f"{first['task']} has {n_objects}; record these tasks into separate datasets"
                        )
                    with native_output_to(log):  # the encoder's banners go to the log
                        for frame in frames:
                            ds.add_frame({**frame, "task": result["instruction"]})
                        ds.save_episode()
                    normal_scheduling()  # the AV1 encoder leaves a root process real-time
                    count[t] += 1
                    kept.append(
                        RecordedEpisode(
                            len(kept),
                            t,
                            result["seed"],
                            result["steps"],
                            result["instruction"],
                            result.get("init_state"),
                        )
                    )
                    elapsed = time.perf_counter() - started
                    bar.update(job, completed=len(kept), rate=rate_text(len(kept), elapsed))
        if ds is not None:
            with native_output_to(log):
                ds.finalize()
            normal_scheduling()
    except BaseException as e:
        failed = type(e)
        shutil.rmtree(tmp, ignore_errors=True)
        log.unlink(missing_ok=True)
        raise
    finally:
        runner.__exit__(failed)
    attempts = sum(tried.values())
    if not kept:
        shutil.rmtree(tmp, ignore_errors=True)
        log.unlink(missing_ok=True)
        raise SimError(f"the scripted expert succeeded in none of {attempts} attempts at {task!r}")
    SimMeta(
        task=task,
        tasks=tasks,
        cameras=first["cameras"],
        size=size,
        render_quality=settings.quality,
        control_freq=control_freq,
        max_steps=max_steps,
        # LIBERO: every episode's scene was sampled from its task's regions (init_state per episode);
        # robosuite: the seed is the scene.
        scenes=SceneSource.sampled if TaskName.parse(tasks[0]).libero else SceneSource.seed,
        episodes=kept,
        attempts=attempts,
        skipped_benchmark_scenes=skipped,
    ).write(tmp)
    (tmp / "meta" / "cameras.json").write_text(json.dumps(first["calibration_index"], indent=2) + "\n")
    if log.exists():
        log.replace(tmp / "meta" / "record.log")
    tmp.rename(out)  # the dataset appears complete or not at all
    return RecordSummary(out, len(kept), attempts, sum(e.steps for e in kept))


def recorded_actions(reader: LeRobotReader, episode_index: int) -> np.ndarray:
    """The actions of one episode `[T, A]`, exactly as the simulator received them."""
    table = reader.episode_table(reader.episode(episode_index))
    return np.asarray(table["action"].to_pylist(), np.float32)


def replay(dataset: Path, episodes: str | None = None) -> list[tuple[int, bool]]:
    """Re-run the recorded actions of the `episodes` selected (None: all; "0:10,15" as `--episodes`)
    from each one's scene (LIBERO: its recorded initial state; robosuite: its seed); success per episode."""
    from gaze_common.episodes import parse_episodes
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.scenes import make_env

    meta = SimMeta.read(dataset)
    reader = LeRobotReader.open(dataset)
    chosen = set(parse_episodes(episodes, [info.episode_index for info in meta.episodes]))
    envs: dict = {}
    results = []
    for info in meta.episodes:
        if info.episode_index not in chosen:
            continue
        if info.task not in envs:
            envs[info.task] = make_env(
                SceneSettings(
                    info.task, meta.cameras, meta.size, meta.control_freq, meta.max_steps, render=False
                )
            )
        env = envs[info.task]
        actions = recorded_actions(reader, info.episode_index)
        env.reset(info.seed, None if info.init_state is None else np.asarray(info.init_state))
        for action in actions:
            env.step(action)
        results.append((info.episode_index, env.success()))
    for env in envs.values():
        env.close()
    return results
