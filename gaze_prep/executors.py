"""datatrove executors for annotate: one factory (local pool, Slurm, Ray) and the checks of their options."""

from __future__ import annotations

import logging
import os
import sys
from enum import StrEnum
from pathlib import Path
from typing import Any

from gaze_prep.errors import GazePrepError


class ExecutorKind(StrEnum):
    local = "local"
    slurm = "slurm"
    ray = "ray"


RAY_OPTIONS = ("address", "cpus_per_task", "mem_per_cpu_gb")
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
    if kind == ExecutorKind.local:
        if options:
            raise GazePrepError("--executor-option: the local executor takes none (use --workers)")
        return {}
    if kind not in (ExecutorKind.ray, ExecutorKind.slurm):
        raise GazePrepError(f"--executor {kind!r}: use local, slurm or ray")
    allowed = RAY_OPTIONS if kind == ExecutorKind.ray else SLURM_OPTIONS
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise GazePrepError(f"--executor-option {unknown[0]}: {kind} takes {', '.join(allowed)}")
    if kind == ExecutorKind.slurm and "partition" not in options:
        raise GazePrepError(
            "--executor slurm needs --executor-option partition=NAME (and optionally "
            "time=HH:MM:SS, cpus_per_task=N, mem_per_cpu_gb=N, qos=..., venv_path=...)"
        )
    numbers: dict[str, Any] = {}
    number_types: tuple[tuple[str, type[int] | type[float]], ...] = (
        ("cpus_per_task", int),
        ("mem_per_cpu_gb", float if kind == ExecutorKind.ray else int),
    )
    for key, number in number_types:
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


def quiet_datatrove() -> None:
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


def make_executor(
    kind: str,
    steps: list[Any],
    tasks: int,
    workers: int,
    logging_dir: Path,
    depends: Any = None,
    options: dict[str, str] | None = None,
) -> Any:
    """A datatrove executor of `kind` over `steps`. Every kind gets the same pipeline, task count, log
    folder and dependency, and never skips completed tasks (episodes carry their own completion marker)."""
    options = options or {}
    common: dict[str, Any] = {
        "pipeline": steps,
        "tasks": tasks,
        "workers": workers,
        "logging_dir": str(logging_dir),
        "skip_completed": False,
        "depends": depends,
    }
    if kind == ExecutorKind.local:
        return _local_executor(common)
    if kind == ExecutorKind.slurm:
        return _slurm_executor(common, options)
    if kind == ExecutorKind.ray:
        return _ray_executor(common, workers, options)
    raise GazePrepError(f"--executor {kind!r}: use local, slurm or ray")


def _local_executor(common: dict[str, Any]) -> Any:
    from datatrove.executor import LocalPipelineExecutor

    class QuietLocalExecutor(LocalPipelineExecutor):
        # local_rank only selects console logging in datatrove: > 0 keeps workers' INFO lines in
        # their log files under .work/ instead of interleaving them with our progress bar.
        def _run_for_rank(self, rank: int, local_rank: int = 0, node_rank: int = -1) -> Any:
            try:
                return super()._run_for_rank(rank, local_rank=1, node_rank=node_rank)
            finally:
                quiet_datatrove()  # datatrove restores a DEBUG console logger after each task

    return QuietLocalExecutor(**common, start_method="spawn")


def _slurm_executor(common: dict[str, Any], options: dict[str, str]) -> Any:
    from datatrove.executor import SlurmPipelineExecutor

    kwargs: dict[str, Any] = {
        "time": "04:00:00",
        **options,
        **check_executor_options(ExecutorKind.slurm, options),
    }
    if not {"venv_path", "condaenv", "env_command"} & set(kwargs) and sys.prefix != sys.base_prefix:
        # The job script runs datatrove's `launch_pickled_pipeline`, which lives in this environment's
        # bin/; sbatch exports our PATH only if the user had activated it. Activate it explicitly.
        kwargs["venv_path"] = str(Path(sys.prefix) / "bin" / "activate")
    return SlurmPipelineExecutor(**common, job_name="gaze-prep", **kwargs)


def _ray_executor(common: dict[str, Any], workers: int, options: dict[str, str]) -> Any:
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
    resources = check_executor_options(ExecutorKind.ray, options)

    class OwnedRayExecutor(RayPipelineExecutor):
        # Defined here because ray is optional; cloudpickle sends the class to the workers by value.
        owns_cluster = False

        def run(self) -> None:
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
                ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
            else:
                start_local_ray(ray, workers)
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
        executor = OwnedRayExecutor(**common, **resources)
    finally:
        logger.enable("datatrove.executor.ray")
    executor.owns_cluster = owns_cluster
    return executor


def start_local_ray(ray: Any, cpus: int, attempts: int = 2) -> None:
    """A local Ray instance with `cpus` CPUs.

    Ray 2.61's raylet gives its Python agents 15 s to write their port files and aborts the node when
    they are slower, which happens on a loaded machine (seen here at load 11-18 on 2 cores): try again.
    """
    for attempt in range(attempts):
        try:
            ray.init(
                num_cpus=cpus, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING
            )
            return
        except Exception:
            ray.shutdown()
            if attempt == attempts - 1:
                raise
