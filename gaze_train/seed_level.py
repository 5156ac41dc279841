"""The recipe question: does training with recipe A give better policies than training with recipe B?

A McNemar test over pooled (training seed, episode) pairs answers another question: whether these trained
checkpoints differ on these episodes. A recipe's claim is about what training produces, and one training
seed (its initialisation and batch order) gives one trained policy: the episodes of a seed share that
policy, so the replicate of a recipe is the seed, not the episode. Pooling the seeds' 2x2 tables treats
S x E pairs as independent and leaves the seed-to-seed swing out of the p-value.

Arms A and B, seeds s = 1..S trained with both recipes, each seed's two runs evaluated on the same E_s
episodes, with b_s (A only solved) and c_s (B only):

- d_s = (b_s - c_s) / E_s, the seed's paired difference in success; d-bar their mean;
- the 95 % interval d-bar +- t(S-1, 0.975) s_d / sqrt(S) (s_d the SD of the d_s, S - 1 in the divisor);
- the exact two-sided sign-flip p: under "no difference between the recipes" each d_s is as likely to
  have come out with the other sign, so p = #{signs: |sum sign_s d_s| >= |sum d_s|} / 2^S; it cannot go
  below 2^(1-S), which is printed beside it (at least 6 seeds before p < 0.05 is possible);
- the variance split: within a seed q_s = (b_s + c_s) / E_s - d_s^2 (the variance of one episode's
  difference), between seeds tau^2 = max(0, s_d^2 - mean(q_s / E_s)); the design effect of the pooled
  McNemar 1 + E tau^2 / q and the effective number of independent pairs S E / design effect;
- sizing a decisive study from a pilot: an interval for tau (the chi-square interval of the variance of
  d_s less the sampling part) and the seeds per recipe a study with E episodes per seed needs to detect a
  given difference with the t test at 80 % power, v = tau^2 + q / E per seed (`seeds_needed`);
- secondary rows: the probability of improvement (the share of seeds where A beat B, ties half) and a
  leave-one-seed-out range of d-bar (how much one seed moves the estimate).

Formulas and why: docs/design-notes.md ("Statistics: the training seed is the unit").
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from gaze_train.paired import PairedTable, SeededRun, arm_pairs, arms, cell, seed_tables

# More seeds than this are tested by random sign flips (a fixed seed) instead of all 2^S of them.
EXACT_SIGN_FLIP_MAX_SEEDS = 20
MONTE_CARLO_FLIPS = 200_000
SIZING_EFFECT = 0.10  # the true difference in success rate the report's sizing row plans to detect


def _incomplete_beta(x: float, a: float, b: float) -> float:
    """The regularised incomplete beta function I_x(a, b), by its continued fraction (modified Lentz)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    if x > (a + 1) / (a + b + 2):  # the fraction converges fast only below the mean: use the symmetry
        return 1.0 - _incomplete_beta(1.0 - x, b, a)
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    value = d
    for m in range(1, 500):
        for numerator in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            value *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return math.exp(log_front) * value / a


def _invert(cdf: Callable[[float], float], p: float, hi: float) -> float:
    """The x >= 0 where an increasing `cdf` reaches p (p above cdf(0)): bisection, `hi` doubled until
    it brackets."""
    lo = 0.0
    while cdf(hi) < p:
        hi *= 2
    for _ in range(200):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom."""
    tail = 0.5 * _incomplete_beta(df / (df + t * t), df / 2, 0.5)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The p-quantile of Student's t (bisection on `t_cdf`; p in (0, 1))."""
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1 - p, df)
    return _invert(lambda x: t_cdf(x, df), p, 1.0)


def chi2_cdf(x: float, df: float) -> float:
    """P(X <= x) for chi-square with `df` degrees of freedom: the regularised lower incomplete gamma
    P(df / 2, x / 2) by its power series (which converges for every x)."""
    if x <= 0:
        return 0.0
    a, y = df / 2, x / 2
    term = total = 1.0 / a
    for n in range(1, 100_000):
        term *= y / (a + n)
        total += term
        if term < total * 1e-16:
            break
    return min(1.0, math.exp(a * math.log(y) - y - math.lgamma(a)) * total)


def chi2_quantile(p: float, df: float) -> float:
    """The p-quantile of chi-square (bisection on `chi2_cdf`; p in (0, 1))."""
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    return _invert(lambda x: chi2_cdf(x, df), p, max(1.0, 2.0 * df))


def sign_flip_p(d: list[float] | np.ndarray) -> tuple[float, bool]:
    """Two-sided sign-flip (permutation) p of the mean of `d` being 0, and whether it is exact."""
    d = np.asarray(d, dtype=float)
    observed = abs(float(d.sum()))
    tolerance = 1e-9 * max(1.0, observed)  # sums equal in exact arithmetic must count as equal
    if len(d) <= EXACT_SIGN_FLIP_MAX_SEEDS:
        sums = np.zeros(1)
        for value in d:  # every sign pattern: 2^S sums, built one seed at a time
            sums = np.concatenate([sums + value, sums - value])
        return float(np.mean(np.abs(sums) >= observed - tolerance)), True
    signs = np.random.default_rng(0).choice([-1.0, 1.0], size=(MONTE_CARLO_FLIPS, len(d)))
    hits = int(np.sum(np.abs(signs @ d) >= observed - tolerance))
    # the observed signs are one of the patterns: a Monte Carlo p is never 0, nor below the exact floor
    return max((hits + 1) / (MONTE_CARLO_FLIPS + 1), 2.0 ** (1 - len(d))), False


@dataclass(frozen=True)
class SeedLevel:
    """Arms A and B compared with the training seed as the replicate.

    Args:
        seeds: the training seeds both arms were trained with.
        tables: per seed, the 2x2 table of A's and B's outcomes on that seed's episodes.
    """

    seeds: tuple[int, ...]
    tables: tuple[PairedTable, ...]

    def __post_init__(self) -> None:
        if len(self.seeds) != len(self.tables) or not self.seeds:
            raise ValueError("one 2x2 table per training seed, at least one seed")
        if any(t.n == 0 for t in self.tables):
            raise ValueError("a seed with no episodes")

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @cached_property
    def differences(self) -> np.ndarray:
        """d_s = (A only - B only) / E_s per seed."""
        return np.array([t.difference for t in self.tables])

    @property
    def mean(self) -> float:
        return float(self.differences.mean())

    @property
    def sd(self) -> float:
        """s_d: the SD of the per-seed differences (S - 1 in the divisor); 0 with one seed."""
        return float(self.differences.std(ddof=1)) if self.n_seeds > 1 else 0.0

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """d-bar +- t(S-1) s_d / sqrt(S), clipped to [-1, 1] (a difference of two rates lies there)."""
        if self.n_seeds < 2:
            return (-1.0, 1.0)
        half = t_quantile(0.5 + level / 2, self.n_seeds - 1) * self.sd / math.sqrt(self.n_seeds)
        return (max(-1.0, self.mean - half), min(1.0, self.mean + half))

    @cached_property
    def _sign_flip(self) -> tuple[float, bool]:
        return sign_flip_p(self.differences)

    @property
    def sign_flip_p(self) -> float:
        return self._sign_flip[0]

    @property
    def sign_flip_exact(self) -> bool:
        return self._sign_flip[1]

    @property
    def smallest_p(self) -> float:
        """The smallest two-sided p that S seeds can give (every seed the same way): 2^(1-S)."""
        return 2.0 ** (1 - self.n_seeds)

    @property
    def within(self) -> np.ndarray:
        """q_s = (b_s + c_s) / E_s - d_s^2: the variance of one episode's paired difference in seed s."""
        return np.array([(t.a_only + t.b_only) / t.n - t.difference**2 for t in self.tables])

    @property
    def episodes_per_seed(self) -> float:
        return float(np.mean([t.n for t in self.tables]))

    @property
    def tau2(self) -> float:
        """The seed-to-seed variance of the effect: max(0, s_d^2 - mean(q_s / E_s))."""
        return max(0.0, self.sd**2 - self.sampling_variance)

    @property
    def tau(self) -> float:
        return math.sqrt(self.tau2)

    @property
    def sampling_variance(self) -> float:
        """mean(q_s / E_s): the part of s_d^2 that episode noise alone would give."""
        return float(np.mean(self.within / np.array([t.n for t in self.tables])))

    def tau_interval(self, level: float = 0.95) -> tuple[float, float]:
        """An interval for tau: the chi-square interval of the variance of d_s, (S-1) s_d^2 / chi2(S-1)
        at both tails, less the sampling variance, clipped at 0 (treats the d_s as normal and the sampling
        part as known), capped at 1, the largest SD a difference of two rates can have ((0, 1) with one
        seed)."""
        if self.n_seeds < 2:
            return (0.0, 1.0)
        df = self.n_seeds - 1
        low_var = df * self.sd**2 / chi2_quantile(0.5 + level / 2, df)
        high_var = df * self.sd**2 / chi2_quantile(0.5 - level / 2, df)
        low, high = (min(1.0, math.sqrt(max(0.0, v - self.sampling_variance))) for v in (low_var, high_var))
        return (low, high)

    def seeds_needed(
        self, effect: float, episodes: int, tau: float | None = None, power: float = 0.8, alpha: float = 0.05
    ) -> int:
        """Training seeds per recipe for a study with `episodes` paired episodes per seed to detect a true
        difference `effect` (a rate, e.g. 0.10) with the t test at `power`: the smallest S (6 at least,
        below which the sign-flip p cannot reach 0.05) with effect / sqrt(v / S) >= t(S-1, 1-alpha/2) +
        t(S-1, power), v = tau^2 + q / episodes the variance of one seed's difference (tau: this
        comparison's, unless given; q: its mean within-seed episode variance)."""
        tau = self.tau if tau is None else tau
        v = tau**2 + float(self.within.mean()) / episodes
        if v <= 0:
            return 6
        for n in range(6, 100_000):
            if effect / math.sqrt(v / n) >= t_quantile(1 - alpha / 2, n - 1) + t_quantile(power, n - 1):
                return n
        return 100_000

    @property
    def design_effect(self) -> float:
        """1 + E tau^2 / q: how much wider the pooled McNemar's uncertainty really is (inf when no episode
        was discordant but the seeds still differ, which cannot happen; 1 when both are 0)."""
        q = float(self.within.mean())
        if q <= 0:
            return 1.0 if self.tau2 == 0 else math.inf
        return 1.0 + self.episodes_per_seed * self.tau2 / q

    @property
    def effective_pairs(self) -> float:
        """The pooled pairs' worth in independent pairs: S E / design effect."""
        return self.n_seeds * self.episodes_per_seed / self.design_effect

    @property
    def probability_of_improvement(self) -> float:
        """The share of seeds where A's run beat B's, a tie counting half."""
        d = self.differences
        return float((np.sum(d > 0) + 0.5 * np.sum(d == 0)) / len(d))

    @property
    def leave_one_out(self) -> tuple[float, float]:
        """The smallest and largest d-bar with one seed left out (the mean itself with one seed)."""
        d = self.differences
        if len(d) < 2:
            return (self.mean, self.mean)
        means = [(d.sum() - x) / (len(d) - 1) for x in d]
        return (float(min(means)), float(max(means)))

    def decided(self, alpha: float = 0.05) -> bool:
        """The README's pre-registered rule: sign-flip p < alpha and the t interval excludes 0."""
        lo, hi = self.interval(1 - alpha)
        return self.n_seeds >= 2 and self.sign_flip_p < alpha and (lo > 0 or hi < 0)


def _pp(x: float) -> str:
    return f"{100 * x:+.1f}"


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 0.001 else f"{p:.1e}"


def verdict(result: SeedLevel, a: str, b: str) -> str:
    """The pre-registered rule's answer in words."""
    if not result.decided():
        return "not decided"
    return f"{a} better" if result.mean > 0 else f"{b} better"


def seed_level_markdown(runs: list[SeededRun]) -> str:
    """The recipe question for every pair of arms with 2+ common training seeds: the headline table, then
    the secondary rows; with one seed per recipe, a sentence saying that no recipe-level claim can be
    made. "" for a single run."""
    if len(runs) < 2:
        return ""
    pooled = arms(runs)
    pairs = [(a, b, seeds) for a, b, seeds in arm_pairs(pooled) if len(seeds) >= 2] if pooled else []
    if not pairs:
        return (
            "**No recipe-level claim can be made here**: no two recipes were both trained with two or more "
            "training seeds. The tables below compare these trained checkpoints on these episodes; whether "
            "a recipe gives better policies needs several training seeds per recipe (the seed is the "
            "replicate), and 6 or more before the sign-flip test can reach p < 0.05 "
            "(`make demo-seeds`, `make libero LIBERO_SEEDS=...`).\n"
        )
    head = [
        "| A vs B | seeds | mean paired difference rate(A) - rate(B) [95 % t interval] | sign-flip p "
        "(smallest possible) | seed SD of the effect (tau) | design effect | pooled pairs worth | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    second = [
        "| A vs B | per-seed differences (pp) | P(A's run beats B's) across seeds | d-bar leaving one seed out |",
        "|---|---|---|---|",
    ]
    sizing = [
        f"| A vs B | tau [95 % interval] | differences the t interval rules out | seeds per recipe to detect "
        f"{100 * SIZING_EFFECT:.0f} pp at 80 % power, same episodes per seed: at tau / at tau's upper bound |",
        "|---|---|---|---|",
    ]
    left_out = []
    for a, b, seeds in pairs:
        r = SeedLevel(tuple(seeds), tuple(seed_tables(pooled, a, b, seeds)))
        for arm, other in ((a, b), (b, a)):
            alone = sorted(pooled[arm].keys() - pooled[other].keys())
            if alone:
                listed = ", ".join(map(str, alone))
                left_out.append(f"{cell(arm)} seed(s) {listed} (no {cell(other)} run of that seed)")
        lo, hi = r.interval()
        exact = "" if r.sign_flip_exact else ", Monte Carlo"
        head.append(
            f"| {cell(a)} vs {cell(b)} | {r.n_seeds} ({', '.join(map(str, seeds))}) | {_pp(r.mean)} pp [{_pp(lo)}, {_pp(hi)}] | "
            f"{_p(r.sign_flip_p)} ({_p(r.smallest_p)}{exact}) | {100 * r.tau:.1f} pp | "
            f"{r.design_effect:.2f} | {r.effective_pairs:.1f} of {r.n_seeds * r.episodes_per_seed:.0f} | "
            f"{cell(verdict(r, a, b))} |"
        )
        lo1, hi1 = r.leave_one_out
        second.append(
            f"| {cell(a)} vs {cell(b)} | {', '.join(f'{100 * d:+.0f}' for d in r.differences)} | "
            f"{r.probability_of_improvement:.2f} | {_pp(lo1)} to {_pp(hi1)} pp |"
        )
        t_lo, t_hi = r.tau_interval()
        e = round(r.episodes_per_seed)
        sizing.append(
            f"| {cell(a)} vs {cell(b)} | {100 * r.tau:.1f} pp [{100 * t_lo:.1f}, {100 * t_hi:.1f}] | "
            f"below {_pp(lo)} pp and above {_pp(hi)} pp | {r.seeds_needed(SIZING_EFFECT, e)} / "
            f"{r.seeds_needed(SIZING_EFFECT, e, tau=t_hi)} ({e} episodes) |"
        )
    if left_out:
        head += ["", "Left out (a seed pairs only with the same seed): " + "; ".join(left_out) + "."]
    return (
        "\n".join(
            [
                *head,
                "",
                "The recipe question, with the training seed as the unit: each seed gives one paired "
                "difference d_s (A's seed-s run against B's on the same episodes); the interval is the t "
                "interval of their mean, the p the exact sign-flip test over the seeds. tau is the seed-to-seed "
                "SD of the effect beyond episode noise; the design effect says how many times the pooled "
                "McNemar overstates its information. Verdict (the README's pre-registered rule): a recipe is "
                "better only if the sign-flip p < 0.05 and the interval excludes 0.",
                "",
                "Secondary (sensitivity, not the test):",
                "",
                *second,
                "",
                "Sizing a decisive study from these seeds (estimates: tau from few seeds is uncertain, so the "
                "upper bound is the safer plan; `SeedLevel.seeds_needed` answers for other episode counts):",
                "",
                *sizing,
            ]
        )
        + "\n"
    )
