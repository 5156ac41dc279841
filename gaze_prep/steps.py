"""The datatrove pipeline steps of annotate: shards of episodes, then one consolidation into the sidecar.

Each step carries only the path of `.work/job.json`, so it pickles to any executor (local pool, Slurm,
Ray). A shard stages every finished episode atomically; that file is the episode's completion marker, so
a relaunch skips it.
"""

from __future__ import annotations

import json
import os
import socket
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from datatrove.pipeline.base import PipelineStep

from gaze_common.errors import GazeVlaError
from gaze_common.io import write_text_atomic
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.patches import uniform_patches
from gaze_common.sidecar import WORK
from gaze_prep.annotate_episode import annotate_episodes
from gaze_prep.errors import GazePrepError
from gaze_prep.lifetime import die_with_parent
from gaze_prep.sidecar_layout import JobFile, discard_work, published_manifest
from gaze_prep.sidecar_write import consolidate, error_path, staged_path
from gaze_prep.sources import build_source
from gaze_prep.sources.base import GazeSource


class EpisodeErrorSummary(GazePrepError):
    """At least one episode failed and --skip-errors was not given."""


def shard_episodes(selected: list[int], rank: int, world_size: int) -> list[int]:
    """Contiguous, balanced episode ranges: task `rank` of `world_size`."""
    return [int(i) for i in np.array_split(np.asarray(selected, dtype=np.int64), world_size)[rank]]


def _error_files(out: Path) -> Iterator[Path]:
    return out.glob(f"{WORK}/episodes/*.error.txt")


def failed_episodes(out: Path) -> list[Path]:
    """The error files of the episodes that failed so far, in episode order."""
    return sorted(_error_files(out))


_WORKER_STATE: dict[str, tuple[LeRobotReader, GazeSource, Path]] = {}
RUNTIME = "runtime"  # .work/runtime/: one record per worker process (GazeSource.runtime_record)


def runtime_records(out: Path) -> list[dict[str, Any]]:
    """The worker processes' run-time records of a job, for its manifest's `runtime`."""
    return [json.loads(p.read_text()) for p in sorted((out / WORK / RUNTIME).glob("*.json"))]


class _JobStep(PipelineStep):
    """A datatrove step that carries only the job file's path, so it pickles to any executor."""

    type = "gaze-prep"

    def __init__(self, job_file: str):
        super().__init__()
        self.job_file = job_file

    def load_job(self) -> JobFile:
        return JobFile.load(Path(self.job_file))


class AnnotateShard(_JobStep):
    """Annotate one contiguous episode range per task."""

    name = "gaze annotate"

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        die_with_parent()  # a pool worker must not outlive the annotate process (kill -9 of it alone)
        try:
            self._run(rank, world_size)
        except OSError:
            # The output cannot be written (full disk, read-only...): run_job reports it in one line.
            # datatrove's task logger would print the traceback on the console first; drop its sinks.
            from loguru import logger

            logger.remove()
            raise

    def _run(self, rank: int, world_size: int) -> None:
        job = self.load_job()
        if self.job_file not in _WORKER_STATE:  # once per process: pool workers serve many tasks
            source = build_source(job.settings.source, job.settings.source_options)
            source.prepare(job.reader, job.cameras)
            record = (
                job.out / WORK / RUNTIME / f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}.json"
            )
            _WORKER_STATE[self.job_file] = (job.reader, source, record)
        reader, source, record = _WORKER_STATE[self.job_file]
        todo = [i for i in shard_episodes(job.todo, rank, world_size) if not staged_path(job.out, i).exists()]
        group = max(1, source.episodes_per_call)
        for g in range(0, len(todo), group):
            if not job.settings.skip_errors and any(_error_files(job.out)):  # stops at the first
                return  # another task failed and the user asked to stop: leave the rest for a relaunch
            self._annotate_group(job, reader, source, todo[g : g + group])
            if runtime := source.runtime_record():
                record.parent.mkdir(exist_ok=True)
                write_text_atomic(record, json.dumps({"host": socket.gethostname(), **runtime}) + "\n")

    def _annotate_group(
        self, job: JobFile, reader: LeRobotReader, source: GazeSource, indices: list[int]
    ) -> None:
        out = job.out
        eps = [reader.episode(i) for i in indices]
        for index in indices:
            error_path(out, index).unlink(missing_ok=True)
        with self.track_time():
            try:
                results = annotate_episodes(job.settings, reader, source, eps, job.cameras)
            except GazeVlaError as exc:  # gaze_prep's errors and the dataset's (gaze_common)
                if len(indices) > 1:  # find the episode at fault; the others still get annotated
                    for index in indices:
                        self._annotate_group(job, reader, source, [index])
                    return
                # Recorded, not raised: the main process reports it as one line, and a relaunch
                # retries it. Bugs (other exceptions) propagate with their traceback.
                write_text_atomic(error_path(out, indices[0]), str(exc) + "\n")
                return
        for ep, result in zip(eps, results, strict=True):
            result.save(staged_path(out, ep.index))
            self.stat_update("episodes")
            self.stat_update("frames", value=ep.length)


class ConsolidateStep(_JobStep):
    """The final single task: staged episodes -> sidecar (a dependent job on SLURM)."""

    name = "gaze consolidate"

    def run(self, data: Any = None, rank: int = 0, world_size: int = 1) -> None:
        job = self.load_job()
        out = job.out
        # The same rule as a local run: without --skip-errors a failed or unfinished episode means no
        # sidecar. Raising fails this job, and the message lands in its Slurm log.
        errors = failed_episodes(out)
        if errors and not job.settings.skip_errors:
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise EpisodeErrorSummary(
                f"{errors[0].read_text().strip()}{more}; no sidecar was written; "
                "fix it or pass --skip-errors, then rerun the same command"
            )
        missing = [
            i for i in job.todo if not staged_path(out, i).exists() and not error_path(out, i).exists()
        ]
        if missing:
            raise GazePrepError(f"{out}: episodes {missing[:5]} were not annotated; rerun the same command")
        for warning in check_coverage(job):
            print(f"warning: {warning}")  # lands in the consolidation job's Slurm log
        consolidate_job(job)


LOW_COVERAGE = 0.1  # below this fraction of annotated frames with gaze, annotate warns


def check_coverage(job: JobFile) -> list[str]:
    """Refuse a job whose staged episodes give some camera no valid frame (the sidecar would be all
    uniform rows: training on it is training without gaze); warnings for cameras with little gaze.

    A refused job's staged episodes are discarded: rerunning the same settings gives the same."""
    out = job.out
    staged = [i for i in job.todo if staged_path(out, i).exists()]
    counts = np.zeros(len(job.cameras), np.int64)
    frames = 0
    for index in staged:
        with np.load(staged_path(out, index), allow_pickle=False) as z:
            valid = z["valid"]  # only this array is read from the file
        counts += valid.sum(axis=0)
        frames += len(valid)
    source = f"source {job.settings.source} {job.manifest['source']['config']}"
    if not staged:
        errors = failed_episodes(out)
        first = errors[0].read_text().strip() if errors else "no episode to annotate"
        discard_work(out)
        raise EpisodeErrorSummary(
            f"{out}: no episode could be annotated ({len(errors)} failed; first: {first}); "
            "no sidecar was written"
        )
    empty = [k for k, n in zip(job.cameras, counts, strict=True) if n == 0]
    if empty:
        discard_work(out)
        raise GazePrepError(
            f"{out}: the {source} found no gaze for camera(s) {', '.join(empty)} in any of the {frames} "
            "annotated frames; no sidecar was written; check the source's options or input (e.g. "
            "-o sigma, the fixation table), or leave the camera out with --cameras"
        )
    return [
        f"{out}: camera {key} has gaze on only {n / frames:.1%} of the {frames} annotated frames ({n}); "
        "the rest train as uniform rows; check the source's options or input"
        for key, n in zip(job.cameras, counts, strict=True)
        if n < LOW_COVERAGE * frames
    ]


def consolidate_job(job: JobFile) -> dict[str, Any]:
    """Consolidate a job's staged episodes into its sidecar; returns the published manifest."""
    reader, out = job.reader, job.out
    uniform = np.stack(
        [
            uniform_patches(
                (reader.camera(k).height, reader.camera(k).width), job.settings.grid, job.settings.geometry
            )
            for k in job.cameras
        ]
    )
    selected = set(job.manifest["episodes"]["selected"])
    manifest = published_manifest(job.manifest, sum(staged_path(out, i).exists() for i in selected))
    if runtime := runtime_records(out):
        manifest["runtime"] = runtime
    episodes = [
        {
            "index": e.index,
            "length": e.length,
            "from_index": e.from_index,
            "to_index": e.to_index,
            "selected": e.index in selected,
        }
        for e in reader.episodes
    ]
    return consolidate(out, manifest, uniform, episodes)
