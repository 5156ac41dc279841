"""Figures and the Markdown report that compare runs.

- `overlap_figures`: per-camera spread of the top-k overlap (box plot), and per chosen frame a grid of
  input | baseline attention | gaze-trained attention | gaze, one row per camera.
- `write_report`: learning curves, success per task (from each run's `eval/eval-*.json`), overlap (from
  each run's `overlap-k*.json`), as PNG plots and one `report.md` with the tables in the paper's layout
  (rows = tasks, columns = runs), and every pair of runs compared episode by episode (`paired`).

Each evaluation's section opens with the recipe question (`seed_level`: the training seed as the unit),
then the success table, then the checkpoint-level paired tables (per run pair, and seeds pooled).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gaze_common.io import read_jsonl, write_text_atomic
from gaze_common.render import patches_to_frame
from gaze_train.checkpoint import CONFIG, METRICS, check_trained_gaze, load_run_config
from gaze_train.config import FitConfig
from gaze_train.errors import ConfigError, RunError
from gaze_train.evaluation.markdown import markdown_table, split_note
from gaze_train.evaluation.results import EvalResult
from gaze_train.paired import SeededRun, check_same_training_data, paired_markdown, pooled_markdown
from gaze_train.seed_level import seed_level_markdown
from gaze_train.sim.tasks import LiberoSuite

if TYPE_CHECKING:
    from gaze_train.overlap import OverlapResult


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


# --- overlap -----------------------------------------------------------------------------------------------


def overlap_figures(
    result: OverlapResult, out: Path, grid: int, baseline: OverlapResult | None = None, n_frames: int = 4
) -> list[Path]:
    """Figures of an `OverlapResult` (and of a baseline measured on the same frames)."""
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(result.cameras), 3.2))
    data, labels = [], []
    for c, cam in enumerate(result.cameras):
        for name, r in (("baseline", baseline), ("gaze", result)):
            if r is None:
                continue
            o = r.overlap[:, c]
            data.append(o[np.isfinite(o)])
            labels.append(f"{cam.split('.')[-1]}\n{name}")
    ax.boxplot(data, tick_labels=labels)
    ax.axhline(result.k / result.attention.shape[-1], color="grey", ls="--", lw=1, label="chance (k/N)")
    ax.set_ylabel(f"top-{result.k} overlap")
    ax.set_ylim(0, 1)
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    path = out / "overlap-per-camera.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)

    picks = np.unique(np.linspace(0, len(result.indices) - 1, n_frames).round().astype(int))
    columns = (
        ["input"]
        + (["baseline attention"] if baseline is not None else [])
        + ["gaze-trained attention", "gaze"]
    )
    for i in picks:
        v = len(result.cameras)
        fig, axes = plt.subplots(v, len(columns), figsize=(2.2 * len(columns), 2.2 * v), squeeze=False)
        for c, cam in enumerate(result.cameras):
            frame = result.items[int(i)]["images"][c].numpy().transpose(1, 2, 0)
            size = frame.shape[0]
            maps = ([baseline.attention[i, c]] if baseline is not None else []) + [
                result.attention[i, c],
                result.gaze[i, c],
            ]
            axes[c, 0].imshow(frame)
            axes[c, 0].set_ylabel(cam.split(".")[-1], fontsize=8)
            for j, m in enumerate(maps, start=1):
                axes[c, j].imshow(frame)
                axes[c, j].imshow(patches_to_frame(m, grid, (size, size), "stretch"), cmap="jet", alpha=0.5)
            for j, title in enumerate(columns):
                axes[c, j].set_xticks([])
                axes[c, j].set_yticks([])
                if c == 0:
                    axes[c, j].set_title(title, fontsize=8)
        fig.suptitle(f"frame index {int(result.indices[i])}", fontsize=9)
        fig.tight_layout()
        path = out / f"frame-{int(result.indices[i]):06d}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


# --- report ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReportRun:
    """One run as the report reads it: its config (through `FitConfig`, as every command reads it), the
    logged metrics, its evaluation results by key and its overlap summaries (its own sidecar's first)."""

    name: str
    config: FitConfig
    metrics: list[dict[str, Any]]
    evals: dict[str, EvalResult]
    overlap: list[dict[str, Any]]

    def seeded(self, key: str) -> SeededRun:
        return SeededRun(self.name, self.config.to_dict(), self.evals[key])


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return read_jsonl(path) if path.is_file() else []  # a last line torn by a kill is left out


def _overlaps(run: Path, cfg: FitConfig) -> list[dict[str, Any]]:
    """The run's overlap summaries, the one that `report` shows first: against the sidecar the run was
    trained on if there is one, else the most recently measured."""
    found = []
    for path in sorted(run.glob("overlap-*k*.json"), key=lambda p: p.stat().st_mtime, reverse=True):
        try:
            summary = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RunError(f"{path}: not an overlap summary of `gaze-train overlap` ({exc}); remove it")
        summary["file"] = path.name
        found.append(summary)
    trained = cfg.gaze.sidecar_path

    def own(summary: dict[str, Any]) -> bool:
        gaze = summary.get("gaze")
        if not gaze or trained is None:
            return False
        if trained.is_absolute():
            return Path(gaze).resolve() == trained.resolve()
        return Path(gaze).name == trained.name  # an older run saved a relative path: its name

    return sorted(found, key=lambda s: not own(s))  # stable: newest first within each group


def load_run(run: Path) -> ReportRun:
    """Refuses (RunError, one line) a folder that is not a run or whose config.json cannot be read."""
    try:
        cfg = load_run_config(run)
    except (ConfigError, UnicodeDecodeError, OSError) as exc:
        raise RunError(f"{run / CONFIG}: cannot read the run's config ({exc}); is the run complete?")
    what = "the report would name the gaze there now as the run's"
    check_trained_gaze(run, cfg.gaze.sidecar_path, cfg.gaze_identity, run / CONFIG, what)
    return ReportRun(
        name=run.name,
        config=cfg,
        metrics=_read_jsonl(run / METRICS),
        evals={
            result.key: result
            for result in (EvalResult.read(p) for p in sorted((run / "eval").glob("eval-*.json")))
        },
        overlap=_overlaps(run, cfg),
    )


def _variant(cfg: FitConfig) -> str:
    if cfg.foveate:
        return "foveated"
    if cfg.gaze.is_none:
        return "no gaze"
    return f"{cfg.gaze.name}, lambda {cfg.lambda_}"  # "uniform" or the sidecar's name


# The paper's Table 8 (LIBERO-Spatial, mean success over its 10 tasks). Its policy, data and budget are
# not ours: printed next to our runs as a reference point, never as a comparison run for run.
PAPER_LIBERO_SPATIAL = {"no gaze": 85.9, "gaze": 95.5, "uniform": 57.1}


def _paper_variant(cfg: FitConfig) -> str | None:
    if cfg.foveate:
        return None
    if cfg.gaze.is_none or not cfg.lambda_:
        return "no gaze"
    return "uniform" if cfg.gaze.is_uniform else "gaze"


def paper_reference(configs: dict[str, FitConfig]) -> str:
    """A row under a LIBERO-Spatial table: the paper's number for each run's variant."""
    cells = []
    for cfg in configs.values():
        variant = _paper_variant(cfg)
        cells.append(f"{PAPER_LIBERO_SPATIAL[variant]:.1f} % ({variant})" if variant else "-")
    return (
        "| reference | " + " | ".join(configs) + " |\n"
        "|---|" + "---|" * len(cells) + "\n"
        "| the paper's Table 8 (other policy, data and budget) | " + " | ".join(cells) + " |\n\n"
        "The paper's numbers are its own VLA trained on 50 demonstrations per task and evaluated on 50 "
        "init states per task; they show what the comparison looked like there, not what these runs "
        "should reach.\n"
    )


@dataclass(frozen=True)
class Comparisons:
    """The text of one evaluation key's comparisons, computed (and refused) before anything is written."""

    recipe: str  # the seed-level table, or why no recipe-level claim can be made
    paired: str  # every pair of runs (the checkpoint question)
    pooled: str  # seeds pooled (the checkpoint question)


def compare(loaded: list[ReportRun], key: str) -> Comparisons:
    """Refuses (RunError) runs that cannot be paired: other training data, episodes or settings."""
    runs = [r for r in loaded if key in r.evals]
    seeded = [r.seeded(key) for r in runs]
    if len(runs) > 1:
        check_same_training_data({r.name: r.config.to_dict() for r in runs})
    return Comparisons(
        recipe=seed_level_markdown(seeded),
        paired=paired_markdown({r.name: r.evals[key] for r in runs}, {r.name: r.config.seed for r in runs}),
        pooled=pooled_markdown(seeded),
    )


def _datasets_note(loaded: list[ReportRun]) -> list[str]:
    """A line under the Runs table when the runs trained on more than one dataset: their losses and
    overlaps are then not comparable, and no table below pairs them (`compare` refuses that)."""
    by_dataset: dict[str, list[str]] = {}
    for r in loaded:
        by_dataset.setdefault(r.config.dataset or "unknown", []).append(r.name)
    if len(by_dataset) < 2:
        return []
    each = "; ".join(f"{', '.join(names)} on {dataset}" for dataset, names in by_dataset.items())
    return [
        "",
        f"**These runs trained on {len(by_dataset)} datasets** ({each}): their losses and overlaps are not "
        "comparable across datasets.",
    ]


def write_report(runs: list[Path], out: Path) -> Path:
    """report.md and its figures in `out`. Every run is read and every comparison checked first, so a
    refusal leaves nothing behind."""
    loaded = [load_run(Path(r)) for r in runs]
    names = [r.name for r in loaded]
    if len(set(names)) != len(names):
        raise RunError(f"runs need distinct directory names to be told apart: {', '.join(names)}")
    same = [r for r in runs if sum(Path(o).resolve() == Path(r).resolve() for o in runs) > 1]
    if same:
        raise RunError(f"{same[0]} is given twice (or through a link): a run is not compared with itself")
    keys = sorted({k for r in loaded for k in r.evals}, key=lambda k: (not k.endswith("-standard"), k))
    comparisons = {key: compare(loaded, key) for key in keys}
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for i, r in enumerate(loaded):
        colour = f"C{i}"  # one colour per run; train as a line, held-out as dashed with markers
        for split, style in (("train", "-"), ("val", "--o")):
            rows = [m for m in r.metrics if m.get("split") == split]
            if not rows:
                continue
            steps = [m["step"] for m in rows]
            kw = {"color": colour, "label": f"{r.name} {split}", "markersize": 3}
            axes[0].plot(steps, [m["action_loss"] for m in rows], style, **kw)
            if "overlap" in rows[0]:
                axes[1].plot(steps, [m["overlap"] for m in rows], style, **kw)
                axes[2].plot(steps, [m["kl"] for m in rows], style, **kw)
    for ax, title in zip(axes, ["action loss", "top-k overlap", "KL(G || S)"], strict=True):
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    axes[0].set_yscale("log")
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)

    lines = [
        "# gaze-train report",
        "",
        "## Runs",
        "",
        "| run | variant | steps | final train action loss | final val action loss | overlap (held out) |",
        "|---|---|---|---|---|---|",
    ]
    for r in loaded:
        train = [m for m in r.metrics if m.get("split") == "train"]
        val = [m for m in r.metrics if m.get("split") == "val"]
        ov = r.overlap[0] if r.overlap else None
        against = Path(ov["gaze"]).name if ov and ov.get("gaze") else "?"
        ov_text = f"{ov['mean']:.3f} vs {against} (k={ov['k']}, chance {ov['chance']:.3f})" if ov else "-"
        if ov and ov.get("independent"):
            ov_text += "; vs " + ", ".join(f"{n} {v['mean']:.3f}" for n, v in ov["independent"].items())
        lines.append(
            f"| {r.name} | {_variant(r.config)} | {train[-1]['step'] if train else 0} | "
            f"{train[-1]['action_loss']:.4f} | {val[-1]['action_loss']:.4f} | {ov_text} |"
            if train and val
            else f"| {r.name} | {_variant(r.config)} | - | - | - | {ov_text} |"
        )
    lines += _datasets_note(loaded)
    lines += [
        "",
        "![learning curves](curves.png)",
        "",
        "Training-time KL and overlap are measured against each run's own gaze (flat for a uniform-gaze "
        "run); the overlap column is against the sidecar it names, given to `gaze-train overlap` (the "
        "run's own sidecar when it was measured, else the latest measured; each is in "
        "RUN_DIR/overlap-SIDECAR-kK.json), then against independent sidecars given with `--independent`, "
        "gaze the runs were not trained on.",
        "",
    ]

    with_overlap = [r for r in loaded if r.overlap]
    if with_overlap:
        fig, ax = plt.subplots(figsize=(2 + 1.3 * len(with_overlap), 3))
        means = [r.overlap[0]["mean"] for r in with_overlap]
        labels = [f"{r.name}\nvs {Path(r.overlap[0].get('gaze') or '?').name}" for r in with_overlap]
        ax.bar(labels, means, color="tab:blue")
        ax.axhline(with_overlap[0].overlap[0]["chance"], color="grey", ls="--", lw=1, label="chance (k/N)")
        ax.set_ylim(0, 1)
        ax.set_ylabel(f"top-{with_overlap[0].overlap[0]['k']} overlap")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "overlap.png", dpi=110)
        plt.close(fig)
        lines += ["## Attention-gaze overlap (held-out episodes)", "", "![overlap](overlap.png)", ""]

    for key in keys:
        columns: dict[str, EvalResult] = {r.name: r.evals[key] for r in loaded if key in r.evals}
        first = next(iter(columns.values()))
        summaries = {name: c.summary for name, c in columns.items()}
        found = comparisons[key]
        if found.recipe:
            title = f"## Does recipe A beat recipe B? (training seed as the unit): {first.suite}, {first.protocol}"
            lines += [title, "", found.recipe]
        lines += [f"## Success per task: {first.suite}, {first.protocol}", "", markdown_table(summaries)]
        lines += [split_note(columns)]
        if found.paired:
            lines += [f"### Checkpoints paired: {first.suite}, {first.protocol}", "", found.paired]
        if found.pooled:
            lines += [
                f"### Checkpoints paired, seeds pooled: {first.suite}, {first.protocol}",
                "",
                found.pooled,
            ]
        if first.suite == LiberoSuite.spatial and first.protocol == "standard":
            lines += [paper_reference({r.name: r.config for r in loaded if r.name in columns})]
        tasks = sorted({t for c in summaries.values() for t in c.tasks})
        fig, ax = plt.subplots(figsize=(2 + 1.2 * len(tasks) * len(columns) / 2, 3))
        width = 0.8 / len(columns)
        for j, (name, res) in enumerate(summaries.items()):
            rates = [res.tasks[t].rate if t in res.tasks else 0.0 for t in tasks]
            ax.bar(np.arange(len(tasks)) + j * width, rates, width, label=name)
        ax.set_xticks(np.arange(len(tasks)) + 0.4 - width / 2, tasks, fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_ylabel("success")
        ax.legend(fontsize=7)
        fig.tight_layout()
        png = f"success-{key}.png"
        fig.savefig(out / png, dpi=110)
        plt.close(fig)
        lines += [f"![success {first.protocol}]({png})", ""]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path
