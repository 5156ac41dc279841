"""`gaze-train`: simulation (record, replay) now; `fit` and `eval` arrive with issues 5 and 6."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from gaze_prep.cli import friendly  # one-line errors, the same in both command lines

app = typer.Typer(
    name="gaze-train",
    help="Train and evaluate VLA policies with a gaze prior. So far: scripted demonstrations in simulation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
sim = typer.Typer(
    help="robosuite scenes: record scripted demonstrations as LeRobot datasets, replay them.",
    no_args_is_help=True,
)
app.add_typer(sim, name="sim")


@app.command()
def version() -> None:
    """Print the gaze-train version."""
    from gaze_train import __version__

    typer.echo(__version__)


@sim.command("record")
@friendly
def sim_record(
    task: Annotated[str, typer.Option(help="lift, stack, pickplace or pickplace:<milk|bread|cereal|can>.")],
    episodes: Annotated[int, typer.Option(help="Successful episodes to keep.")],
    out: Annotated[Path, typer.Option(help="New dataset directory.")],
    cameras: Annotated[
        str | None,
        typer.Option(
            help="KEY=SCENE_CAMERA,... [default: observation.images.image=agentview,"
            "observation.images.wrist_image=robot0_eye_in_hand]."
        ),
    ] = None,
    size: Annotated[int, typer.Option(help="Square image size.")] = 128,
    seed: Annotated[int, typer.Option(help="First seed; attempt k uses seed + k.")] = 0,
    max_steps: Annotated[int, typer.Option(help="Step limit per attempt.")] = 300,
    control_freq: Annotated[int, typer.Option(help="Policy steps per second (the dataset's fps).")] = 20,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Record scripted-expert demonstrations (successful ones only) as a LeRobot v3.0 dataset."""
    from gaze_train.sim.record import record

    cams = None
    if cameras:
        cams = dict(item.split("=", 1) for item in cameras.split(","))
    summary = record(
        task, episodes, out, cams, size, seed, max_steps, control_freq=control_freq, progress=progress
    )
    rate = summary.kept / summary.attempts
    typer.echo(
        f"kept {summary.kept} of {summary.attempts} attempts ({rate:.0%} expert success), "
        f"{summary.frames} frames: {summary.out}"
    )


@sim.command("replay")
@friendly
def sim_replay(
    dataset: Annotated[Path, typer.Argument(help="A dataset written by `gaze-train sim record`.")],
    episodes: Annotated[
        str | None, typer.Option(help="Comma-separated episode indices [default: all].")
    ] = None,
) -> None:
    """Replay recorded actions from each episode's seed; the last line is the success rate."""
    from gaze_train.sim.record import replay

    chosen = [int(e) for e in episodes.split(",")] if episodes else None
    results = replay(dataset, chosen)
    for index, ok in results:
        typer.echo(f"episode {index}: {'success' if ok else 'FAILED'}")
    wins = sum(ok for _, ok in results)
    typer.echo(f"success rate: {wins / max(len(results), 1):.1%} ({wins}/{len(results)})")


@sim.command("calibrate")
@friendly
def sim_calibrate(
    suite: Annotated[str, typer.Option(help="libero_spatial, libero_object, libero_goal or libero_10.")],
    out: Annotated[Path, typer.Option(help="Calibration file to write (JSON, data_specs/calibration.md).")],
    size: Annotated[int, typer.Option(help="Image size of the dataset (public LeRobot LIBERO: 256).")] = 256,
    task: Annotated[
        int, typer.Option(help="Task whose scene is measured (the suite shares the cameras).")
    ] = 0,
) -> None:
    """Write a LIBERO suite's camera calibration for kinematic gaze on public LeRobot LIBERO datasets."""
    import json

    from gaze_train.sim.calibrate import calibrate

    result = calibrate(suite, size, task_index=task)
    out.write_text(json.dumps(result, indent=2) + "\n")
    typer.echo(
        f"wrote {out}: {', '.join(result)}; use it with gaze-prep annotate --source kinematic "
        f"-o calibration={out} -o eef='observation.state[0:3]' -o gripper='observation.state[6]'"
    )


def main() -> None:
    app(prog_name="gaze-train")
