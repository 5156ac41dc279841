"""The typed pieces of an evaluation and their JSON: a job, a finished episode, success rates, the split
check and the whole result (`eval-KEY.json`).

`to_json` writes each with the keys, in the order, that result files and journals have always had, and
`from_json` reads older files too: fields added since (the split, the checkpoint used, intervals, mean
steps) are optional there.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from gaze_train.choices import EvalPolicy, choose
from gaze_train.errors import RunError
from gaze_train.evaluation.settings import EvalSettings

Episode = tuple[str, int]  # (task, seed): one episode, the same in every run of a suite


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run.

    Args:
        task: the task name.
        seed: the episode's seed (LIBERO: the benchmark init state `seed % 50`).
        video: whether this episode is filmed (the first `videos_per_task` of each task).
        episode_index: replay: the recorded episode whose actions are stepped.
        init_state: replay of LIBERO: the recorded scene itself (a flattened MuJoCo state).
    """

    task: str
    seed: int
    video: bool
    episode_index: int | None = None
    init_state: list[float] | None = None

    @property
    def episode(self) -> Episode:
        return (self.task, self.seed)

    def to_json(self) -> dict[str, Any]:
        """The job as the scene pool carries it (a plain dict with a "task")."""
        out: dict[str, Any] = {"task": self.task, "seed": self.seed}
        if self.episode_index is not None:
            out["episode_index"] = self.episode_index
        if self.init_state is not None:
            out["init_state"] = self.init_state
        return out | {"video": self.video}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeJob:
        return cls(d["task"], int(d["seed"]), bool(d["video"]), d.get("episode_index"), d.get("init_state"))


@dataclass(frozen=True)
class EpisodeResult:
    """A finished episode (a line of the journal, an entry of a result's `episodes`)."""

    task: str
    seed: int
    video: bool
    instruction: str
    success: bool
    steps: int
    episode_index: int | None = None
    video_path: str | None = None

    @property
    def episode(self) -> Episode:
        return (self.task, self.seed)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"task": self.task, "seed": self.seed}
        if self.episode_index is not None:
            out["episode_index"] = self.episode_index
        out |= {"video": self.video, "instruction": self.instruction, "success": self.success}
        out["steps"] = self.steps
        if self.video_path is not None:
            out["video_path"] = self.video_path
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeResult:
        return cls(
            task=d["task"],
            seed=int(d["seed"]),
            video=bool(d.get("video", False)),
            instruction=d["instruction"],
            success=bool(d["success"]),
            steps=int(d["steps"]),
            episode_index=d.get("episode_index"),
            video_path=d.get("video_path"),
        )


@dataclass(frozen=True)
class Rate:
    """Successes over episodes, with the 95 % Wilson interval and the mean episode length in steps
    (either None in result files older than it)."""

    episodes: int
    successes: int
    rate: float
    ci95: tuple[float, float] | None
    mean_steps: float | None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"episodes": self.episodes, "successes": self.successes, "rate": self.rate}
        return out | {"ci95": None if self.ci95 is None else list(self.ci95), "mean_steps": self.mean_steps}

    @staticmethod
    def fields_from_json(d: dict[str, Any]) -> dict[str, Any]:
        ci95 = d.get("ci95")
        return {
            "episodes": int(d["episodes"]),
            "successes": int(d["successes"]),
            "rate": float(d["rate"]),
            "ci95": None if not ci95 else (float(ci95[0]), float(ci95[1])),
            "mean_steps": None if d.get("mean_steps") is None else float(d["mean_steps"]),
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Rate:
        return cls(**cls.fields_from_json(d))


@dataclass(frozen=True)
class TaskRate(Rate):
    """One task's rate, with its instruction (the table's row label)."""

    instruction: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"instruction": self.instruction} | super().to_json()

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TaskRate:
        return cls(**cls.fields_from_json(d), instruction=d.get("instruction", ""))


@dataclass(frozen=True)
class Summary:
    """Rates per task and over all tasks: a column of the success table."""

    tasks: dict[str, TaskRate]
    overall: Rate

    def to_json(self) -> dict[str, Any]:
        return {"tasks": {t: r.to_json() for t, r in self.tasks.items()}, "overall": self.overall.to_json()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Summary:
        tasks = {t: TaskRate.from_json(r) for t, r in d["tasks"].items()}
        return cls(tasks, Rate.from_json(d["overall"]))


@dataclass(frozen=True)
class SplitCheck:
    """Whether the evaluation scenes were checked against the training scenes, and what was found.

    Args:
        checked: False when there is nothing to check against (`reason` says why).
        reason: why not checked.
        dataset: the training dataset checked against.
        overlapping: the evaluation episodes that ran in a training scene (--allow-overlap).
    """

    checked: bool
    reason: str = ""
    dataset: str = ""
    overlapping: tuple[Episode, ...] = ()

    @property
    def overlapping_episodes(self) -> int:
        return len(self.overlapping)

    def to_json(self) -> dict[str, Any]:
        if not self.checked:
            return {"checked": False, "reason": self.reason}
        out: dict[str, Any] = {"checked": True, "dataset": self.dataset}
        return out | {
            "overlapping_episodes": self.overlapping_episodes,
            "overlapping": [list(e) for e in self.overlapping],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SplitCheck:
        overlapping = tuple((str(t), int(s)) for t, s in d.get("overlapping", []))
        return cls(
            checked=bool(d.get("checked")),
            reason=d.get("reason", ""),
            dataset=d.get("dataset", ""),
            overlapping=overlapping,
        )


@dataclass(frozen=True)
class EvalResult:
    """One evaluation (`eval-KEY.json`): what ran, against which weights, and how it went.

    Args:
        key: names the result file (`EvalSettings.key`).
        suite: what --suite said.
        protocol: `standard`, or the robustness protocols joined by `+`.
        summary: the rates per task and overall.
        policy: checkpoint, scripted or replay.
        checkpoint: the run directory or checkpoint given.
        checkpoint_used: the weights measured (`gaze_train.checkpoint.checkpoint_identity`).
        settings: the settings as run (completed from the training dataset).
        split: the check against training scenes.
        episodes: every episode, in job order.
    """

    key: str
    suite: str
    protocol: str
    summary: Summary
    policy: EvalPolicy | None = None
    checkpoint: str | None = None
    checkpoint_used: dict[str, Any] | None = None
    settings: EvalSettings | None = None
    split: SplitCheck | None = None
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def overall(self) -> Rate:
        return self.summary.overall

    def to_json(self) -> dict[str, Any]:
        return {
            "policy": self.policy,
            "checkpoint": self.checkpoint,
            "checkpoint_used": self.checkpoint_used,
            "suite": self.suite,
            "protocol": self.protocol,
            "key": self.key,
            "settings": None if self.settings is None else asdict(self.settings),
            "split": None if self.split is None else self.split.to_json(),
            **self.summary.to_json(),
            "episodes": [e.to_json() for e in self.episodes],
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EvalResult:
        known = {f.name for f in fields(EvalSettings)}
        settings = d.get("settings")
        return cls(
            key=d["key"],
            suite=d["suite"],
            protocol=d["protocol"],
            summary=Summary.from_json(d),
            policy=None if d.get("policy") is None else choose(EvalPolicy, d["policy"], "policy"),
            checkpoint=d.get("checkpoint"),
            checkpoint_used=d.get("checkpoint_used"),
            settings=EvalSettings(**{k: v for k, v in settings.items() if k in known}) if settings else None,
            split=SplitCheck.from_json(d["split"]) if d.get("split") else None,
            episodes=[EpisodeResult.from_json(e) for e in d.get("episodes", [])],
        )

    @classmethod
    def read(cls, path: Path) -> EvalResult:
        try:
            return cls.from_json(json.loads(path.read_text()))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise RunError(f"{path}: not a result file of `gaze-train eval` ({e!r}); remove it") from None
