"""`gaze-train`: fit a policy with a gaze prior, measure its attention-gaze overlap, simulate scenes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer

from gaze_common import settings_cli
from gaze_common.cli import command_app, friendly
from gaze_common.io import write_text_atomic
from gaze_common.output import output_errors
from gaze_common.settings_cli import Progress
from gaze_train.choices import EvalPolicy
from gaze_train.command_settings import (
    ExportSettings,
    FitRun,
    OverlapSettings,
    ReportSettings,
    SimCalibrateSettings,
    SimRecordSettings,
    SimReplaySettings,
)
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
def export(**values: Any) -> None:
    """Write a gaze_smolvla (gaze_pi0, gaze_pi05) checkpoint as its base lerobot type: stock lerobot loads it, no sidecar needed."""
    from gaze_train.export import export_base

    s = settings_cli.build(ExportSettings, values)
    typer.echo(f"exported: {export_base(s.checkpoint, s.out, s.overwrite)}")


EXPORT_SECTIONS = (ExportSettings,)
settings_cli.command(export, *(settings_cli.options(kind) for kind in EXPORT_SECTIONS))


@app.command()
@friendly
def fit(  # its parameters are FitRun's and Progress's options, the rest FitConfig's and PolicyConfig's
    dataset: Path,
    gaze: str | None,
    config: Path | None,
    rename_map: str | None,
    resume: bool,
    overwrite: bool,
    progress: bool,
    stop_after: int | None,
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


# Every flagged FitConfig / PolicyConfig field is an option between `--config` and `--rename-map`, None
# when not given (so --config FILE and --resume keep their values): a setting is declared once, in its
# config. fit's own parameters (dataset, --gaze, --config, ..., --progress) are FitRun's and Progress's.
FIT_SECTIONS = ((FitConfig, FIT, ""), (PolicyConfig, POLICY, POLICY_FLAG))
FIT_OWN = (FitRun, Progress)
settings_cli.command(
    fit,
    *(settings_cli.options(kind) for kind in FIT_OWN),
    *(settings_cli.options(kind, d, prefix, given_only=True) for kind, d, prefix in FIT_SECTIONS),
    at="config",
)


@app.command()
@friendly
def overlap(**values: Any) -> None:
    """Gaze mass inside the policy's k most attended patches, per camera; the last line is the mean.

    The overlap against the sidecar the run was trained on says how well the KL was fitted; against an
    independent source (--independent) it says whether the attention found what that source sees.
    Run directories also get RUN_DIR/overlap-SIDECAR-kK.json (named after the sidecar measured), which
    `gaze-train report` reads."""
    from gaze_train.errors import ConfigError
    from gaze_train.overlap import OverlapSummary, check_overlap_paths, measure_overlap
    from gaze_train.report import overlap_figures

    o = settings_cli.build(OverlapSettings, values)
    settings_cli.check(o, ConfigError)
    check_overlap_paths(o.run, o.gaze, o.figures, o.independent or [])
    run = o.run
    result = measure_overlap(run, o.dataset, o.gaze, o.k, o.episodes, o.batch_size)
    others = {}
    for other in o.independent or []:
        others[other] = measure_overlap(run, o.dataset, other, o.k, o.episodes, o.batch_size)
        typer.echo(f"against {other} (independent): {others[other].mean:.4f}")
    base = None
    if o.figures is not None and o.baseline is not None:  # measured before anything is written
        same = ",".join(str(e) for e in result.episodes)
        base = measure_overlap(o.baseline, o.dataset, o.gaze, o.k, same, o.batch_size)
    summary = OverlapSummary.of(result, run, o.episodes, o.gaze, others)
    if (run / "config.json").is_file():
        typer.echo(f"wrote {summary.write(run)}")
    if o.figures is not None:
        with output_errors(o.figures, ConfigError, "rerun", flag="--figures"):
            written = overlap_figures(result, o.figures, result.items.spec.grid, base, o.frames)
        typer.echo(f"wrote {len(written)} figures to {o.figures}")
    for cam, (mean, std) in result.per_camera().items():
        typer.echo(f"{cam}: {mean:.4f} +- {std:.4f} over {len(result.indices)} frames")
    typer.echo(f"chance level (uniform attention): {summary.chance:.4f}")
    typer.echo(f"{result.mean:.6f}")


OVERLAP_SECTIONS = (OverlapSettings,)
settings_cli.command(overlap, *(settings_cli.options(kind) for kind in OVERLAP_SECTIONS))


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
    if settings.policy is EvalPolicy.replay:
        from gaze_common.lerobot_io import LeRobotReader

        LeRobotReader.open(Path(settings.dataset_dir))  # its meta/info.json read before any scene is built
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
def report(**values: Any) -> None:
    """Markdown + PNG comparison of runs: learning curves, success per task, attention-gaze overlap.

    Runs evaluated on the same episodes are paired episode by episode (2x2 table, exact McNemar p, the
    difference with a 95 % interval); runs of one recipe trained with different --seed are also pooled
    into one arm, seed paired with seed.
    """
    from gaze_train.errors import ConfigError
    from gaze_train.report import write_report

    s = settings_cli.build(ReportSettings, values)
    with output_errors(s.out, ConfigError, "rerun", flag="--out"):
        path = write_report(s.runs, s.out)
    typer.echo(path.read_text())
    typer.echo(f"wrote {path}")


REPORT_SECTIONS = (ReportSettings,)
settings_cli.command(report, *(settings_cli.options(kind) for kind in REPORT_SECTIONS))


@sim.command("record")
@friendly
def sim_record(**values: Any) -> None:
    """Record scripted-expert demonstrations (successful ones only) as a LeRobot v3.0 dataset.

    LIBERO scenes are sampled from each task's placement regions, never the benchmark's init states
    (which `eval` uses); meta/sim.json keeps every episode's initial simulator state."""
    from gaze_train.errors import ConfigError
    from gaze_train.sim.record import record

    s = settings_cli.build(SimRecordSettings, values)
    settings_cli.check(s, ConfigError)
    summary = record(
        s.task,
        s.episodes,
        s.out,
        s.camera_map(),
        s.size,
        s.seed,
        s.max_steps,
        control_freq=s.control_freq,
        progress=settings_cli.build(Progress, values).progress,
        workers=s.workers,
        quality=s.render_quality,
    )
    rate = summary.kept / summary.attempts
    typer.echo(
        f"kept {summary.kept} of {summary.attempts} attempts ({rate:.0%} expert success), "
        f"{summary.frames} frames: {summary.out}"
    )


SIM_RECORD_SECTIONS = (SimRecordSettings, Progress)
settings_cli.command(sim_record, *(settings_cli.options(kind) for kind in SIM_RECORD_SECTIONS))


@sim.command("replay")
@friendly
def sim_replay(**values: Any) -> None:
    """Replay recorded actions from each episode's seed; the last line is the success rate."""
    from gaze_train.sim.record import replay

    s = settings_cli.build(SimReplaySettings, values)
    results = replay(s.dataset, s.episodes)
    for index, ok in results:
        typer.echo(f"episode {index}: {'success' if ok else 'FAILED'}")
    wins = sum(ok for _, ok in results)
    typer.echo(f"success rate: {wins / len(results):.1%} ({wins}/{len(results)})")


SIM_REPLAY_SECTIONS = (SimReplaySettings,)
settings_cli.command(sim_replay, *(settings_cli.options(kind) for kind in SIM_REPLAY_SECTIONS))


@sim.command("calibrate")
@friendly
def sim_calibrate(**values: Any) -> None:
    """Write a LIBERO suite's camera calibration for kinematic gaze on public LeRobot LIBERO datasets."""
    import json

    from gaze_train.errors import ConfigError
    from gaze_train.sim.calibrate import calibrate

    s = settings_cli.build(SimCalibrateSettings, values)
    settings_cli.check(s, ConfigError)
    if not s.out.parent.is_dir():  # refused before the scene is built, not after
        raise ConfigError(f"--out {s.out}: the folder {s.out.parent} does not exist")
    result = calibrate(s.suite, s.size, task_index=s.task)
    with output_errors(s.out.parent, ConfigError, "rerun", flag="--out"):
        write_text_atomic(s.out, json.dumps(result, indent=2) + "\n")
    typer.echo(
        f"wrote {s.out}: {', '.join(result)}; use it with gaze-prep annotate --source kinematic "
        f"-o calibration={s.out} -o eef='observation.state[0:3]' -o gripper='observation.state[6]'"
    )


SIM_CALIBRATE_SECTIONS = (SimCalibrateSettings,)
settings_cli.command(sim_calibrate, *(settings_cli.options(kind) for kind in SIM_CALIBRATE_SECTIONS))


def main() -> None:
    app(prog_name="gaze-train")


if __name__ == "__main__":  # `accelerate launch -m gaze_train.cli fit ...`
    main()
