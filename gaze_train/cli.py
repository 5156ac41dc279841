"""`gaze-train`: fit a policy with a gaze prior, measure its attention-gaze overlap, simulate scenes."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from gaze_common import settings_cli
from gaze_common.cli import command_app, friendly
from gaze_common.io import write_text_atomic
from gaze_common.output import output_errors
from gaze_common.settings_cli import Progress
from gaze_train.choices import RenderQuality
from gaze_train.config import FitConfig, PolicyConfig
from gaze_train.evaluation.settings import EvalRun, EvalSettings

# Help texts quote these defaults (what a flag left out falls back to), so they are never retyped.
FIT = FitConfig()
POLICY = PolicyConfig()
POLICY_FLAG = "policy__"  # the prefix of `fit`'s parameters that set PolicyConfig fields

app = command_app(
    "Train and evaluate VLA policies with a gaze prior (KL(gaze || attention) while training, nothing at inference).",
    "gaze-train",
)
sim = command_app(
    "robosuite and LIBERO scenes: record scripted demonstrations as LeRobot datasets, replay them, calibrate cameras."
)
app.add_typer(sim, name="sim")


@app.command()
def version() -> None:
    """Print the gaze-train version."""
    from gaze_train import __version__

    typer.echo(__version__)


@app.command()
@friendly
def export(
    checkpoint: Annotated[
        Path,
        typer.Argument(
            help="A lerobot-train output, checkpoint or pretrained_model directory of a gaze_* policy, or a gaze-train run or checkpoint of a lerobot backbone."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory to write the base-type checkpoint to.")],
    overwrite: Annotated[bool, typer.Option(help="Replace --out if it exists.")] = False,
) -> None:
    """Write a gaze_smolvla (gaze_pi0, gaze_pi05) checkpoint as its base lerobot type: stock lerobot loads it, no sidecar needed."""
    from gaze_train.export import export_base

    typer.echo(f"exported: {export_base(checkpoint, out, overwrite)}")


@app.command()
@friendly
def fit(
    dataset: Annotated[Path, typer.Argument(help="LeRobot v3.0 dataset directory.")],
    gaze: Annotated[
        str | None,
        typer.Option(
            help=f"none (baseline, lambda 0), uniform, or a gaze-prep sidecar directory ({FIT.gaze})."
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="JSON file with any FitConfig fields (policy nested); flags override it."),
    ] = None,
    rename_map: Annotated[
        str | None,
        typer.Option(
            help="JSON object of dataset feature -> observation.state or action, for a dataset that "
            'names them otherwise, e.g. \'{"state": "observation.state", "actions": "action"}\' '
            "(lerobot's --rename_map)."
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            help="Continue the run in --output from its last checkpoint with its own config.json; flags "
            "given change those settings (printed), e.g. --steps to train longer."
        ),
    ] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing run in --output.")] = False,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
    stop_after: Annotated[int | None, typer.Option(hidden=True)] = None,
    **settings: Any,
) -> None:
    """Train a policy with action loss + lambda * KL(gaze || attention). Multi-GPU: `accelerate launch -m gaze_train.cli fit ...`."""
    from gaze_train.resume import fit_config
    from gaze_train.trainer import fit as run_fit

    def apply_flags(cfg: FitConfig) -> None:
        settings_cli.apply(cfg, settings)
        settings_cli.apply(cfg.policy, settings, POLICY_FLAG)

    renames = None if rename_map is None else _json_option("--rename-map", rename_map)
    output = settings.get("output")
    cfg = fit_config(dataset, gaze, config, renames, output, resume, apply_flags)
    run = run_fit(cfg, resume=resume, overwrite=overwrite, progress=progress, stop_after=stop_after)
    typer.echo(f"run: {run}")


def _json_option(option: str, text: str) -> Any:
    import json

    from gaze_train.errors import ConfigError

    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f'{option} {text!r}: not JSON ({exc.msg}); quote it, e.g. \'{{"a": "b"}}\'')


# Every flagged FitConfig / PolicyConfig field is an option between `--config` and `--resume`, None when
# not given (so --config FILE and --resume keep their values): a setting is declared once, in its config.
FIT_SECTIONS = ((FitConfig, FIT, ""), (PolicyConfig, POLICY, POLICY_FLAG))
settings_cli.command(
    fit,
    *(settings_cli.options(kind, d, prefix, given_only=True) for kind, d, prefix in FIT_SECTIONS),
    at="config",
)


@app.command()
@friendly
def overlap(
    run: Annotated[
        Path, typer.Argument(help="Run directory (its last checkpoint) or a checkpoint directory.")
    ],
    dataset: Annotated[Path, typer.Option(help="The dataset to measure on.")],
    gaze: Annotated[Path, typer.Option(help="Gaze sidecar of that dataset.")],
    k: Annotated[int, typer.Option(help="Most attended patches per view.")] = 10,
    episodes: Annotated[
        str, typer.Option(help="val (the run's held-out episodes), train, all, or indices 0,3,7.")
    ] = "val",
    batch_size: Annotated[int, typer.Option(help="Frames per forward pass.")] = 32,
    figures: Annotated[
        Path | None, typer.Option(help="Write a per-camera box plot and per-frame figure grids here.")
    ] = None,
    baseline: Annotated[
        Path | None, typer.Option(help="A baseline run (e.g. lambda 0) shown next to this one in --figures.")
    ] = None,
    frames: Annotated[int, typer.Option(help="Frames drawn in --figures.")] = 4,
    independent: Annotated[
        list[Path] | None,
        typer.Option(
            help="Also measure against this sidecar (repeatable), e.g. a saliency and a center sidecar: "
            "gaze the run was not trained on, reported alongside."
        ),
    ] = None,
) -> None:
    """Gaze mass inside the policy's k most attended patches, per camera; the last line is the mean.

    The overlap against the sidecar the run was trained on says how well the KL was fitted; against an
    independent source (--independent) it says whether the attention found what that source sees.
    Run directories also get RUN_DIR/overlap-SIDECAR-kK.json (named after the sidecar measured), which
    `gaze-train report` reads."""
    from gaze_train.errors import ConfigError
    from gaze_train.overlap import OverlapSummary, measure_overlap
    from gaze_train.report import overlap_figures

    result = measure_overlap(run, dataset, gaze, k, episodes, batch_size)
    others = {}
    for other in independent or []:
        others[other] = measure_overlap(run, dataset, other, k, episodes, batch_size)
        typer.echo(f"against {other} (independent): {others[other].mean:.4f}")
    summary = OverlapSummary.of(result, run, episodes, gaze, others)
    if (run / "config.json").is_file():
        typer.echo(f"wrote {summary.write(run)}")
    if figures is not None:
        base = None
        if baseline is not None:
            same = ",".join(str(e) for e in result.episodes)
            base = measure_overlap(baseline, dataset, gaze, k, same, batch_size)
        with output_errors(figures, ConfigError, "rerun"):
            written = overlap_figures(result, figures, result.items.spec.grid, base, frames)
        typer.echo(f"wrote {len(written)} figures to {figures}")
    for cam, (mean, std) in result.per_camera().items():
        typer.echo(f"{cam}: {mean:.4f} +- {std:.4f} over {len(result.indices)} frames")
    typer.echo(f"chance level (uniform attention): {summary.chance:.4f}")
    typer.echo(f"{result.mean:.6f}")


@app.command("eval")
@friendly
def eval_(**values: Any) -> None:
    """Closed-loop success per task with 95 % intervals; writes eval-SUITE-PROTOCOL.json and .md.

    LIBERO runs the benchmark's init states; scenes that the policy's training episodes started from
    (the training dataset's meta/sim.json) are refused unless --allow-overlap."""
    from gaze_train.errors import ConfigError
    from gaze_train.evaluation.journal import journal_path
    from gaze_train.evaluation.markdown import write_result
    from gaze_train.evaluation.run import evaluate

    settings = settings_cli.build(EvalSettings, values).checked()
    run = settings_cli.build(EvalRun, values)
    progress = settings_cli.build(Progress, values).progress
    target = settings.checkpoint
    output = run.output
    if output is None:
        output = (
            Path(target) / "eval" if target and (Path(target) / "config.json").is_file() else Path("eval")
        )
    journal = journal_path(output, settings)
    with output_errors(output, ConfigError, "rerun with --resume to keep the finished episodes"):
        result = evaluate(settings, progress, journal, run.resume, run.stop_after)
        name = Path(target).name if target else settings.policy
        json_path, md_path = write_result(result, output, name)
        journal.unlink(missing_ok=True)
    typer.echo(md_path.read_text())
    typer.echo(f"wrote {json_path} and {md_path}")
    overall = result.overall
    typer.echo(f"success rate: {overall.rate:.1%} ({overall.successes}/{overall.episodes})")


# eval's options: every flagged EvalSettings field, then where the result goes (EvalRun) and --progress.
EVAL_SECTIONS = (EvalSettings, EvalRun, Progress)
settings_cli.command(eval_, *(settings_cli.options(kind) for kind in EVAL_SECTIONS))


@app.command()
@friendly
def report(
    runs: Annotated[list[Path], typer.Argument(help="Run directories to compare.")],
    out: Annotated[Path, typer.Option(help="Folder for report.md and its PNG plots.")] = Path("report"),
) -> None:
    """Markdown + PNG comparison of runs: learning curves, success per task, attention-gaze overlap.

    Runs evaluated on the same episodes are paired episode by episode (2x2 table, exact McNemar p, the
    difference with a 95 % interval); runs of one recipe trained with different --seed are also pooled
    into one arm, seed paired with seed.
    """
    from gaze_train.errors import ConfigError
    from gaze_train.report import write_report

    with output_errors(out, ConfigError, "rerun"):
        path = write_report(runs, out)
    typer.echo(path.read_text())
    typer.echo(f"wrote {path}")


@sim.command("record")
@friendly
def sim_record(
    task: Annotated[
        str,
        typer.Option(
            help="lift, stack, pick, pick:<red|green>, pickplace, pickplace:<milk|bread|cereal|can>, "
            "<libero suite>:<id>, a LIBERO suite (libero_spatial: its 10 tasks) or a comma-separated list."
        ),
    ],
    episodes: Annotated[int, typer.Option(help="Successful episodes to keep per task.")],
    out: Annotated[Path, typer.Option(help="New dataset directory.")],
    cameras: Annotated[
        str | None,
        typer.Option(
            help="KEY=SCENE_CAMERA,... (default: agentview as observation.images.image and "
            "robot0_eye_in_hand as observation.images.wrist_image)."
        ),
    ] = None,
    size: Annotated[int, typer.Option(help="Square image size.")] = 128,
    seed: Annotated[int, typer.Option(help="First seed; attempt k uses seed + k.")] = 0,
    max_steps: Annotated[int, typer.Option(help="Step limit per attempt.")] = 300,
    control_freq: Annotated[int, typer.Option(help="Policy steps per second (the dataset's fps).")] = 20,
    workers: Annotated[
        int, typer.Option(help="Processes running the expert, each with its own renderer (1).")
    ] = 1,
    render_quality: Annotated[
        RenderQuality,
        typer.Option(
            help="full: the scene's own rendering; fast: no multisampling or reflections (~2.5x faster "
            "on CPU, other images; kept in meta/sim.json, and eval renders the same way)."
        ),
    ] = RenderQuality.full,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Record scripted-expert demonstrations (successful ones only) as a LeRobot v3.0 dataset.

    LIBERO scenes are sampled from each task's placement regions, never the benchmark's init states
    (which `eval` uses); meta/sim.json keeps every episode's initial simulator state."""
    from gaze_train.sim.record import record

    cams = None
    if cameras:
        cams = dict(item.split("=", 1) for item in cameras.split(","))
    summary = record(
        task,
        episodes,
        out,
        cams,
        size,
        seed,
        max_steps,
        control_freq=control_freq,
        progress=progress,
        workers=workers,
        quality=render_quality,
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
        str | None, typer.Option(help="Comma-separated episode indices (default: all).")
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
    write_text_atomic(out, json.dumps(result, indent=2) + "\n")
    typer.echo(
        f"wrote {out}: {', '.join(result)}; use it with gaze-prep annotate --source kinematic "
        f"-o calibration={out} -o eef='observation.state[0:3]' -o gripper='observation.state[6]'"
    )


def main() -> None:
    app(prog_name="gaze-train")


if __name__ == "__main__":  # `accelerate launch -m gaze_train.cli fit ...`
    main()
