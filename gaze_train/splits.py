"""Are evaluation scenes disjoint from the scenes a policy was trained on?

A policy trained on datasets from `gaze-train sim record` has its training scenes in the dataset's
`meta/sim.json`:
- LIBERO: each episode's initial flattened MuJoCo state (`init_state`, sampled from the task's regions).
  Evaluation runs the benchmark's init states; a training episode whose initial state equals one of
  them (within `SCENE_TOLERANCE`) is the same scene. Recordings made before sampling (no `scenes`
  entry) used init state `seed % 50`, so their seeds name the benchmark scenes they used.
- robosuite: the seed is the scene (objects placed from numpy's RNG); tasks that share an environment
  (pick, pick:red and stack are all the Stack scene) share scenes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gaze_train.sim.record import SIM_META, episode_task, read_sim_meta


def training_meta(dataset: str | Path | None) -> dict | None:
    """The training dataset's `meta/sim.json`, or None when it was not recorded here."""
    if dataset is None or not (Path(dataset) / "meta" / SIM_META).is_file():
        return None
    return read_sim_meta(dataset)


def _scene_family(task: str) -> str:
    """Tasks whose scenes are the same for the same seed."""
    if task.startswith("libero"):
        return task
    from gaze_train.sim.env import resolve_task

    return resolve_task(task).env_name


def overlapping_jobs(jobs: list[dict[str, Any]], meta: dict) -> list[dict[str, Any]]:
    """The evaluation jobs (task, seed; LIBERO seeds are benchmark init states) whose scene a training
    episode of `meta` started from."""
    from gaze_train.sim.env import benchmark_init_states, same_scene

    trained: dict[str, list[dict]] = {}
    for info in meta["episodes"]:
        trained.setdefault(_scene_family(episode_task(meta, info)), []).append(info)
    sampled = meta.get("scenes") == "sampled"
    overlapping = []
    bench_cache: dict[str, np.ndarray] = {}
    for job in jobs:
        task = job["task"]
        episodes = trained.get(_scene_family(task), [])
        if not episodes:
            continue
        if not task.startswith("libero"):
            if job["seed"] in {e["seed"] for e in episodes}:
                overlapping.append(job)
            continue
        if not sampled:  # recorded from the benchmark's own init states (seed % 50)
            if job["seed"] % 50 in {e["seed"] % 50 for e in episodes}:
                overlapping.append(job)
            continue
        if task not in bench_cache:
            bench_cache[task] = benchmark_init_states(task)
        bench = bench_cache[task]
        scene = bench[job["seed"] % len(bench)]
        states = [e["init_state"] for e in episodes if "init_state" in e]
        if states and same_scene(scene, np.asarray(states)).any():
            overlapping.append(job)
    return overlapping


def describe(jobs: list[dict[str, Any]], limit: int = 4) -> str:
    shown = ", ".join(f"{j['task']} seed {j['seed']}" for j in jobs[:limit])
    return shown + (f" and {len(jobs) - limit} more" if len(jobs) > limit else "")
