"""Are evaluation scenes disjoint from the scenes a policy was trained on?

A policy trained on datasets from `gaze-train sim record` has its training scenes in the dataset's
`meta/sim.json` (`gaze_train.sim.meta.SimMeta`):
- LIBERO: each episode's initial flattened MuJoCo state (`init_state`, sampled from the task's regions).
  Evaluation runs the benchmark's init states; a training episode whose initial state equals one of
  them (within `SCENE_TOLERANCE`) is the same scene. Recordings made before sampling (no `scenes`
  entry) used init state `seed % 50`, so their seeds name the benchmark scenes they used.
- robosuite: the seed is the scene (objects placed from numpy's RNG); tasks that share an environment
  (pick, pick:red and stack are all the Stack scene) share scenes.
"""

from __future__ import annotations

import numpy as np

from gaze_train.evaluation.results import EpisodeJob
from gaze_train.sim.libero_env import benchmark_init_states, same_scene
from gaze_train.sim.meta import RecordedEpisode, SceneSource, SimMeta
from gaze_train.sim.robosuite_env import resolve_task
from gaze_train.sim.tasks import TaskName


def _scene_family(task: str) -> str:
    """Tasks whose scenes are the same for the same seed."""
    if TaskName.parse(task).libero is not None:
        return task
    return resolve_task(task).env_name


def overlapping_jobs(jobs: list[EpisodeJob], meta: SimMeta) -> list[EpisodeJob]:
    """The evaluation jobs (task, seed; LIBERO seeds are benchmark init states) whose scene a training
    episode of `meta` started from."""
    trained: dict[str, list[RecordedEpisode]] = {}
    for info in meta.episodes:
        trained.setdefault(_scene_family(info.task), []).append(info)
    overlapping = []
    bench_cache: dict[str, np.ndarray] = {}
    for job in jobs:
        episodes = trained.get(_scene_family(job.task), [])
        if not episodes:
            continue
        if TaskName.parse(job.task).libero is None:
            if job.seed in {e.seed for e in episodes}:
                overlapping.append(job)
            continue
        if meta.scenes is not SceneSource.sampled:  # recorded from the benchmark's init states (seed % 50)
            if job.seed % 50 in {e.seed % 50 for e in episodes}:
                overlapping.append(job)
            continue
        if job.task not in bench_cache:
            bench_cache[job.task] = benchmark_init_states(job.task)
        bench = bench_cache[job.task]
        scene = bench[job.seed % len(bench)]
        states = [e.init_state for e in episodes if e.init_state is not None]
        if states and same_scene(scene, np.asarray(states)).any():
            overlapping.append(job)
    return overlapping


def describe(jobs: list[EpisodeJob], limit: int = 4) -> str:
    shown = ", ".join(f"{j.task} seed {j.seed}" for j in jobs[:limit])
    return shown + (f" and {len(jobs) - limit} more" if len(jobs) > limit else "")
