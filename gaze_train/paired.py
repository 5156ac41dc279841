"""Paired comparison of evaluation runs: the same episodes, joined one by one.

Two arms evaluated on the same (task, seed) episodes (for LIBERO the seed picks the benchmark init state)
are compared on their discordant episodes, not on two independent success rates: an episode both arms
solve, or both fail, says nothing about which arm is better. For each pair of arms:

- the 2x2 table of outcomes (both, A only, B only, neither);
- the exact two-sided McNemar p-value: under "no difference" each discordant episode is a fair coin;
- the paired difference in success, rate(A) - rate(B), with Newcombe's 95 % score interval for paired
  proportions (his method 10, built from the two Wilson intervals and the correlation of the outcomes;
  unlike the normal approximation it stays inside [-1, 1] and is sensible at 0 and n of n).

Runs whose episode lists differ are refused: a difference between them could come from the episodes.

Runs are paired only when like is compared with like: the same episodes, evaluated with the same
settings that change an episode's outcome (`OUTCOME_SETTINGS`), by policies trained on the same split of
the same dataset (`check_same_training_data`). Anything else is refused, naming what differs.

Runs of one recipe trained with different seeds (`make libero LIBERO_SEEDS="0 1"`) are pooled into one
arm: arm A's seed-s run is paired with arm B's seed-s run, and the tables of the seeds are added, so each
(training seed, episode) is one pair. That pooled table answers the checkpoint question (these trained
policies on these episodes); whether a recipe is better is `seed_level`'s question, with the seed as the
unit.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from itertools import combinations
from typing import Any

from gaze_train.errors import RunError
from gaze_train.evaluation.results import Episode, EvalResult
from gaze_train.evaluation.stats import wilson


@dataclass(frozen=True)
class PairedTable:
    """Outcomes of arms A and B on the same n episodes."""

    both: int  # A and B succeed
    a_only: int
    b_only: int
    neither: int

    @property
    def n(self) -> int:
        return self.both + self.a_only + self.b_only + self.neither

    @property
    def difference(self) -> float:
        """rate(A) - rate(B)."""
        return (self.a_only - self.b_only) / self.n if self.n else 0.0

    def __add__(self, other: PairedTable) -> PairedTable:
        return PairedTable(
            self.both + other.both,
            self.a_only + other.a_only,
            self.b_only + other.b_only,
            self.neither + other.neither,
        )


def mcnemar_exact(a_only: int, b_only: int) -> float:
    """Exact two-sided McNemar p-value: twice the smaller binomial(n, 1/2) tail of the discordant pairs."""
    n = a_only + b_only
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(a_only, b_only) + 1)) / 2**n
    return min(1.0, 2 * tail)


def paired_difference_ci(t: PairedTable, z: float = 1.96) -> tuple[float, float]:
    """Newcombe's (1998, method 10) 95 % interval for rate(A) - rate(B) on paired outcomes."""
    n = t.n
    if n == 0:
        return (-1.0, 1.0)
    p1, p2 = (t.both + t.a_only) / n, (t.both + t.b_only) / n
    l1, u1 = wilson(t.both + t.a_only, n, z)
    l2, u2 = wilson(t.both + t.b_only, n, z)
    margins = (t.both + t.a_only) * (t.b_only + t.neither) * (t.both + t.b_only) * (t.a_only + t.neither)
    phi = (t.both * t.neither - t.a_only * t.b_only) / math.sqrt(margins) if margins else 0.0
    delta = p1 - p2
    lower = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    upper = delta + math.sqrt(max(0.0, (p2 - l2) ** 2 - 2 * phi * (p2 - l2) * (u1 - p1) + (u1 - p1) ** 2))
    return (max(-1.0, lower), min(1.0, upper))


def outcomes(result: EvalResult) -> dict[Episode, bool]:
    """Success per (task, seed) episode of one evaluation result (`eval-KEY.json`)."""
    return {e.episode: e.success for e in result.episodes}


def pair(a: dict[Episode, bool], b: dict[Episode, bool], names: tuple[str, str]) -> PairedTable:
    """Join two runs' outcomes episode by episode; refuses runs evaluated on different episodes."""
    if a.keys() != b.keys():
        only_a, only_b = sorted(a.keys() - b.keys()), sorted(b.keys() - a.keys())
        first = (only_a or only_b)[0]
        raise RunError(
            f"cannot pair {names[0]} with {names[1]}: their episode lists differ "
            f"({len(only_a)} episodes only in {names[0]}, {len(only_b)} only in {names[1]}, e.g. "
            f"task {first[0]} seed {first[1]}); evaluate both with the same --suite, --episodes-per-task "
            "and --seed"
        )
    counts = {(True, True): 0, (True, False): 0, (False, True): 0, (False, False): 0}
    for episode, success in a.items():
        counts[(success, b[episode])] += 1
    return PairedTable(
        counts[(True, True)], counts[(True, False)], counts[(False, True)], counts[(False, False)]
    )


# The evaluation settings that change what happens in an episode: two runs evaluated with different values
# are not compared on the same episodes, whatever their (task, seed) lists say.
OUTCOME_SETTINGS = (
    "max_steps",
    "size",
    "render_quality",
    "control_freq",
    "cameras",
    "missing_view",
    "paraphrase",
    "perturb",
)


def check_same_settings(columns: dict[str, EvalResult]) -> None:
    """Refuses (RunError) results evaluated with different outcome settings, naming the setting."""
    named = [(name, r.settings) for name, r in columns.items() if r.settings is not None]
    for (a, sa), (b, sb) in combinations(named, 2):
        for setting in OUTCOME_SETTINGS:
            va, vb = getattr(sa, setting, None), getattr(sb, setting, None)
            if va != vb:
                flag = "--" + setting.replace("_", "-")
                raise RunError(
                    f"cannot pair {a} with {b}: they were evaluated with different {flag} ({va!r} and "
                    f"{vb!r}); evaluate both with the same settings"
                )


# config.json fields that say what a run trained on: runs compared episode by episode must share them,
# or a difference between them could come from their data.
TRAINING_DATA_FIELDS = ("dataset", "train_episodes_list", "val_episodes_list")


def check_same_training_data(configs: dict[str, dict[str, Any]]) -> None:
    """Refuses (RunError) runs trained on different datasets or splits, naming both runs."""
    for (a, ca), (b, cb) in combinations(configs.items(), 2):
        for name in TRAINING_DATA_FIELDS:
            if ca.get(name) != cb.get(name):
                what = "dataset" if name == "dataset" else "held-out split"
                raise RunError(
                    f"cannot pair {a} with {b}: they were trained on different {what}s ({name} "
                    f"{ca.get(name)!r} and {cb.get(name)!r}); train both on the same data (gaze-train fit "
                    "--split-seed fixes the split whatever --seed is)"
                )


_NOTE = (
    "Only the discordant episodes (A only, B only) inform the p-value: under no difference each is a fair "
    "coin. Interval: Newcombe's score interval for paired proportions."
)


def _row(label: str, t: PairedTable) -> str:
    lo, hi = paired_difference_ci(t)
    p = mcnemar_exact(t.a_only, t.b_only)
    return (
        f"| {label} | {t.n} | {t.both} | {t.a_only} | {t.b_only} | {t.neither} | "
        f"{100 * t.difference:+.1f} pp [{100 * lo:+.1f}, {100 * hi:+.1f}] | {p:.3g} |"
    )


def _header(first: str) -> list[str]:
    return [
        f"| {first} | episodes | both succeed | A only | B only | neither | rate(A) - rate(B) [95 %] | "
        "McNemar p (exact) |",
        "|---|---|---|---|---|---|---|---|",
    ]


def cell(text: str) -> str:
    """`text` inside a Markdown table cell (a `|` in a run's name would start another cell)."""
    return text.replace("|", "\\|")


def paired_markdown(columns: dict[str, EvalResult], seeds: dict[str, Any] | None = None) -> str:
    """A table of every pair of runs evaluated under one key: the 2x2 counts, the paired difference
    with its interval and the McNemar p-value. Refuses (RunError) runs with different outcome settings,
    and runs of one training seed (`seeds`: run -> its seed) with different episode lists; runs of
    different seeds on different episodes (`eval --rotate`) are left unpaired, and said so."""
    if len(columns) < 2:
        return ""
    check_same_settings(columns)
    seeds = seeds or {}
    runs = {name: outcomes(result) for name, result in columns.items()}
    lines = _header("A vs B")
    apart = []
    for a, b in combinations(runs, 2):
        if runs[a].keys() != runs[b].keys() and seeds.get(a) != seeds.get(b):
            apart.append(f"{cell(a)} and {cell(b)}")
            continue
        lines.append(_row(f"{cell(a)} vs {cell(b)}", pair(runs[a], runs[b], (a, b))))
    if len(lines) == 2:
        lines = []
    lines += ["", f"Paired on the same (task, seed) episodes. {_NOTE}"]
    if apart:
        lines += [
            "",
            f"Not paired, being runs of different training seeds evaluated on their own episodes (eval "
            f"--rotate): {'; '.join(apart)}.",
        ]
    return "\n".join(lines).strip() + "\n"


# What a run's config.json may differ in from another seed of the same recipe.
_SEED_FIELDS = frozenset({"seed", "output", "train_episodes_list", "val_episodes_list"})


@dataclass(frozen=True)
class SeededRun:
    """One run's name, config.json and evaluation result under one key."""

    name: str
    config: dict[str, Any]
    result: EvalResult


def _arm_name(names: list[str]) -> str:
    """baseline-s0, baseline-s1 -> baseline (a -, _ then s, seed or nothing, then digits, ends each name);
    names that do not share such a stem are joined with +."""
    stems = {re.sub(r"[-_](s|seed)?\d+$", "", name) for name in names}
    (stem,) = stems if len(stems) == 1 else ("",)
    return stem if stem and stem not in names else "+".join(names)


def arms(runs: list[SeededRun]) -> dict[str, dict[int, dict[Episode, bool]]]:
    """Runs grouped by recipe (config.json but the seed fields): arm -> training seed -> outcomes.

    Empty when there is nothing to pool: no recipe trained with two seeds, or a recipe with one seed twice.
    """
    groups: dict[str, list[SeededRun]] = {}
    for run in runs:
        fields = {k: v for k, v in run.config.items() if k not in _SEED_FIELDS}
        # the forked design: each seed may fork from its own warm-up; forked or not is the recipe
        fields["init_from"] = bool(fields.get("init_from"))
        recipe = json.dumps(fields, sort_keys=True)
        groups.setdefault(recipe, []).append(run)
    seeds = [[r.config.get("seed") for r in group] for group in groups.values()]
    if all(len(s) < 2 for s in seeds) or any(len(set(s)) != len(s) for s in seeds):
        return {}
    names = [_arm_name([r.name for r in group]) for group in groups.values()]
    if len(set(names)) != len(names):  # two recipes whose runs share a stem: name each arm by its runs
        names = ["+".join(r.name for r in group) for group in groups.values()]
    return {
        name: {int(r.config["seed"]): outcomes(r.result) for r in group}
        for name, group in zip(names, groups.values(), strict=True)
    }


def arm_pairs(pooled: dict[str, dict[int, dict[Episode, bool]]]) -> list[tuple[str, str, list[int]]]:
    """Every pair of arms with the training seeds both have (pairs with none left out)."""
    out = []
    for a, b in combinations(pooled, 2):
        common = sorted(pooled[a].keys() & pooled[b].keys())
        if common:
            out.append((a, b, common))
    return out


def seed_tables(
    pooled: dict[str, dict[int, dict[Episode, bool]]], a: str, b: str, seeds: list[int]
) -> list[PairedTable]:
    """Arm a's seed-s run against arm b's, per seed; refuses a seed evaluated on other episodes."""
    return [pair(pooled[a][s], pooled[b][s], (f"{a} seed {s}", f"{b} seed {s}")) for s in seeds]


def pooled_markdown(runs: list[SeededRun]) -> str:
    """Every pair of arms pooled over the training seeds both have; "" when there is nothing to pool.
    Refuses (RunError) a seed whose two runs were evaluated on different episodes."""
    pooled = arms(runs)
    if len(pooled) < 2:
        return ""
    lines = _header("A vs B (training seeds)")
    for a, b, common in arm_pairs(pooled):
        tables = seed_tables(pooled, a, b, common)
        seeds = ", ".join(map(str, common))
        lines.append(_row(f"{cell(a)} vs {cell(b)} ({seeds})", sum(tables[1:], tables[0])))
    lines += [
        "",
        "The checkpoint question: do these trained policies differ on these episodes? Runs of one recipe "
        "with different training seeds pooled into one arm; each arm's seed-s run is paired with the "
        f"other's seed-s run on the same (task, seed) episodes. {_NOTE} The p-value counts (seed, episode) "
        "pairs as independent: it leaves out how much the training seed moves a recipe, so it says nothing "
        "on whether a recipe is better (the seed-level table does).",
    ]
    return "\n".join(lines) + "\n"
