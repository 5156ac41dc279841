"""`gaze-prep`: annotate a LeRobot v3.0 dataset with gaze, then validate, inspect and render the sidecar.

The CLI is a thin layer over plan.py / runner.py / sidecar.py / render.py. Heavy modules (lerobot, torch,
zarr, datatrove) are imported inside the commands so that `--help` answers at once. A command's options
are derived from its settings dataclasses (`AnnotateSettings`, `FinetuneSettings`, ...), so `--help` shows
what a run really uses.
"""

from __future__ import annotations

from typing import Any

import typer

from gaze_common import settings_cli
from gaze_common.cli import command_app, friendly, key_values
from gaze_common.device import check_device
from gaze_common.output import check_output_file
from gaze_common.settings_cli import Progress
from gaze_prep.command_settings import (
    CollectSettings,
    RenderSettings,
    SidecarArgument,
    SidecarDataset,
    ValidateSettings,
    ViewSettings,
)
from gaze_prep.errors import GazePrepError
from gaze_prep.finetune_settings import FinetuneSettings
from gaze_prep.settings import AnnotateRun, AnnotateSettings, SourceFlags, for_policy

app = command_app(
    "Precompute gaze for a LeRobot v3.0 dataset into an aligned sidecar (Zarr + Parquet + manifest). "
    "The dataset itself is never modified.",
    "gaze-prep",
)

# Each command's options are the flagged fields of its settings dataclasses (gaze_common.settings_cli):
# a setting's flag, help, default, range and choices are declared once, on its field.
ANNOTATE_SECTIONS = (AnnotateSettings, SourceFlags, AnnotateRun, Progress)
FINETUNE_SECTIONS = (FinetuneSettings, Progress)
VALIDATE_SECTIONS = (SidecarArgument, ValidateSettings)
INSPECT_SECTIONS = (SidecarArgument,)
RENDER_SECTIONS = (SidecarArgument, RenderSettings, SidecarDataset)
VIEW_SECTIONS = (SidecarArgument, ViewSettings, SidecarDataset)
COLLECT_SECTIONS = (CollectSettings,)


@app.command()
@friendly
def annotate(ctx: typer.Context, **values: Any) -> None:
    """Run a gaze source over every episode and write the sidecar. Rerun the same command to resume."""
    from gaze_prep.bounds import check_workers
    from gaze_prep.executors import check_executor_options
    from gaze_prep.plan import describe_plan, plan
    from gaze_prep.runner import run_job

    run = settings_cli.build(AnnotateRun, values)
    check_workers(run.workers)
    executor_options = key_values(run.executor_option, "--executor-option")
    check_executor_options(run.executor.value, executor_options)  # a --dry-run checks them too
    settings = settings_cli.build(AnnotateSettings, values)
    settings.source_options = settings_cli.build(SourceFlags, values).source_options(settings.source)
    if run.for_policy is not None:
        settings = for_policy(settings, run.for_policy, _given(ctx, "grid"), _given(ctx, "geometry"))
    progress = settings_cli.build(Progress, values).progress
    job = plan(settings)
    typer.echo(describe_plan(job, run.workers, run.executor.value))
    if run.dry_run:
        typer.echo("dry run: nothing written")
        return
    summary = run_job(
        job,
        run.executor.value,
        run.workers,
        run.overwrite,
        executor_options,
        progress=progress,
    )
    if summary.already_complete:
        typer.echo(f"already complete: {summary.out} (same settings; --overwrite recomputes it)")
    elif summary.submitted:
        annotate_job, consolidate_job = summary.job_ids
        typer.echo(
            f"submitted to SLURM: array job {annotate_job}, then consolidation job {consolidate_job}; the "
            f"sidecar appears at {summary.out} when that ends (logs: {summary.out}/.slurm); "
            "if a job fails, rerun the same command: finished episodes are kept"
        )
    else:
        rate = summary.frames / summary.seconds if summary.seconds else 0.0
        typer.echo(
            f"annotated {summary.episodes_done} episodes ({summary.frames} frames) in {summary.seconds:.1f} s, "
            f"{rate:,.0f} frames/s; {summary.episodes_failed} failed"
        )
        for message in summary.errors:
            typer.echo(f"  failed: {message}")
        for message in summary.warnings:
            typer.echo(f"warning: {message}", err=True)
        typer.echo(f"sidecar: {summary.out}")


settings_cli.command(annotate, *(settings_cli.options(kind) for kind in ANNOTATE_SECTIONS))


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the user typed the option of parameter `name` (not its default)."""
    source = ctx.get_parameter_source(name)  # typer's own click: compared by name
    return source is not None and source.name != "DEFAULT"


@app.command()
@friendly
def validate(**values: Any) -> None:
    """Check a sidecar against the spec (data_specs/gaze-sidecar.md) and optionally its dataset."""
    from gaze_prep.sidecar_validate import validate as validate_sidecar

    sidecar = settings_cli.build(SidecarArgument, values).sidecar
    dataset = settings_cli.build(ValidateSettings, values).dataset
    fingerprint = None
    if dataset is not None:
        from gaze_common.lerobot_io import LeRobotReader

        fingerprint = LeRobotReader.open(dataset).fingerprint()
    problems = validate_sidecar(sidecar, fingerprint)
    for problem in problems:
        typer.echo(f"invalid: {problem}", err=True)
    if problems:
        raise typer.Exit(1)
    from gaze_common.sidecar import GazeSidecar

    if "checksums" not in GazeSidecar(sidecar).manifest:
        typer.echo(
            f"valid: {sidecar} (it carries no checksums, written before spec 1.2: the order of its rows "
            "and cameras cannot be verified; annotate --overwrite adds them)"
        )
    else:
        typer.echo(f"valid: {sidecar}")


settings_cli.command(validate, *(settings_cli.options(kind) for kind in VALIDATE_SECTIONS))


@app.command()
@friendly
def inspect(**values: Any) -> None:
    """Summary per camera: coverage, entropy, spread of the gaze peak, episode status."""
    from rich.console import Console

    from gaze_prep.summary import summary_table

    console = Console()
    if not console.is_terminal:
        console = Console(width=200)  # piped output: never truncate camera keys to 80 columns
    console.print(summary_table(settings_cli.build(SidecarArgument, values).sidecar))


settings_cli.command(inspect, *(settings_cli.options(kind) for kind in INSPECT_SECTIONS))


@app.command()
@friendly
def render(**values: Any) -> None:
    """Draw the aggregated gaze over the episode's frames (PNG grid, optional MP4)."""
    from gaze_common.render import render_episode

    sidecar = settings_cli.build(SidecarArgument, values).sidecar
    dataset = settings_cli.build(SidecarDataset, values).dataset
    s = settings_cli.build(RenderSettings, values)
    settings_cli.check(s, GazePrepError)
    for path in render_episode(sidecar, s.episode, dataset, s.out, s.frames, s.mp4):
        typer.echo(f"wrote {path}")


settings_cli.command(render, *(settings_cli.options(kind) for kind in RENDER_SECTIONS))


@app.command("finetune-glc")
@friendly
def finetune_glc(**values: Any) -> None:
    """Fine-tune GLC on a dataset with gaze labels from a fixations or kinematic sidecar (GLC's KL loss)."""
    from gaze_prep.sources.glc.finetune import finetune

    settings = settings_cli.build(FinetuneSettings, values)
    settings_cli.check(settings, GazePrepError)
    check_device(settings.device, error=GazePrepError)
    progress = settings_cli.build(Progress, values).progress
    losses = finetune(settings, progress=progress)
    if losses:
        typer.echo(
            f"trained {len(losses)} steps; loss {losses[0]:.4f} -> {losses[-1]:.4f}; weights: {settings.out}"
        )
    else:
        typer.echo(f"nothing to do: {settings.out} has already run {settings.steps} steps")


settings_cli.command(finetune_glc, *(settings_cli.options(kind) for kind in FINETUNE_SECTIONS))


@app.command()
@friendly
def collect(**values: Any) -> None:
    """Serve a local page that records where people point while episodes play (a fixation table for
    annotate --source fixations). Start it again to resume: recorded clips are kept per participant."""
    from gaze_prep.collect.server import run

    s = settings_cli.build(CollectSettings, values)
    settings_cli.check(s, GazePrepError)
    run(s.dataset, s.out, s.episodes, s.cameras, s.host, s.port, s.transcode, typer.echo)


settings_cli.command(collect, *(settings_cli.options(kind) for kind in COLLECT_SECTIONS))


@app.command()
@friendly
def view(**values: Any) -> None:
    """Write a rerun recording (.rrd) of episodes: frames with the sidecar's gaze over them, and a run's
    attention and overlap, with the instruction, state and actions on one timeline."""
    from gaze_prep.view import spawn_viewer, write_recording

    sidecar = settings_cli.build(SidecarArgument, values).sidecar
    dataset = settings_cli.build(SidecarDataset, values).dataset
    s = settings_cli.build(ViewSettings, values)
    settings_cli.check(s, GazePrepError)
    if s.run is not None:  # only a run's policy runs on it
        check_device(s.device, error=GazePrepError)
    if s.out is not None:
        check_output_file(s.out, "--out", GazePrepError)
    path = write_recording(sidecar, s.episodes, dataset, s.run, s.k, s.out, s.device)
    typer.echo(f"wrote {path} (open it with: rerun {path})")
    if s.spawn:
        spawn_viewer(path)


settings_cli.command(view, *(settings_cli.options(kind) for kind in VIEW_SECTIONS))


def main() -> None:
    app(prog_name="gaze-prep")


if __name__ == "__main__":
    main()
