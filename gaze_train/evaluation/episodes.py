"""Which episodes an evaluation runs: (task, seed) jobs, and the check that none of them is a scene the
policy was trained on (`gaze_train.evaluation.splits`)."""

from __future__ import annotations

from pathlib import Path

from gaze_train.choices import EvalPolicy
from gaze_train.errors import ConfigError
from gaze_train.evaluation.results import EpisodeJob, SplitCheck
from gaze_train.evaluation.settings import EvalSettings, training_dataset
from gaze_train.sim.meta import SIM_META, SimMeta
from gaze_train.sim.tasks import TaskName

# robosuite evaluation seeds start here, so they never coincide with recorded demonstrations (seeds 0...)
ROBOSUITE_SEED = 100_000


def first_seed(task: str, seed: int | None) -> int:
    """`--seed`, else LIBERO's init state 0 or the first robosuite evaluation seed."""
    if seed is not None:
        return seed
    return 0 if TaskName.parse(task).libero is not None else ROBOSUITE_SEED


def episode_jobs(s: EvalSettings) -> list[EpisodeJob]:
    """`episodes_per_task` seeds per task; replay: the recorded episodes (the first `episodes_per_task`,
    all when it is 0 or less), each from its recorded scene."""
    if s.policy is EvalPolicy.replay:
        meta = SimMeta.read(s.dataset_dir)
        episodes = meta.episodes[: s.episodes_per_task] if s.episodes_per_task > 0 else meta.episodes
        return [
            EpisodeJob(e.task, e.seed, i < s.videos_per_task, e.episode_index, e.init_state)
            for i, e in enumerate(episodes)
        ]
    offset = rotation(s)
    return [
        EpisodeJob(task, first_seed(task, s.seed) + offset + k, k < s.videos_per_task)
        for task in s.tasks
        for k in range(s.episodes_per_task)
    ]


def rotation(s: EvalSettings) -> int:
    """`--rotate`: the training seed's block of scenes, training seed x episodes per task (LIBERO wraps
    around its 50 init states per task); 0 without --rotate."""
    if not s.rotate:
        return 0
    if s.policy is not EvalPolicy.checkpoint:
        raise ConfigError("--rotate moves the scenes by a trained run's --seed: give a run directory")
    from gaze_train.checkpoint import run_config_of

    cfg = run_config_of(Path(s.checkpoint_dir))
    if cfg is None:
        raise ConfigError(f"--rotate: {s.checkpoint_dir} has no run config.json to read its --seed from")
    return cfg.seed * s.episodes_per_task


def check_split(s: EvalSettings, jobs: list[EpisodeJob]) -> SplitCheck:
    """Refuse evaluation scenes that training episodes started from (unless `allow_overlap`)."""
    from gaze_train.evaluation.splits import describe, overlapping_jobs

    if s.policy is not EvalPolicy.checkpoint:
        return SplitCheck(False, reason=f"{s.policy} policy (no training scenes)")
    dataset = training_dataset(s)
    if dataset is None or not SimMeta.exists(dataset):
        return SplitCheck(False, reason=f"training dataset has no meta/{SIM_META}")
    overlap = overlapping_jobs(jobs, SimMeta.read(dataset))
    if overlap and not s.allow_overlap:
        raise ConfigError(
            f"{len(overlap)} of {len(jobs)} evaluation scenes are scenes the policy was trained on "
            f"({describe(overlap)}; training scenes from {dataset}/meta/{SIM_META}): evaluate other "
            "seeds (--seed), or pass --allow-overlap to run anyway (the result is then marked)"
        )
    return SplitCheck(True, dataset=str(dataset), overlapping=tuple(j.episode for j in overlap))
