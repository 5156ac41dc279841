"""`evaluate`: every (task, seed) episode of an evaluation, in this process or in a pool of workers,
journalled as it goes so that an interrupted run resumes where it stopped."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from gaze_common.progress import progress_bar
from gaze_train.choices import EvalPolicy
from gaze_train.errors import ConfigError
from gaze_train.evaluation.episodes import check_split, episode_jobs
from gaze_train.evaluation.journal import JournalWriter, Weights, read_journal
from gaze_train.evaluation.protocols import resolve_view
from gaze_train.evaluation.results import Episode, EpisodeJob, EpisodeResult, EvalResult
from gaze_train.evaluation.rollout import PoolWorker, Worker, pool_args
from gaze_train.evaluation.settings import EvalSettings, scene_defaults
from gaze_train.evaluation.stats import summarise
from gaze_train.sim.env import DEFAULT_CAMERAS
from gaze_train.sim.quiet import rate_text, silence_library_bars


def _weights(s: EvalSettings) -> Weights | None:
    """The checkpoint's identity (fails before workers start; the journal and the result name it)."""
    if s.policy is not EvalPolicy.checkpoint:
        return None
    from gaze_train.checkpoint import checkpoint_identity, resolve_checkpoint

    return checkpoint_identity(resolve_checkpoint(s.checkpoint_dir))


def _run_jobs(
    s: EvalSettings, todo: list[EpisodeJob], done: Callable[[EpisodeResult], None], journal: Path | None
) -> None:
    """Run `todo`, calling `done(result)` as each episode finishes (in the order they finish)."""
    if not todo:
        return
    if s.workers <= 1:
        worker = Worker(s)
        try:
            for job in todo:
                done(worker.run(job))
        finally:
            worker.close()
        return
    from gaze_train.sim.pool import ScenePool

    log = None if journal is None else journal.with_name(f"eval-{s.key}.log")
    with ScenePool(PoolWorker, pool_args(s), min(s.workers, len(todo)), log) as pool:
        pool.run([j.to_json() for j in todo], lambda r: done(EpisodeResult.from_json(r)))


def evaluate(
    s: EvalSettings,
    progress: bool = True,
    journal: Path | None = None,
    resume: bool = False,
    stop_after: int | None = None,
) -> EvalResult:
    """Run every (task, seed) episode; with `journal`, finished episodes are appended there as they come,
    and `resume` keeps those already in it. `stop_after` interrupts after that many new episodes
    (KeyboardInterrupt, as a Ctrl-C would; for tests of resuming)."""
    s = scene_defaults(s)
    weights = _weights(s)
    jobs = episode_jobs(s)
    if not jobs:
        raise ConfigError("nothing to evaluate: no tasks (--suite) or no episodes")
    if s.missing_view:
        s.missing_view = resolve_view(s.missing_view, s.cameras or DEFAULT_CAMERAS)
    split = check_split(s, jobs)
    order: dict[Episode, int] = {j.episode: i for i, j in enumerate(jobs)}
    results: list[EpisodeResult] = []
    if journal is not None and resume and journal.is_file():
        results = [r for r in read_journal(journal, s, weights) if r.episode in order]
    finished = {r.episode for r in results}
    todo = [j for j in jobs if j.episode not in finished]
    sink = None if journal is None else JournalWriter(journal, s, weights, append=bool(results))
    silence_library_bars()
    label = "eval" + (f" ({s.workers} workers)" if s.workers > 1 else "")
    started = time.perf_counter()
    try:
        with progress_bar(label, progress, "{task.fields[wins]} successes", "{task.fields[rate]}") as bar:
            wins = sum(r.success for r in results)
            task = bar.add_task("", total=len(jobs), completed=len(results), wins=wins, rate=rate_text(0, 0))
            new = 0

            def done(result: EpisodeResult) -> None:
                nonlocal new
                results.append(result)
                new += 1
                if sink is not None:
                    sink.add(result)
                rate = rate_text(new, time.perf_counter() - started)
                bar.update(task, advance=1, wins=sum(r.success for r in results), rate=rate)
                if stop_after is not None and new >= stop_after:
                    raise KeyboardInterrupt

            _run_jobs(s, todo, done, journal)
    finally:
        if sink is not None:
            sink.close()
    results.sort(key=lambda r: order[r.episode])
    return EvalResult(
        key=s.key,
        suite=s.suite,
        protocol=s.protocol,
        summary=summarise(results),
        policy=s.policy,
        checkpoint=s.checkpoint,
        checkpoint_used=weights,
        settings=s,
        split=split,
        episodes=results,
    )
