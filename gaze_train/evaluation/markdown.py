"""Result files: `eval-KEY.json` and its Markdown table (rows = tasks, columns = runs, the paper's
layout), and the line under a table that says whether evaluation scenes were training scenes."""

from __future__ import annotations

import json
from pathlib import Path

from gaze_common.io import write_text_atomic
from gaze_train.evaluation.results import EvalResult, Rate, Summary
from gaze_train.evaluation.stats import wilson
from gaze_train.sim.meta import SIM_META


def markdown_table(columns: dict[str, Summary]) -> str:
    """Rows = tasks, columns = runs (the paper's layout), plus a row over all tasks. Each cell:
    `rate % (k/n)`, the 95 % Wilson interval, and the mean episode length in steps."""
    names = list(columns)
    tasks = sorted({t for c in columns.values() for t in c.tasks})
    lines = ["| task | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for t in tasks:
        cells = [_cell(columns[n].tasks.get(t)) for n in names]
        instruction = next(c.tasks[t].instruction for c in columns.values() if t in c.tasks)
        lines.append(f"| {t} ({instruction}) | " + " | ".join(cells) + " |")
    lines.append("| **all** | " + " | ".join(_cell(columns[n].overall, bold=True) for n in names) + " |")
    lines.append("")
    lines.append("Cells: success rate (successes/episodes) [95 % Wilson interval], mean steps per episode.")
    return "\n".join(lines) + "\n"


def _cell(r: Rate | None, bold: bool = False) -> str:
    if r is None:
        return "-"
    rate = f"{100 * r.rate:.0f} %"
    lo, hi = r.ci95 or wilson(r.successes, r.episodes)  # result files older than the interval
    cell = f"{f'**{rate}**' if bold else rate} ({r.successes}/{r.episodes}) [{100 * lo:.0f}-{100 * hi:.0f} %]"
    if r.mean_steps is not None:
        cell += f", {r.mean_steps:.0f} steps"
    return cell


def write_result(result: EvalResult, out: Path, name: str) -> tuple[Path, Path]:
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / f"eval-{result.key}.json", out / f"eval-{result.key}.md"
    write_text_atomic(json_path, json.dumps(result.to_json(), indent=2) + "\n")
    used = result.checkpoint_used
    weights = f"Checkpoint {used['name']} (sha256 {used['sha256'][:12]}).\n\n" if used else ""
    write_text_atomic(
        md_path,
        f"# {name}: {result.suite}, {result.protocol}\n\n"
        + weights
        + markdown_table({name: result.summary})
        + split_note({name: result}),
    )
    return json_path, md_path


def split_note(columns: dict[str, EvalResult]) -> str:
    """A line under a success table: whether evaluation scenes were disjoint from training scenes. Runs
    with the same finding share one line (a seed study has dozens of runs); a run that ran in training
    scenes gets its own line, in bold."""
    lines: list[str] = []
    shared: dict[str, list[str]] = {}  # a finding -> the runs it holds for, in table order
    for name, r in columns.items():
        split = r.split
        if split is None:
            continue
        if split.overlapping_episodes:
            lines.append(
                f"**{name}: {split.overlapping_episodes} of {r.overall.episodes} episodes ran in "
                "scenes the policy was trained on (--allow-overlap); they do not measure generalisation.**"
            )
        elif split.checked:
            shared.setdefault(
                f"no evaluation scene is a training scene ({split.dataset}/meta/{SIM_META}).", []
            ).append(name)
        else:
            shared.setdefault(f"split not checked ({split.reason or 'unknown'}).", []).append(name)
    lines += [f"{', '.join(names)}: {finding}" for finding, names in shared.items()]
    return ("\n" + "\n\n".join(lines) + "\n") if lines else ""
