"""Success rates with intervals: the Wilson interval, and an evaluation's rates per task and overall."""

from __future__ import annotations

import math

import numpy as np

from gaze_train.evaluation.results import EpisodeResult, Rate, Summary, TaskRate


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (sensible at 0/n and n/n, unlike the normal one)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def summarise(results: list[EpisodeResult]) -> Summary:
    """Rates per task (in the order tasks first appear) and over all episodes."""
    by_task: dict[str, list[EpisodeResult]] = {}
    for r in results:
        by_task.setdefault(r.task, []).append(r)
    tasks = {}
    for task, episodes in by_task.items():
        k, n = sum(int(e.success) for e in episodes), len(episodes)
        mean = float(np.mean([e.steps for e in episodes]))
        tasks[task] = TaskRate(n, k, k / n, wilson(k, n), mean, instruction=episodes[0].instruction)
    n, k = len(results), sum(int(r.success) for r in results)
    mean_steps = float(np.mean([r.steps for r in results])) if results else float("nan")
    return Summary(tasks, Rate(n, k, k / max(n, 1), wilson(k, n), mean_steps))
