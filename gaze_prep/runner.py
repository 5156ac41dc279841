"""Plan, shard, run and consolidate an annotation job.

    plan()          main process: read the dataset with lerobot, resolve cameras / episodes / output,
                    check every input that can be checked before work starts, write `.work/job.json`
    AnnotateShard   a datatrove pipeline step: one contiguous range of episodes per task; each finished
                    episode is staged atomically (that file is the completion marker)
    consolidate     one writer turns the staged episodes into the sidecar (see sidecar.py)

The same shard step runs in-process (`--workers 1`), in datatrove's local pool, or as SLURM / Ray tasks.
A relaunch with the same settings skips staged episodes, so a killed job (even `kill -9`) resumes and
produces the same arrays as an uninterrupted one.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gaze_common.io import write_text_atomic
from gaze_prep import __version__
from gaze_prep.aggregate import WindowWeights, aggregate
from gaze_prep.bounds import check_grid_fits, check_settings, check_workers
from gaze_prep.errors import DatasetError, EpisodeError, GazePrepError, SidecarError
from gaze_prep.lerobot_io import EpisodeInfo, LeRobotReader
from gaze_prep.lifetime import die_with_parent, mark_main_process
from gaze_prep.output import output_errors, output_lock
from gaze_prep.patches import Coverage, Geometry, entropy, project, resample, uniform_patches
from gaze_prep.sidecar import (
    MANIFEST,
    SPEC_VERSION,
    WORK,
    EpisodeResult,
    consolidate,
    error_path,
    staged_path,
    validate,
)
from gaze_prep.sources import build_source
from gaze_prep.sources.base import CameraGaze, EpisodeContext, GazeSource, check_gaze


@dataclass
class AnnotateSettings:
    """Everything that decides what an annotation job computes.

    Args:
        dataset: the LeRobot v3.0 dataset directory.
        source: gaze source name (uniform, center, saliency, fixations, ...).
        source_options: the source's Config fields as strings (`--option key=value`).
        output: sidecar directory; default `<dataset>/gaze/<name>`.
        name: sidecar name under `<dataset>/gaze/`; default the source name.
        grid: P, the policy's token grid is P x P per camera.
        window: T, frames on each side of the temporal window (0 = no aggregation).
        weights: window weights: uniform, gaussian or causal.
        sigma: gaussian window sigma, in frames.
        geometry: where the frame sits in the policy's square input: stretch, pad-center, pad-topleft.
        coverage: exact (every pixel) or floor (the paper's Algorithm 1, edge pixels dropped).
        cameras: camera keys to annotate, in sidecar order; default every camera of the dataset.
        episodes: selection like "0:10", "3", "1,4,7" or "0:10,20:30"; default all.
        heatmap_size: also store aggregated heatmaps at this size (0 = not stored).
        skip_errors: record a failing episode and go on instead of stopping the job.
    """

    dataset: Path
    source: str = "saliency"
    source_options: dict[str, str] = field(default_factory=dict)
    output: Path | None = None
    name: str | None = None
    grid: int = 16
    window: int = 2
    weights: WindowWeights = WindowWeights.gaussian
    sigma: float = 1.0
    geometry: Geometry = Geometry.stretch
    coverage: Coverage = Coverage.exact
    cameras: list[str] | None = None
    episodes: str | None = None
    heatmap_size: int = 0
    skip_errors: bool = False


@dataclass
class Job:
    """A planned job: resolved settings, the parsed dataset, and the manifest it will produce."""

    settings: AnnotateSettings
    reader: LeRobotReader
    source: GazeSource
    out: Path
    cameras: list[str]
    selected: list[int]
    manifest: dict[str, Any]
    preflight_errors: dict[int, str]

    @property
    def job_file(self) -> Path:
        return self.out / WORK / "job.json"

    def frames_selected(self) -> int:
        return sum(self.reader.episode(i).length for i in self.selected)


# ------------------------------------------------------------------------------------------------ plan
def parse_episodes(spec: str | None, available: list[int]) -> list[int]:
    """'0:10,15,20:' -> sorted episode indices, each checked against the dataset."""
    if spec is None or spec.strip() in ("", ":"):
        return list(available)
    have = set(available)
    chosen: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        try:
            if ":" in part:
                lo, hi = part.split(":")
                chosen.update(range(int(lo) if lo else 0, int(hi) if hi else max(available) + 1))
            else:
                chosen.add(int(part))
        except ValueError:
            raise DatasetError(f"--episodes {spec!r}: use indices and ranges like 0:10,15")
    missing = sorted(chosen - have)
    if missing and not (":" in spec and all(m > max(available) for m in missing)):
        raise DatasetError(
            f"--episodes {spec!r}: episode(s) {missing[:5]} not in the dataset (episodes 0..{max(available)})"
        )
    return sorted(chosen & have)


def plan(settings: AnnotateSettings) -> Job:
    """Resolve and check a job without writing anything."""
    check_settings(settings)
    # Built before the dataset is read: a bad source option is reported at once.
    source = build_source(settings.source, settings.source_options)
    if settings.coverage is Coverage.floor and settings.geometry is not Geometry.stretch:
        raise GazePrepError(
            "--coverage floor reproduces the paper's Algorithm 1 and needs --geometry stretch"
        )
    reader = LeRobotReader.open(settings.dataset)
    if not reader.cameras:
        raise DatasetError(f"{reader.root}: the dataset has no video or image features to annotate")
    cameras = settings.cameras or [c.key for c in reader.cameras]
    for key in cameras:
        reader.camera(key)  # raises with the list of cameras
    check_grid_fits(settings.grid, reader, cameras)
    selected = parse_episodes(settings.episodes, [e.index for e in reader.episodes])
    if not selected:
        raise DatasetError(f"{reader.root}: no episodes selected")
    source.prepare(reader, cameras)
    preflight: dict[int, str] = {}
    for index in selected:
        try:
            reader.check_episode(reader.episode(index), cameras)
        except EpisodeError as exc:
            preflight[index] = str(exc)
    if preflight and not settings.skip_errors:
        first = next(iter(preflight.values()))
        more = f" (and {len(preflight) - 1} more episodes)" if len(preflight) > 1 else ""
        raise DatasetError(
            f"{reader.root}: {first}{more}; nothing was written; fix the dataset or pass "
            "--skip-errors to annotate the other episodes"
        )
    name = settings.name or settings.source
    out = Path(settings.output) if settings.output else reader.root / "gaze" / name
    fingerprint = reader.fingerprint()
    manifest = {
        "spec_version": SPEC_VERSION,
        "tool": {"name": "gaze-prep", "version": __version__},
        "dataset": fingerprint,
        "cameras": [
            {"key": k, "height": reader.camera(k).height, "width": reader.camera(k).width} for k in cameras
        ],
        "source": source.describe(),
        "window": {"size": settings.window, "weights": str(settings.weights), "sigma": settings.sigma},
        "patches": {
            "grid": settings.grid,
            "geometry": str(settings.geometry),
            "coverage": str(settings.coverage),
            "order": "row-major",
        },
        "heatmaps": {"size": settings.heatmap_size} if settings.heatmap_size else None,
        "episodes": {"selected": selected},
    }
    return Job(settings, reader, source, out, cameras, selected, manifest, preflight)


# ------------------------------------------------------------------------------------- one episode
def annotate_episodes(
    job_settings: dict[str, Any],
    reader: LeRobotReader,
    source: GazeSource,
    eps: list[EpisodeInfo],
    cameras: list[str],
) -> list[EpisodeResult]:
    """Source -> temporal window -> patch grid for every camera of some episodes (the source sees them
    all at once, so it may batch across them)."""
    s = job_settings
    items = [(EpisodeContext(reader, ep), reader.camera(key)) for ep in eps for key in cameras]
    gazes: list[CameraGaze] = source.predict_many(items)
    results = []
    for e, ep in enumerate(eps):
        patches, valid, peaks, ents, heats = [], [], [], [], []
        for c, key in enumerate(cameras):
            cam, gaze = reader.camera(key), gazes[e * len(cameras) + c]
            check_gaze(gaze, ep.length, f"source {source.name!r}, episode {ep.index}, camera {key!r}")
            agg, ok = aggregate(
                gaze.heatmaps, gaze.valid, s["window"], WindowWeights(s["weights"]), s["sigma"]
            )
            dist = project(
                agg, (cam.height, cam.width), s["grid"], Geometry(s["geometry"]), Coverage(s["coverage"])
            )
            n, h, w = agg.shape
            flat = agg.reshape(n, -1).argmax(axis=1)
            peak = np.stack([(flat % w + 0.5) / w, (flat // w + 0.5) / h], axis=1).astype(np.float32)
            peak[~ok] = np.nan
            patches.append(dist)
            valid.append(ok)
            peaks.append(peak)
            ents.append(entropy(dist))
            if s["heatmap_size"]:
                heats.append(resample(agg, s["heatmap_size"]).astype(np.float16))
        results.append(
            EpisodeResult(
                patches=np.stack(patches, axis=1),
                valid=np.stack(valid, axis=1),
                peaks=np.stack(peaks, axis=1),
                entropy=np.stack(ents, axis=1),
                heatmaps=np.stack(heats, axis=1) if heats else None,
            )
        )
    return results


def shard_episodes(selected: list[int], rank: int, world_size: int) -> list[int]:
    """Contiguous, balanced episode ranges: task `rank` of `world_size`."""
    return [int(i) for i in np.array_split(np.asarray(selected, dtype=np.int64), world_size)[rank]]


# -------------------------------------------------------------------------------- the datatrove step
try:
    from datatrove.pipeline.base import PipelineStep
except ImportError:  # pragma: no cover - datatrove is a dependency; this keeps --help importable
    PipelineStep = object  # type: ignore[misc,assignment]

_WORKER_STATE: dict[str, tuple[LeRobotReader, GazeSource]] = {}


class _JobStep(PipelineStep):
    """A datatrove step that carries only the job file's path, so it pickles to any executor."""

    type = "gaze-prep"

    def __init__(self, job_file: str):
        super().__init__()
        self.job_file = job_file

    def load_job(self) -> dict[str, Any]:
        return json.loads(Path(self.job_file).read_text())


class AnnotateShard(_JobStep):
    """Annotate one contiguous episode range per task."""

    name = "gaze annotate"

    def run(self, data=None, rank: int = 0, world_size: int = 1):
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
        out = Path(job["out"])
        if self.job_file not in _WORKER_STATE:  # once per process: pool workers serve many tasks
            reader = LeRobotReader.from_dict(job["reader"])
            source = build_source(job["settings"]["source"], job["settings"]["source_options"])
            source.prepare(reader, job["cameras"])
            _WORKER_STATE[self.job_file] = (reader, source)
        reader, source = _WORKER_STATE[self.job_file]
        todo = [i for i in shard_episodes(job["todo"], rank, world_size) if not staged_path(out, i).exists()]
        group = max(1, source.episodes_per_call)
        for g in range(0, len(todo), group):
            if not job["settings"]["skip_errors"] and any(out.glob(f"{WORK}/episodes/*.error.txt")):
                return  # another task failed and the user asked to stop: leave the rest for a relaunch
            self._annotate_group(job, reader, source, todo[g : g + group], out)

    def _annotate_group(
        self, job: dict, reader: LeRobotReader, source: GazeSource, indices: list[int], out: Path
    ):
        eps = [reader.episode(i) for i in indices]
        for index in indices:
            error_path(out, index).unlink(missing_ok=True)
        with self.track_time():
            try:
                results = annotate_episodes(job["settings"], reader, source, eps, job["cameras"])
            except GazePrepError as exc:
                if len(indices) > 1:  # find the episode at fault; the others still get annotated
                    for index in indices:
                        self._annotate_group(job, reader, source, [index], out)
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

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        job = self.load_job()
        out = Path(job["out"])
        # The same rule as a local run: without --skip-errors a failed or unfinished episode means no
        # sidecar. Raising fails this job, and the message lands in its Slurm log.
        errors = sorted(out.glob(f"{WORK}/episodes/*.error.txt"))
        if errors and not job["settings"]["skip_errors"]:
            more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
            raise EpisodeErrorSummary(
                f"{errors[0].read_text().strip()}{more}; no sidecar was written; "
                "fix it or pass --skip-errors, then rerun the same command"
            )
        missing = [
            i for i in job["todo"] if not staged_path(out, i).exists() and not error_path(out, i).exists()
        ]
        if missing:
            raise GazePrepError(f"{out}: episodes {missing[:5]} were not annotated; rerun the same command")
        _consolidate_from_job(job)


def _consolidate_from_job(job: dict[str, Any]) -> dict[str, Any]:
    out = Path(job["out"])
    reader = LeRobotReader.from_dict(job["reader"])
    manifest = dict(job["manifest"])
    s = job["settings"]
    uniform = np.stack(
        [
            uniform_patches(
                (reader.camera(k).height, reader.camera(k).width), s["grid"], Geometry(s["geometry"])
            )
            for k in job["cameras"]
        ]
    )
    selected = set(job["manifest"]["episodes"]["selected"])
    annotated = sum(staged_path(out, i).exists() for i in selected)
    manifest["episodes"] = {
        "selected": sorted(selected),
        "annotated": annotated,
        "failed": len(selected) - annotated,
    }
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
    consolidate(out, manifest, uniform, episodes)
    return manifest


# -------------------------------------------------------------------------------------------- execute
@dataclass
class RunSummary:
    out: Path
    episodes_done: int
    episodes_failed: int
    frames: int
    seconds: float
    already_complete: bool = False
    errors: list[str] = field(default_factory=list)
    submitted: bool = False
    job_ids: list[str] = field(default_factory=list)  # SLURM: the array job, then consolidation


def _quiet_datatrove() -> None:
    """datatrove logs every task at INFO on stderr; keep warnings and errors only (all of it stays in the
    task logs under .work/datatrove while the job runs)."""
    from loguru import logger

    logger.remove()
    # A task's exception is re-raised to run_job, which reports it (one line for OSError, a traceback
    # for a bug): datatrove's own ERROR record of it would print the traceback a second time.
    logger.add(
        sys.stderr,
        level="WARNING",
        filter=lambda record: not (record["name"] == "datatrove.executor.base" and record["exception"]),
    )


def _executor(
    kind: str,
    steps: list,
    tasks: int,
    workers: int,
    logging_dir: Path,
    depends=None,
    options: dict[str, str] | None = None,
):
    options = options or {}
    if kind == "local":
        from datatrove.executor import LocalPipelineExecutor

        class QuietLocalExecutor(LocalPipelineExecutor):
            # local_rank only selects console logging in datatrove: > 0 keeps workers' INFO lines in
            # their log files under .work/ instead of interleaving them with our progress bar.
            def _run_for_rank(self, rank: int, local_rank: int = 0, node_rank: int = -1):
                try:
                    return super()._run_for_rank(rank, local_rank=1, node_rank=node_rank)
                finally:
                    _quiet_datatrove()  # datatrove restores a DEBUG console logger after each task

        return QuietLocalExecutor(
            pipeline=steps,
            tasks=tasks,
            workers=workers,
            logging_dir=str(logging_dir),
            skip_completed=False,
            start_method="spawn",
            depends=depends,
        )
    if kind == "slurm":
        from datatrove.executor import SlurmPipelineExecutor

        kwargs: dict[str, Any] = {"time": "04:00:00", **options, **check_executor_options(kind, options)}
        if not {"venv_path", "condaenv", "env_command"} & set(kwargs) and sys.prefix != sys.base_prefix:
            # The job script runs datatrove's `launch_pickled_pipeline`, which lives in this environment's
            # bin/; sbatch exports our PATH only if the user had activated it. Activate it explicitly.
            kwargs["venv_path"] = str(Path(sys.prefix) / "bin" / "activate")
        return SlurmPipelineExecutor(
            pipeline=steps,
            tasks=tasks,
            workers=workers,
            logging_dir=str(logging_dir),
            job_name="gaze-prep",
            skip_completed=False,
            depends=depends,
            **kwargs,
        )
    if kind == "ray":
        return _ray_executor(steps, tasks, workers, logging_dir, depends, options)
    raise GazePrepError(f"--executor {kind!r}: use local, slurm or ray")


RAY_OPTIONS = ("address", "cpus_per_task", "mem_per_cpu_gb")
SLURM_LOGS = ".slurm"  # job scripts, Slurm logs and datatrove stats of `--executor slurm`, kept
SLURM_OPTIONS = (
    "partition",
    "time",
    "cpus_per_task",
    "mem_per_cpu_gb",
    "qos",
    "venv_path",
    "condaenv",
    "env_command",
    "max_array_launch_parallel",
)


def check_executor_options(kind: str, options: dict[str, str]) -> dict[str, Any]:
    """Refuse unknown or malformed `--executor-option`s before anything is written; the numeric ones
    come back converted."""
    if kind == "local":
        if options:
            raise GazePrepError("--executor-option: the local executor takes none (use --workers)")
        return {}
    if kind not in ("ray", "slurm"):
        raise GazePrepError(f"--executor {kind!r}: use local, slurm or ray")
    allowed = RAY_OPTIONS if kind == "ray" else SLURM_OPTIONS
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise GazePrepError(f"--executor-option {unknown[0]}: {kind} takes {', '.join(allowed)}")
    if kind == "slurm" and "partition" not in options:
        raise GazePrepError(
            "--executor slurm needs --executor-option partition=NAME (and optionally "
            "time=HH:MM:SS, cpus_per_task=N, mem_per_cpu_gb=N, qos=..., venv_path=...)"
        )
    numbers: dict[str, Any] = {}
    for key, number in (("cpus_per_task", int), ("mem_per_cpu_gb", float if kind == "ray" else int)):
        if key in options:
            try:
                numbers[key] = number(options[key])
            except ValueError:
                raise GazePrepError(f"--executor-option {key}={options[key]!r}: not a {number.__name__}")
            if numbers[key] <= 0:
                raise GazePrepError(f"--executor-option {key}={options[key]!r}: must be > 0")
    if "max_array_launch_parallel" in options:
        numbers["max_array_launch_parallel"] = options["max_array_launch_parallel"].lower() in (
            "1",
            "true",
            "yes",
        )
    return numbers


def _ray_executor(steps: list, tasks: int, workers: int, logging_dir: Path, depends, options: dict[str, str]):
    """datatrove's Ray executor on a cluster this process is connected to.

    datatrove expects `ray.init()` to have been called. We connect to `address=` (or `$RAY_ADDRESS`), or
    else start a local instance with `workers` CPUs; a local instance is ours, so it is shut down when the
    job ends instead of leaving Ray's daemons behind. Workers reach the dataset and the output through
    the paths in `.work/job.json`, so on a multi-node cluster both must be on a shared filesystem.
    """
    try:
        import ray
        from datatrove.executor.ray import RayPipelineExecutor
    except ImportError as exc:
        raise GazePrepError(
            f"--executor ray needs Ray: install the ray extra (`make install` does, or pip install -e '.[ray]'): {exc}"
        )
    resources = check_executor_options("ray", options)

    class OwnedRayExecutor(RayPipelineExecutor):
        # Defined here because ray is optional; cloudpickle sends the class to the workers by value.
        owns_cluster = False

        def run(self):
            try:
                super().run()
            finally:
                if self.owns_cluster and ray.is_initialized():
                    ray.shutdown()

    owns_cluster = False
    if not ray.is_initialized():
        address = options.get("address") or os.environ.get("RAY_ADDRESS")
        try:
            if address:
                ray.init(address=address, log_to_driver=False, logging_level="warning")
            else:
                _start_local_ray(ray, workers)
                owns_cluster = True
        except Exception as exc:  # ray raises bare Exception for a node that did not come up
            where = f"at {address}" if address else "locally"
            raise GazePrepError(
                f"--executor ray: could not start or reach a Ray cluster {where}: {exc}; start one with "
                "`ray start --head` and pass --executor-option address=HOST:PORT"
            )
    from loguru import logger

    if owns_cluster:  # datatrove warns that the logs need a shared filesystem: one machine shares it
        logger.disable("datatrove.executor.ray")
    try:
        executor = OwnedRayExecutor(
            pipeline=steps,
            tasks=tasks,
            workers=workers,
            logging_dir=str(logging_dir),
            skip_completed=False,
            depends=depends,
            **resources,
        )
    finally:
        logger.enable("datatrove.executor.ray")
    executor.owns_cluster = owns_cluster
    return executor


def _start_local_ray(ray, cpus: int, attempts: int = 2) -> None:
    """A local Ray instance with `cpus` CPUs.

    Ray 2.61's raylet gives its Python agents 15 s to write their port files and aborts the node when
    they are slower, which happens on a loaded machine (seen here at load 11-18 on 2 cores): try again.
    """
    for attempt in range(attempts):
        try:
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, logging_level="warning")
            return
        except Exception:
            ray.shutdown()
            if attempt == attempts - 1:
                raise


def _identity(manifest: dict[str, Any]) -> str:
    return json.dumps(manifest, sort_keys=True)


def _clear(out: Path) -> None:
    from gaze_prep.sidecar import EPISODES, FRAMES, ZARR

    (out / MANIFEST).unlink(missing_ok=True)  # first: the directory stops being a sidecar at once
    for name in (ZARR, WORK):
        if (out / name).exists():
            shutil.rmtree(out / name)
    for name in (FRAMES, EPISODES):
        (out / name).unlink(missing_ok=True)


def prepare_output(job: Job, overwrite: bool) -> bool:
    """Create `.work/job.json` or check it against a previous run. False when already complete."""
    out = job.out
    identity = _identity(job.manifest)
    if overwrite:
        _clear(out)
    elif (out / MANIFEST).exists():
        existing = json.loads((out / MANIFEST).read_text())
        existing.pop("created", None)
        existing["episodes"] = {"selected": existing["episodes"]["selected"]}
        if _identity(existing) == identity:
            return False
        if (
            existing.get("dataset") != job.manifest["dataset"]
            and existing.get("spec_version") == SPEC_VERSION
        ):
            raise SidecarError(
                f"{out}: the sidecar there was made for another dataset (or this one changed since); "
                "pass --overwrite to recompute it for this dataset, or --name/--output to keep both"
            )
        if existing.get("spec_version") != SPEC_VERSION:
            raise SidecarError(
                f"{out}: the sidecar there was written by another gaze-prep (spec "
                f"{existing.get('spec_version')}, this one writes {SPEC_VERSION}); it stays readable; "
                "pass --overwrite to rewrite it"
            )
        raise SidecarError(
            f"{out}: a sidecar made with other settings is already there; pass --overwrite to "
            "replace it or --name/--output to write another one"
        )
    elif job.job_file.exists():
        previous = json.loads(job.job_file.read_text())
        if _identity(previous["manifest"]) != identity:
            raise SidecarError(
                f"{out}: an interrupted job with other settings is there; rerun it with its own "
                "settings to finish it, or pass --overwrite to start over"
            )
    (out / WORK / "episodes").mkdir(parents=True, exist_ok=True)
    for index, message in job.preflight_errors.items():
        write_text_atomic(error_path(out, index), message + "\n")
    todo = [i for i in job.selected if i not in job.preflight_errors]
    settings = {
        k: (str(v) if isinstance(v, Path | WindowWeights | Geometry | Coverage) else v)
        for k, v in asdict(job.settings).items()
    }
    payload = {
        "out": str(out),
        "settings": settings,
        "reader": job.reader.to_dict(),
        "cameras": job.cameras,
        "todo": todo,
        "manifest": job.manifest,
    }
    write_text_atomic(job.job_file, json.dumps(payload) + "\n")
    return True


def run_job(
    job: Job,
    executor: str = "local",
    workers: int = 1,
    overwrite: bool = False,
    executor_options: dict[str, str] | None = None,
    progress: bool = True,
) -> RunSummary:
    """Run a planned job to a complete sidecar (or submit it, for SLURM), holding the output's lock."""
    check_workers(workers)
    check_executor_options(executor, executor_options or {})
    mark_main_process()  # workers started from here die with this process
    with output_lock(job.out), output_errors(job.out):
        summary = _run_job(job, executor, workers, overwrite, executor_options, progress)
        if (job.out / MANIFEST).exists() and (job.out / WORK).exists() and not summary.submitted:
            shutil.rmtree(job.out / WORK)  # left by a run killed after publishing: a sidecar holds none
        return summary


def _run_job(
    job: Job,
    executor: str,
    workers: int,
    overwrite: bool,
    executor_options: dict[str, str] | None,
    progress: bool,
) -> RunSummary:
    start = time.perf_counter()
    out = job.out
    if not prepare_output(job, overwrite):
        return RunSummary(out, len(job.selected), 0, job.frames_selected(), 0.0, already_complete=True)
    todo = [i for i in job.selected if i not in job.preflight_errors]
    tasks = max(1, min(len(todo), max(workers, 1) * 4))  # several tasks per worker balance uneven episodes
    if executor == "ray":  # each Ray task is a fresh actor process (5-15 s to start here): one per worker
        tasks = max(1, min(len(todo), max(workers, 1)))
    logging_dir = out / WORK / "datatrove"
    shard = AnnotateShard(str(job.job_file))
    if executor == "slurm":
        # Not under .work/: consolidation removes .work/ while Slurm still writes the jobs' logs and
        # datatrove's stats, and these logs are the only record of a batch job.
        slurm_logs = out / SLURM_LOGS
        annotate = _executor(
            "slurm", [shard], tasks, workers, slurm_logs / "annotate", options=executor_options
        )
        final = _executor(
            "slurm",
            [ConsolidateStep(str(job.job_file))],
            1,
            1,
            slurm_logs / "consolidate",
            depends=annotate,
            options=executor_options,
        )
        _quiet_datatrove()
        final.run()
        jobs = [str(annotate.job_id), str(final.job_id)]
        return RunSummary(out, 0, 0, 0, time.perf_counter() - start, submitted=True, job_ids=jobs)

    runner = _executor(executor, [shard], tasks, workers, logging_dir, options=executor_options)
    _quiet_datatrove()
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
            shutil.rmtree(out / WORK)
            if out.is_dir() and not any(out.iterdir()):
                out.rmdir()
            kept = "nothing was kept"
        raise EpisodeErrorSummary(
            f"{first}{more}; no sidecar was written ({kept}); fix it or pass --skip-errors"
        )
    manifest = _consolidate_from_job(json.loads(job.job_file.read_text()))
    problems = validate(out, job.manifest["dataset"])
    if problems:  # a bug, not a user error: say so loudly rather than hand over a broken sidecar
        raise SidecarError(f"{out}: consolidated sidecar failed validation: {problems[0]}")
    done = manifest["episodes"]["annotated"]
    frames = sum(job.reader.episode(i).length for i in job.selected if i not in errors)
    return RunSummary(
        out, done, len(errors), frames, time.perf_counter() - start, errors=list(errors.values())
    )


class EpisodeErrorSummary(GazePrepError):
    """At least one episode failed and --skip-errors was not given."""


def _watch(job: Job, thread: threading.Thread, progress: bool) -> None:
    """Progress from the staged files: works the same for in-process and pool workers."""
    from gaze_common.progress import progress_bar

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


def describe_plan(job: Job, workers: int, executor: str) -> str:
    cams = ", ".join(f"{k} ({job.reader.camera(k).width}x{job.reader.camera(k).height})" for k in job.cameras)
    lines = [
        f"dataset   {job.reader.root} (LeRobot {job.reader.codebase_version}, {job.reader.fps} fps, "
        f"{len(job.reader.episodes)} episodes, {job.reader.total_frames} frames)",
        f"cameras   {cams}",
        f"episodes  {len(job.selected)} selected, {job.frames_selected()} frames"
        + (f", {len(job.preflight_errors)} unreadable (skipped)" if job.preflight_errors else ""),
        f"source    {job.settings.source} {json.dumps(job.manifest['source']['config'])}",
        f"window    T={job.settings.window} {job.settings.weights} (sigma {job.settings.sigma})",
        f"patches   {job.settings.grid}x{job.settings.grid}, {job.settings.geometry}, {job.settings.coverage}",
        f"output    {job.out}",
        f"executor  {executor}, {workers} worker(s)",
    ]
    lines += [f"note      {line}" for line in job.source.notes()]
    return "\n".join(lines)
