"""Run a planned annotation job to a complete sidecar: open the output, launch the executor, watch, report.

    plan.plan()        main process: resolve and check everything, write nothing
    run_job()          take the output's lock, write `.work/job.json` (sidecar_layout.py), run the
                       datatrove steps (steps.py) on the chosen executor (executors.py), show progress
                       from the staged episodes, then consolidate and validate the sidecar

The same shard step runs in-process (`--workers 1`), in datatrove's local pool, or as SLURM / Ray tasks.
A relaunch with the same settings skips staged episodes, so a killed job (even `kill -9`) resumes and
produces the same arrays as an uninterrupted one.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from gaze_common.errors import SidecarError
from gaze_common.process import normal_scheduling
from gaze_common.progress import progress_bar
from gaze_common.sidecar import MANIFEST, WORK
from gaze_prep.bounds import check_workers
from gaze_prep.errors import GazePrepError
from gaze_prep.executors import ExecutorKind, check_executor_options, make_executor, quiet_datatrove
from gaze_prep.lifetime import mark_main_process
from gaze_prep.output import output_errors, output_lock
from gaze_prep.plan import Job
from gaze_prep.sidecar_layout import SLURM_LOGS, clear_output, discard_work, open_output, start_job
from gaze_prep.sidecar_validate import validate
from gaze_prep.sidecar_write import error_path, staged_path
from gaze_prep.steps import (
    AnnotateShard,
    ConsolidateStep,
    EpisodeErrorSummary,
    check_coverage,
    consolidate_job,
)


@dataclass
class RunSummary:
    out: Path
    episodes_done: int
    episodes_failed: int
    frames: int
    seconds: float
    already_complete: bool = False
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # low gaze coverage of a camera
    submitted: bool = False
    job_ids: list[str] = field(default_factory=list)  # SLURM: the array job, then consolidation


def prepare_output(job: Job, overwrite: bool) -> bool:
    """Create `.work/job.json` or check it against a previous run. False when already complete."""
    if not open_output(job.out, job.manifest, overwrite):
        return False
    start_job(job.for_workers(), job.preflight_errors)
    return True


def run_job(
    job: Job,
    executor: str = ExecutorKind.local,
    workers: int = 1,
    overwrite: bool = False,
    executor_options: dict[str, str] | None = None,
    progress: bool = True,
) -> RunSummary:
    """Run a planned job to a complete sidecar (or submit it, for SLURM), holding the output's lock."""
    normal_scheduling()  # workers inherit the caller's scheduler (gaze_common.process)
    check_workers(workers)
    check_executor_options(executor, executor_options or {})
    mark_main_process()  # workers started from here die with this process
    with output_lock(job.out), output_errors(job.out):
        summary = _run_job(job, executor, workers, overwrite, executor_options or {}, progress)
        if (job.out / MANIFEST).exists() and (job.out / WORK).exists() and not summary.submitted:
            shutil.rmtree(job.out / WORK)  # left by a run killed after publishing: a sidecar holds none
        return summary


def _run_job(
    job: Job,
    executor: str,
    workers: int,
    overwrite: bool,
    executor_options: dict[str, str],
    progress: bool,
) -> RunSummary:
    start = time.perf_counter()
    out = job.out
    if not prepare_output(job, overwrite):
        return RunSummary(out, len(job.selected), 0, job.frames_selected(), 0.0, already_complete=True)
    todo = job.todo
    tasks = max(1, min(len(todo), max(workers, 1) * 4))  # several tasks per worker balance uneven episodes
    if executor == ExecutorKind.ray:  # each Ray task is a fresh actor (5-15 s to start here): one per worker
        tasks = max(1, min(len(todo), max(workers, 1)))
    shard = AnnotateShard(str(job.job_file))
    if executor == ExecutorKind.slurm:
        # Not under .work/: consolidation removes .work/ while Slurm still writes the jobs' logs and
        # datatrove's stats, and these logs are the only record of a batch job.
        slurm_logs = out / SLURM_LOGS
        annotate = make_executor(
            executor, [shard], tasks, workers, slurm_logs / "annotate", options=executor_options
        )
        final = make_executor(
            executor,
            [ConsolidateStep(str(job.job_file))],
            1,
            1,
            slurm_logs / "consolidate",
            depends=annotate,
            options=executor_options,
        )
        quiet_datatrove()
        try:
            final.run()  # sbatch of both jobs (datatrove submits the dependency first)
        except subprocess.CalledProcessError as exc:
            if annotate.job_id is None:  # nothing queued: leave nothing that looks like a submitted job
                shutil.rmtree(out / WORK, ignore_errors=True)
                shutil.rmtree(slurm_logs, ignore_errors=True)
                if out.is_dir() and not any(out.iterdir()):
                    out.rmdir()
            raise GazePrepError(  # sbatch printed its own reason above (datatrove does not capture it)
                f"{out}: sbatch refused the job (exit {exc.returncode}); check that Slurm answers here "
                "(sinfo) and the --executor-option values"
            ) from None
        jobs = [str(annotate.job_id), str(final.job_id)]
        return RunSummary(out, 0, 0, 0, time.perf_counter() - start, submitted=True, job_ids=jobs)

    logging_dir = out / WORK / "datatrove"
    runner = make_executor(executor, [shard], tasks, workers, logging_dir, options=executor_options)
    quiet_datatrove()
    failure: list[BaseException] = []

    def target() -> None:
        try:
            runner.run()
        except BaseException as exc:  # surfaced in the main thread below
            failure.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    _watch(job, thread, progress)
    thread.join()
    if failure:
        if not any(staged_path(out, i).exists() for i in job.selected):
            shutil.rmtree(out / WORK, ignore_errors=True)  # nothing to resume: do not block a rerun
        raise failure[0]
    errors = {i: error_path(out, i).read_text().strip() for i in job.selected if error_path(out, i).exists()}
    missing = [i for i in todo if not staged_path(out, i).exists() and i not in errors]
    if missing and not errors:
        raise GazePrepError(
            f"{out}: episodes {missing[:5]} were not annotated; see the logs in {logging_dir}"
        )
    if errors and not job.settings.skip_errors:
        first = next(iter(errors.values()))
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        staged = [i for i in job.selected if staged_path(out, i).exists()]
        if staged:
            kept = f"the {len(staged)} finished episodes are kept in {out / WORK} for the next run"
        else:  # nothing worth keeping: leave no trace of the attempt
            discard_work(out)
            kept = "nothing was kept"
        raise EpisodeErrorSummary(
            f"{first}{more}; no sidecar was written ({kept}); fix it or pass --skip-errors"
        )
    warnings = check_coverage(job.for_workers())
    manifest = consolidate_job(job.for_workers())
    problems = validate(out, job.manifest["dataset"])
    if problems:  # a bug, not a user error: say so loudly rather than hand over a broken sidecar
        clear_output(out)  # ours, just written: a rerun must not find it "already complete"
        raise SidecarError(f"{out}: consolidated sidecar failed validation (removed): {problems[0]}")
    done = manifest["episodes"]["annotated"]
    frames = sum(job.reader.episode(i).length for i in job.selected if i not in errors)
    return RunSummary(
        out,
        done,
        len(errors),
        frames,
        time.perf_counter() - start,
        errors=list(errors.values()),
        warnings=warnings,
    )


def _watch(job: Job, thread: threading.Thread, progress: bool) -> None:
    """Progress from the staged files: works the same for in-process and pool workers."""
    lengths = {i: job.reader.episode(i).length for i in job.selected}
    total = sum(lengths.values())
    start = time.perf_counter()
    bar = progress_bar(
        f"annotate {job.settings.source}",
        progress,
        "episodes {task.fields[episodes]}",
        "{task.fields[rate]} frames/s",
    )
    with bar:
        task = bar.add_task("", total=total, episodes=f"0/{len(lengths)}", rate="-")
        while True:
            alive = thread.is_alive()
            staged = [i for i in lengths if staged_path(job.out, i).exists()]
            frames = sum(lengths[i] for i in staged)
            elapsed = time.perf_counter() - start
            bar.update(
                task,
                completed=frames,
                episodes=f"{len(staged)}/{len(lengths)}",
                rate=f"{frames / elapsed:,.0f}" if elapsed > 0 and frames else "-",
            )
            if not alive:
                break
            thread.join(timeout=0.25)
