"""`gaze-prep`: annotate a LeRobot v3.0 dataset with gaze, then validate, inspect and render the sidecar.

The CLI is a thin layer over plan.py / runner.py / sidecar.py / render.py. Heavy modules (lerobot, torch,
zarr, datatrove) are imported inside the commands so that `--help` answers at once. Defaults come from the
settings dataclasses (`AnnotateSettings`, `FinetuneSettings`), so `--help` shows what a run really uses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaze_common.cli import command_app, friendly, key_values
from gaze_common.patches import Coverage, Geometry
from gaze_prep.aggregate import WindowWeights
from gaze_prep.executors import ExecutorKind
from gaze_prep.finetune_settings import FinetuneSettings, GLCArchitecture
from gaze_prep.settings import AnnotateSettings, GLCPrecision
from gaze_prep.sources import SourceName

app = command_app(
    "Precompute gaze for a LeRobot v3.0 dataset into an aligned sidecar (Zarr + Parquet + manifest). "
    "The dataset itself is never modified.",
    "gaze-prep",
)

# The defaults of every option that has a setting: one place to change them.
ANNOTATE = AnnotateSettings(dataset=Path())
FINETUNE = FinetuneSettings(dataset=Path(), labels=Path(), out=Path())


@app.command()
@friendly
def annotate(
    dataset: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset directory (holds meta/info.json).")],
    source: Annotated[
        SourceName, typer.Option(help="Gaze source (docs/guide.md's Gaze sources section explains each).")
    ] = SourceName(ANNOTATE.source),
    output: Annotated[
        Path | None, typer.Option(help="Sidecar directory (default: DATASET/gaze/NAME).")
    ] = None,
    name: Annotated[
        str | None, typer.Option(help="Sidecar name under DATASET/gaze/ (default: the source).")
    ] = None,
    patch_grid: Annotated[
        int, typer.Option(help="P: the policy sees P x P tokens per camera.")
    ] = ANNOTATE.grid,
    window: Annotated[
        int, typer.Option(help="T: aggregate heatmaps over T frames on each side (0 = off).")
    ] = ANNOTATE.window,
    weights: Annotated[
        WindowWeights, typer.Option(help="Window weights (causal = past frames only).")
    ] = ANNOTATE.weights,
    sigma: Annotated[float, typer.Option(help="Sigma of the gaussian window, in frames.")] = ANNOTATE.sigma,
    geometry: Annotated[
        Geometry,
        typer.Option(
            help="How frames map onto the policy's square input: resized, letterboxed, or padded right/bottom."
        ),
    ] = ANNOTATE.geometry,
    coverage: Annotated[
        Coverage,
        typer.Option(help="exact: every pixel counts; floor: the paper's Algorithm 1 (drops edge pixels)."),
    ] = ANNOTATE.coverage,
    cameras: Annotated[str | None, typer.Option(help="Comma-separated camera keys (default: all).")] = None,
    episodes: Annotated[str | None, typer.Option(help="Episodes, e.g. 0:10 or 1,4,7 (default: all).")] = None,
    fixations: Annotated[
        Path | None, typer.Option(help="Fixation table for --source fixations (CSV/Parquet).")
    ] = None,
    checkpoint: Annotated[
        Path | None, typer.Option(help="GLC weights for --source glc (.pyth / .pt / .safetensors).")
    ] = None,
    device: Annotated[str | None, typer.Option(help="Device for --source glc: cpu, cuda, cuda:1 ...")] = None,
    precision: Annotated[
        GLCPrecision | None,
        typer.Option(
            help="Arithmetic for --source glc: auto (default: bf16 on CUDA, fp32 on the CPU), fp32, bf16 "
            "(autocast) or int8 (CPU: dynamically quantised linear layers). bf16 and int8 change the maps "
            "slightly; see docs/guide.md."
        ),
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option(
            "--option", "-o", help="Source option KEY=VALUE (repeatable), e.g. -o sigma=0.2 for center."
        ),
    ] = None,
    heatmap_size: Annotated[
        int, typer.Option(help="Also store aggregated heatmaps at SxS (0 = no).")
    ] = ANNOTATE.heatmap_size,
    workers: Annotated[int, typer.Option(help="Parallel worker processes.")] = 1,
    executor: Annotated[
        ExecutorKind,
        typer.Option(help="datatrove executor: local (process pool), ray (a Ray cluster) or slurm (sbatch)."),
    ] = ExecutorKind.local,
    executor_option: Annotated[
        list[str] | None,
        typer.Option(
            help="Executor setting KEY=VALUE (repeatable). ray: address (a running cluster; default "
            "$RAY_ADDRESS, else a local instance with --workers CPUs), cpus_per_task, mem_per_cpu_gb. "
            "slurm: partition (required), time, cpus_per_task, mem_per_cpu_gb, qos, venv_path, condaenv, "
            "env_command."
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing sidecar or interrupted job.")] = False,
    skip_errors: Annotated[
        bool, typer.Option(help="Record failing episodes and annotate the rest.")
    ] = ANNOTATE.skip_errors,
    dry_run: Annotated[bool, typer.Option(help="Check inputs and print the plan; write nothing.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Run a gaze source over every episode and write the sidecar. Rerun the same command to resume."""
    from gaze_prep.bounds import check_workers
    from gaze_prep.errors import SourceConfigError
    from gaze_prep.plan import describe_plan, plan
    from gaze_prep.runner import run_job

    check_workers(workers)

    options = key_values(option, "--option")
    if fixations is not None:
        options["file"] = str(fixations)
    if checkpoint is not None:
        options["checkpoint"] = str(checkpoint)
    if device is not None:
        options["device"] = device
    if precision is not None:
        if source.value != "glc":
            raise SourceConfigError(f"--precision {precision.value}: applies to --source glc only")
        options["precision"] = precision.value
    settings = AnnotateSettings(
        dataset=dataset,
        source=source.value,
        source_options=options,
        output=output,
        name=name,
        grid=patch_grid,
        window=window,
        weights=weights,
        sigma=sigma,
        geometry=geometry,
        coverage=coverage,
        cameras=cameras.split(",") if cameras else None,
        episodes=episodes,
        heatmap_size=heatmap_size,
        skip_errors=skip_errors,
    )
    job = plan(settings)
    typer.echo(describe_plan(job, workers, executor.value))
    if dry_run:
        typer.echo("dry run: nothing written")
        return
    summary = run_job(
        job,
        executor.value,
        workers,
        overwrite,
        key_values(executor_option, "--executor-option"),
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


@app.command()
@friendly
def validate(
    sidecar: Annotated[Path, typer.Argument(help="Sidecar directory (holds manifest.json).")],
    dataset: Annotated[
        Path | None, typer.Option(help="Also check that the sidecar matches this dataset.")
    ] = None,
) -> None:
    """Check a sidecar against the spec (data_specs/gaze-sidecar.md) and optionally its dataset."""
    from gaze_prep.sidecar_validate import validate as validate_sidecar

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


@app.command()
@friendly
def inspect(sidecar: Annotated[Path, typer.Argument(help="Sidecar directory.")]) -> None:
    """Summary per camera: coverage, entropy, spread of the gaze peak, episode status."""
    from rich.console import Console

    from gaze_prep.summary import summary_table

    console = Console()
    if not console.is_terminal:
        console = Console(width=200)  # piped output: never truncate camera keys to 80 columns
    console.print(summary_table(sidecar))


@app.command()
@friendly
def render(
    sidecar: Annotated[Path, typer.Argument(help="Sidecar directory.")],
    episode: Annotated[int, typer.Option(help="Episode index to render.")],
    dataset: Annotated[
        Path | None, typer.Option(help="Dataset directory (default: the sidecar's grandparent).")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Output folder (default: SIDECAR/render).")] = None,
    frames: Annotated[int, typer.Option(help="Frames in the PNG grid (evenly spaced).")] = 8,
    mp4: Annotated[bool, typer.Option(help="Also write an MP4 of every frame.")] = False,
) -> None:
    """Draw the aggregated gaze over the episode's frames (PNG grid, optional MP4)."""
    from gaze_common.render import render_episode

    for path in render_episode(sidecar, episode, dataset, out, frames, mp4):
        typer.echo(f"wrote {path}")


@app.command("finetune-glc")
@friendly
def finetune_glc(
    dataset: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset whose video GLC learns from.")],
    labels: Annotated[Path, typer.Option(help="Sidecar with stored heatmaps (annotate --heatmap-size 64).")],
    out: Annotated[
        Path, typer.Option(help="Fine-tuned weights (.safetensors); STATE beside it for --resume.")
    ],
    checkpoint: Annotated[Path | None, typer.Option(help="Initial GLC weights (official .pyth).")] = None,
    config: Annotated[
        GLCArchitecture, typer.Option(help="Architecture without --checkpoint (small: tests, smoke runs).")
    ] = FINETUNE.config,
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = FINETUNE.steps,
    batch_size: Annotated[int, typer.Option(help="Clips per step.")] = FINETUNE.batch_size,
    lr: Annotated[float, typer.Option(help="AdamW learning rate (cosine decay).")] = FINETUNE.lr,
    seed: Annotated[int, typer.Option(help="Seed for sampling and initialisation.")] = FINETUNE.seed,
    save_every: Annotated[int, typer.Option(help="Checkpoint every N steps.")] = FINETUNE.save_every,
    device: Annotated[str, typer.Option(help="cpu, cuda, ...")] = FINETUNE.device,
    stop_after: Annotated[
        int | None, typer.Option(help="Stop at this step (resume later); schedule unchanged.")
    ] = FINETUNE.stop_after,
    resume: Annotated[bool, typer.Option(help="Continue from --out and its state file.")] = FINETUNE.resume,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Fine-tune GLC on a dataset with gaze labels from a fixations or kinematic sidecar (GLC's KL loss)."""
    from gaze_prep.sources.glc.finetune import finetune

    settings = FinetuneSettings(
        dataset=dataset,
        labels=labels,
        out=out,
        checkpoint=checkpoint,
        config=config,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        seed=seed,
        save_every=save_every,
        device=device,
        stop_after=stop_after,
        resume=resume,
    )
    losses = finetune(settings, progress=progress)
    if losses:
        typer.echo(f"trained {len(losses)} steps; loss {losses[0]:.4f} -> {losses[-1]:.4f}; weights: {out}")
    else:
        typer.echo(f"nothing to do: {out} has already run {steps} steps")


@app.command()
@friendly
def collect(
    dataset: Annotated[
        Path, typer.Argument(help="LeRobot v3.0 dataset whose episode videos the page plays.")
    ],
    out: Annotated[
        Path | None,
        typer.Option(help="Recordings and their merged fixations.parquet (default: DATASET/gaze/collected)."),
    ] = None,
    episodes: Annotated[str | None, typer.Option(help="Episodes, e.g. 0:10 or 1,4,7 (default: all).")] = None,
    cameras: Annotated[
        str | None, typer.Option(help="Comma-separated camera keys (default: every video camera).")
    ] = None,
    host: Annotated[
        str, typer.Option(help="Address to listen on (0.0.0.0 opens it to the network).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on (0: any free one).")] = 8765,
    transcode: Annotated[
        bool, typer.Option(help="Re-encode videos a browser cannot play (MPEG-4 Part 2) to AV1 under --out.")
    ] = True,
) -> None:
    """Serve a local page that records where people point while episodes play (a fixation table for
    annotate --source fixations). Start it again to resume: recorded clips are kept per participant."""
    from gaze_prep.collect.server import run

    run(dataset, out, episodes, cameras.split(",") if cameras else None, host, port, transcode, typer.echo)


@app.command()
@friendly
def view(
    sidecar: Annotated[Path, typer.Argument(help="Sidecar directory.")],
    episodes: Annotated[str | None, typer.Option(help="Episodes, e.g. 0:10 or 1,4,7 (default: all).")] = None,
    dataset: Annotated[
        Path | None, typer.Option(help="Dataset directory (default: the sidecar's grandparent).")
    ] = None,
    run: Annotated[
        Path | None,
        typer.Option(
            help="A gaze-train run (or checkpoint): also its attention and per-frame top-k overlap."
        ),
    ] = None,
    k: Annotated[int, typer.Option(help="k of the top-k overlap (as gaze-train overlap).")] = 10,
    out: Annotated[Path | None, typer.Option(help="Recording to write (default: SIDECAR/view.rrd).")] = None,
    device: Annotated[str, typer.Option(help="Device for the run's policy: cpu, cuda, ...")] = "cpu",
    spawn: Annotated[bool, typer.Option(help="Open rerun's viewer on the recording.")] = False,
) -> None:
    """Write a rerun recording (.rrd) of episodes: frames with the sidecar's gaze over them, and a run's
    attention and overlap, with the instruction, state and actions on one timeline."""
    from gaze_prep.view import spawn_viewer, write_recording

    path = write_recording(sidecar, episodes, dataset, run, k, out, device)
    typer.echo(f"wrote {path} (open it with: rerun {path})")
    if spawn:
        spawn_viewer(path)


def main() -> None:
    app(prog_name="gaze-prep")


if __name__ == "__main__":
    main()
