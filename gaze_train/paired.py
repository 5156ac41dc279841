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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import combinations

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
            f"task {first[0]} seed {first[1]}); evaluate both with the same --suite, --episodes and --seed"
        )
    counts = {(True, True): 0, (True, False): 0, (False, True): 0, (False, False): 0}
    for episode, success in a.items():
        counts[(success, b[episode])] += 1
    return PairedTable(
        counts[(True, True)], counts[(True, False)], counts[(False, True)], counts[(False, False)]
    )


def paired_markdown(columns: dict[str, EvalResult]) -> str:
    """A table of every pair of runs evaluated under one key: the 2x2 counts, the paired difference
    with its interval and the McNemar p-value. Refuses (RunError) runs with different episode lists."""
    if len(columns) < 2:
        return ""
    runs = {name: outcomes(result) for name, result in columns.items()}
    lines = [
        "| A vs B | episodes | both succeed | A only | B only | neither | rate(A) - rate(B) [95 %] | "
        "McNemar p (exact) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for a, b in combinations(runs, 2):
        t = pair(runs[a], runs[b], (a, b))
        lo, hi = paired_difference_ci(t)
        p = mcnemar_exact(t.a_only, t.b_only)
        lines.append(
            f"| {a} vs {b} | {t.n} | {t.both} | {t.a_only} | {t.b_only} | {t.neither} | "
            f"{100 * t.difference:+.1f} pp [{100 * lo:+.1f}, {100 * hi:+.1f}] | {p:.3g} |"
        )
    lines += [
        "",
        "Paired on the same (task, seed) episodes. Only the discordant episodes (A only, B only) inform "
        "the p-value: under no difference each is a fair coin. Interval: Newcombe's score interval for "
        "paired proportions.",
    ]
    return "\n".join(lines) + "\n"
