"""`meta/sim.json`: what `sim record` knows about a dataset it wrote, read and written in one place.

It keeps the task, the scene settings (cameras, image size, render quality, control rate, step limit)
and each episode's scene: its seed, and for LIBERO its initial flattened MuJoCo state. `sim replay`
rebuilds scenes from it, `eval` renders a policy's scenes as its dataset was rendered, and
`gaze_train.evaluation.splits` tells training scenes from evaluation ones. Datasets recorded before a field existed
still read: no `render_quality` is `full`, no `scenes` is the benchmark's init states (LIBERO) or the
seed (robosuite), and an episode without `task` has the dataset's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from gaze_train.choices import RenderQuality, choose
from gaze_train.errors import SimError
from gaze_train.sim.tasks import TaskName

SIM_META = "sim.json"


class SceneSource(StrEnum):
    """Where an episode's scene came from."""

    benchmark = "benchmark"  # LIBERO's fixed init states (seed k -> init state k % 50); what eval runs
    sampled = "sampled"  # LIBERO placements drawn from the task's regions (init_state kept per episode)
    seed = "seed"  # robosuite: objects placed from numpy's RNG, so the seed is the scene


@dataclass
class RecordedEpisode:
    """One kept episode. Args: `init_state` is LIBERO's flattened MuJoCo state before settling."""

    episode_index: int
    task: str
    seed: int
    steps: int
    instruction: str
    init_state: list[float] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"episode_index": self.episode_index, "task": self.task, "seed": self.seed}
        out |= {"steps": self.steps, "instruction": self.instruction}
        if self.init_state is not None:
            out["init_state"] = self.init_state
        return out


@dataclass
class SimMeta:
    """The contents of `meta/sim.json`.

    Args:
        task: what `--task` said (a task, a suite or a list).
        tasks: the task names it expanded to.
        cameras: dataset key -> scene camera.
        size: square image size in pixels.
        render_quality: how the cameras rendered; `eval` renders the same way.
        control_freq: policy steps per second (the dataset's fps).
        max_steps: the step limit per attempt.
        scenes: where the episodes' scenes came from.
        episodes: the kept episodes, in dataset order.
        attempts: expert attempts, kept or not.
        skipped_benchmark_scenes: LIBERO draws that were a benchmark init state (not recorded).
    """

    task: str
    tasks: list[str]
    cameras: dict[str, str]
    size: int
    render_quality: RenderQuality
    control_freq: int
    max_steps: int
    scenes: SceneSource
    episodes: list[RecordedEpisode] = field(default_factory=list)
    attempts: int = 0
    skipped_benchmark_scenes: int = 0

    @staticmethod
    def path(dataset: str | Path) -> Path:
        return Path(dataset) / "meta" / SIM_META

    @classmethod
    def exists(cls, dataset: str | Path | None) -> bool:
        """Whether `dataset` was recorded here (has a meta/sim.json)."""
        return dataset is not None and cls.path(dataset).is_file()

    @classmethod
    def read(cls, dataset: str | Path) -> SimMeta:
        path = cls.path(dataset)
        if not path.is_file():
            raise SimError(
                f"{dataset}: no meta/{SIM_META}; only datasets from `gaze-train sim record` can be replayed"
            )
        try:
            return cls.from_json(json.loads(path.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise SimError(f"{path}: not a meta/{SIM_META} of `gaze-train sim record` ({e!r})") from None

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SimMeta:
        tasks = list(d.get("tasks") or [d["task"]])
        older = SceneSource.benchmark if TaskName.parse(tasks[0]).libero else SceneSource.seed
        episodes = [
            RecordedEpisode(
                e["episode_index"],
                e.get("task", d["task"]),  # datasets of one task kept it only at the top
                e["seed"],
                e.get("steps", 0),
                e.get("instruction", ""),
                e.get("init_state"),
            )
            for e in d["episodes"]
        ]
        return cls(
            task=d["task"],
            tasks=tasks,
            cameras=dict(d["cameras"]),
            size=int(d["size"]),
            render_quality=choose(
                RenderQuality, d.get("render_quality", RenderQuality.full), "render_quality"
            ),
            control_freq=int(d["control_freq"]),
            max_steps=int(d["max_steps"]),
            scenes=choose(SceneSource, d.get("scenes", older), "scenes"),
            episodes=episodes,
            attempts=int(d.get("attempts", 0)),
            skipped_benchmark_scenes=int(d.get("skipped_benchmark_scenes", 0)),
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "tasks": self.tasks,
            "cameras": self.cameras,
            "size": self.size,
            "render_quality": self.render_quality,
            "control_freq": self.control_freq,
            "max_steps": self.max_steps,
            "scenes": self.scenes,
            "episodes": [e.to_json() for e in self.episodes],
            "attempts": self.attempts,
            "skipped_benchmark_scenes": self.skipped_benchmark_scenes,
        }

    def write(self, dataset: str | Path) -> Path:
        """Into `dataset/meta/` (a dataset still being staged: `record` renames the folder when complete)."""
        path = self.path(dataset)
        path.write_text(json.dumps(self.to_json(), indent=2) + "\n")
        return path
