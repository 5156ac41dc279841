"""The recipe question: the training seed as the unit, against hand-computed values and scipy; the split
that no longer depends on the training seed; report's seed-level section and its refusals."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from gaze_train.errors import RunError
from gaze_train.paired import PairedTable, mcnemar_exact
from gaze_train.seed_level import SeedLevel, sign_flip_p, t_cdf, t_quantile

# The README's make libero-cpu numbers (session 4): per seed, 30 paired episodes. Kinematic gaze vs
# lambda 0 won 10 more with seed 0 and lost 11 more with seed 1 (A only / B only split as below).
KIN_VS_BASE = SeedLevel((0, 1), (PairedTable(9, 10, 0, 11), PairedTable(8, 2, 13, 7)))
# lambda 0 vs uniform: 9/30 vs 7/30 (2 won, 0 lost) and 21/30 vs 17/30 (4 won, 0 lost).
BASE_VS_UNIFORM = SeedLevel((0, 1), (PairedTable(7, 2, 0, 21), PairedTable(17, 4, 0, 9)))


def test_the_readme_two_seed_comparison_by_hand():
    r = KIN_VS_BASE
    assert r.differences.tolist() == pytest.approx([10 / 30, -11 / 30])
    assert r.mean == pytest.approx(-1 / 60)
    assert r.sd == pytest.approx(0.7 / math.sqrt(2))
    # two seeds pointing opposite ways: every sign pattern is at least as extreme as the observed one
    assert r.sign_flip_p == 1.0 and r.smallest_p == 0.5
    # q_0 = 10/30 - (1/3)^2 = 2/9, q_1 = 15/30 - (11/30)^2 = 329/900; mean(q/E) = 529/54000
    assert r.within.tolist() == pytest.approx([2 / 9, 329 / 900])
    assert r.tau2 == pytest.approx(0.245 - 529 / 54000)
    assert r.tau == pytest.approx(0.4850, abs=1e-4)  # the "about 48 pp"
    q = (2 / 9 + 329 / 900) / 2
    assert r.design_effect == pytest.approx(1 + 30 * (0.245 - 529 / 54000) / q)
    assert r.effective_pairs == pytest.approx(60 / r.design_effect) and 2 < r.effective_pairs < 3
    # t(1) = 12.71: the interval is wider than any difference of rates, so it is clipped
    assert r.interval() == (-1.0, 1.0)
    assert not r.decided()


def test_tau_is_zero_when_the_seeds_differ_no_more_than_episode_noise():
    r = BASE_VS_UNIFORM
    assert r.mean == pytest.approx(0.1)
    # s_d^2 = (2/30)^2 / 2 = 0.00222 < mean(q_s / E_s) = (56/900 + 104/900) / 2 / 30 = 0.00296
    assert r.sd**2 < float(np.mean(r.within / 30))
    assert r.tau2 == 0.0 and r.design_effect == 1.0 and r.effective_pairs == 60.0
    lo, hi = r.interval()
    half = 12.706204736174694 * (2 / 30) / math.sqrt(2) / math.sqrt(2)
    assert (lo, hi) == pytest.approx((0.1 - half, 0.1 + half))
    # both seeds positive: half of the four sign patterns reach |sum| = 6/30; 2^(1-2) is the floor
    assert r.sign_flip_p == 0.5 == r.smallest_p
    # the pooled McNemar's "p = 0.031" of the README, against the seed-level t p of about 0.2
    assert mcnemar_exact(6, 0) == pytest.approx(0.03125)
    t = r.mean / (r.sd / math.sqrt(2))
    assert 2 * (1 - t_cdf(t, 1)) == pytest.approx(1 - 2 * math.atan(3) / math.pi)  # t(1) is Cauchy
    assert 2 * (1 - t_cdf(t, 1)) == pytest.approx(0.2048, abs=1e-4)


def test_every_seed_agreeing_reaches_the_smallest_p_and_is_decided():
    tables = tuple(PairedTable(10, 8 + s % 2, 1, 11) for s in range(6))
    r = SeedLevel(tuple(range(6)), tables)
    assert r.sign_flip_p == pytest.approx(2 / 64) == r.smallest_p
    assert r.probability_of_improvement == 1.0
    assert r.interval()[0] > 0 and r.decided()
    lo, hi = r.leave_one_out
    assert lo <= r.mean <= hi
    # the same with 5 seeds cannot be decided: 2^(1-5) = 0.0625
    five = SeedLevel(tuple(range(5)), tables[:5])
    assert five.sign_flip_p == pytest.approx(1 / 16) and not five.decided()


def test_sign_flip_enumeration_for_six_and_eight_seeds():
    # magnitudes 1..5 and 1, the last negative: observed sum 14 of 16. Flipping a subset F of the signs
    # gives 16 - 2 sum(F); |.| >= 14 needs sum(F) <= 1 or >= 15: {}, {1}, {1'} and their complements
    assert sign_flip_p([1, 2, 3, 4, 5, -1]) == (pytest.approx(6 / 64), True)
    # magnitudes 1..8, the 1 negative: observed 34 of 36; sum(F) <= 1 or >= 35: {}, {1} and complements
    assert sign_flip_p([-1, 2, 3, 4, 5, 6, 7, 8]) == (pytest.approx(4 / 256), True)
    # and against a brute-force count over all sign patterns, for values with ties
    d = np.array([0.1, -0.2, 0.1, 0.3, 0.0, -0.1, 0.2, 0.1])
    count = sum(
        abs(float(np.dot(signs, d))) >= abs(d.sum()) - 1e-12
        for signs in itertools.product([-1, 1], repeat=len(d))
    )
    assert sign_flip_p(d) == (pytest.approx(count / 256), True)


def test_the_t_quantile_interval_and_mcnemar_agree_with_scipy():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 3, 5, 7, 11, 30, 120):
        assert t_quantile(0.975, df) == pytest.approx(stats.t.ppf(0.975, df), rel=1e-9)
        assert t_cdf(-1.7, df) == pytest.approx(stats.t.cdf(-1.7, df), rel=1e-9)
    r = SeedLevel(tuple(range(7)), tuple(PairedTable(10, 3 + s, 2 * (s % 3), 10) for s in range(7)))
    lo, hi = stats.t.interval(0.95, 6, loc=r.mean, scale=r.sd / math.sqrt(7))
    assert r.interval() == (pytest.approx(lo, rel=1e-9), pytest.approx(hi, rel=1e-9))
    for b, c in ((12, 2), (0, 3), (5, 5), (1, 9), (17, 30)):
        assert mcnemar_exact(b, c) == pytest.approx(stats.binomtest(b, b + c, 0.5).pvalue, rel=1e-9)


# --- the split -------------------------------------------------------------------------------------------


def test_the_split_is_the_same_for_every_training_seed_and_keeps_each_task(tiny_dataset):
    from gaze_train.config import FitConfig
    from gaze_train.trainer import resolve

    runs = [resolve(FitConfig(dataset=str(tiny_dataset), seed=s, gaze="none")) for s in (0, 1, 7)]
    assert len({(tuple(r.cfg.train_episodes_list), tuple(r.cfg.val_episodes_list)) for r in runs}) == 1
    other = resolve(FitConfig(dataset=str(tiny_dataset), seed=0, split_seed=3, gaze="none", val_episodes=2))
    # 4 episodes of two tasks (0 and 2: task 0, 1 and 3: task 1): one held out of each
    assert sorted(e % 2 for e in other.cfg.val_episodes_list) == [0, 1]


def test_the_stratified_split_holds_out_in_proportion_and_never_a_tasks_last_demo():
    from gaze_train.data import split_episodes

    episodes = list(range(15))
    tasks = {e: (f"task {e // 5}",) for e in episodes}
    for seed in range(20):
        train, val = split_episodes(episodes, -1, seed, tasks)  # 2 of 15 held out
        assert len(val) == 2 and sorted(train + val) == episodes
        assert len({e // 5 for e in val}) == 2  # never two of one task's five
    train, val = split_episodes(episodes, 12, 0, tasks)
    assert sorted({e // 5 for e in train}) == [0, 1, 2]  # 4 of each task held out, one kept
    # asked for more than that allows: the 13th comes from one task's last demonstration
    train, val = split_episodes(episodes, 13, 0, tasks)
    assert len(train) == 2 and len({e // 5 for e in train}) == 2
    # one demonstration per task (make demo's pick:red / pick:green at 2 episodes): one is still held out
    assert split_episodes([0, 1], -1, 0, {0: ("red",), 1: ("green",)})[1] in ([0], [1])
    # sizes 5, 1, 1 and 5 held out: four from the big task first, one task's only demo last
    big = {e: ("a",) if e < 5 else (f"t{e}",) for e in range(7)}
    train, val = split_episodes(list(range(7)), 5, 0, big)
    assert sum(e < 5 for e in val) == 4 and len(val) == 5


# --- report ------------------------------------------------------------------------------------------------


def _result(outcomes: list[bool]) -> dict:
    from gaze_train.evaluation.results import EpisodeResult
    from gaze_train.evaluation.stats import summarise

    episodes = [
        {"task": "libero_spatial:0", "seed": i, "success": ok, "instruction": "t", "steps": 10}
        for i, ok in enumerate(outcomes)
    ]
    summary = summarise([EpisodeResult.from_json(e) for e in episodes]).to_json()
    head = {"key": "libero-spatial-standard", "suite": "libero_spatial", "protocol": "standard"}
    return head | summary | {"episodes": episodes, "settings": {"suite": "x", "max_steps": 280}}


def _run(root: Path, name: str, seed: int, gaze: str, outcomes: list[bool], **config) -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    base = {"foveate": False, "gaze": gaze, "lambda": 0.1, "seed": seed, "output": str(run)}
    split = {"dataset": "/d", "train_episodes_list": [0, 1, 2], "val_episodes_list": [3]}
    (run / "config.json").write_text(json.dumps(base | split | config))
    (run / "eval" / "eval-libero-spatial-standard.json").write_text(json.dumps(_result(outcomes)))
    return run


def _arms(tmp_path: Path, seeds: range, **extra) -> list[Path]:
    runs = []
    for s in seeds:
        base = [i < 2 for i in range(10)]  # 2 of 10
        gaze = [i < 5 + s % 2 for i in range(10)]  # 5 or 6 of 10, every baseline success kept
        runs += [
            _run(tmp_path, f"baseline-s{s}", s, "none", base),
            _run(tmp_path, f"gaze-s{s}", s, "g", gaze),
        ]
    return runs


def test_report_opens_with_the_seed_level_row(tmp_path):
    from gaze_train.report import write_report

    text = write_report(_arms(tmp_path, range(6)), tmp_path / "report").read_text()
    recipe = text.index("## Does recipe A beat recipe B?")
    assert recipe < text.index("## Success per task") < text.index("### Checkpoints paired, seeds pooled")
    # gaze - baseline = -0.3 or -0.4 per seed, alternating: mean -0.35, every seed the same way
    r = SeedLevel(tuple(range(6)), tuple(PairedTable(2, 0, 3 + s % 2, 5 - s % 2) for s in range(6)))
    lo, hi = r.interval()
    row = (
        f"| baseline vs gaze | 6 (0, 1, 2, 3, 4, 5) | -35.0 pp [{100 * lo:+.1f}, {100 * hi:+.1f}] | 0.031 (0.031) | "
        f"{100 * r.tau:.1f} pp | {r.design_effect:.2f} |"
    )
    assert row in text and "| gaze better |" in text
    assert "| baseline vs gaze | -30, -40, -30, -40, -30, -40 | 0.00 |" in text


def test_report_makes_no_recipe_claim_with_one_seed(tmp_path):
    from gaze_train.report import write_report

    text = write_report(_arms(tmp_path, range(1)), tmp_path / "report").read_text()
    assert "No recipe-level claim can be made here" in text and "| verdict |" not in text


def test_report_refuses_runs_trained_on_different_splits(tmp_path):
    from gaze_train.report import write_report

    runs = _arms(tmp_path, range(2))
    config = json.loads((runs[3] / "config.json").read_text())
    config["val_episodes_list"] = [2]
    config["train_episodes_list"] = [0, 1, 3]
    (runs[3] / "config.json").write_text(json.dumps(config))
    with pytest.raises(RunError, match=r"trained on different held-out splits \(train_episodes_list"):
        write_report(runs, tmp_path / "report")


def test_report_refuses_runs_evaluated_with_other_outcome_settings(tmp_path):
    from gaze_train.report import write_report

    runs = [_run(tmp_path, "a", 0, "none", [True, False]), _run(tmp_path, "b", 0, "g", [True, True])]
    result = json.loads((runs[1] / "eval" / "eval-libero-spatial-standard.json").read_text())
    result["settings"]["max_steps"] = 40
    (runs[1] / "eval" / "eval-libero-spatial-standard.json").write_text(json.dumps(result))
    with pytest.raises(RunError, match=r"cannot pair a with b: .* different --max-steps \(280 and 40\)"):
        write_report(runs, tmp_path / "report")


# --- what a hostile probe found -------------------------------------------------------------------------


def _rotated(root: Path, name: str, seed: int, gaze: str, outcomes: list[bool], **config) -> Path:
    """A run evaluated on its seed's own block of init states (`eval --rotate`)."""
    run = _run(root, name, seed, gaze, outcomes, **config)
    path = run / "eval" / "eval-libero-spatial-standard.json"
    result = json.loads(path.read_text())
    for i, episode in enumerate(result["episodes"]):
        episode["seed"] = len(outcomes) * seed + i
    path.write_text(json.dumps(result))
    return run


def test_rotated_evaluations_pair_within_each_seed(tmp_path):
    from gaze_train.report import write_report

    runs = []
    for s in range(6):
        runs += [
            _rotated(tmp_path, f"baseline-s{s}", s, "none", [i < 2 for i in range(10)]),
            _rotated(tmp_path, f"gaze-s{s}", s, "g", [i < 6 for i in range(10)]),
        ]
    runs.append(_rotated(tmp_path, "gaze-s6", 6, "g", [True] * 10))  # a seed only one arm has
    text = write_report(runs, tmp_path / "report").read_text()
    assert "| baseline vs gaze | 6 (0, 1, 2, 3, 4, 5) | -40.0 pp [-40.0, -40.0] | 0.031 (0.031) |" in text
    assert "Left out (a seed pairs only with the same seed): gaze seed(s) 6 (no baseline run of that" in text
    assert "| baseline-s0 vs gaze-s0 | 10 |" in text  # the checkpoint table keeps each seed's pair
    assert "Not paired, being runs of different training seeds evaluated on their own episodes" in text


def test_a_monte_carlo_p_is_never_below_the_exact_floor():
    p, exact = sign_flip_p([0.2] * 22)
    assert not exact and p >= 2.0**-21 and p > 0


def test_forked_runs_pool_into_their_recipes_and_arm_names_are_whole():
    from gaze_train.paired import _arm_name, arms

    runs = [
        _seeded(f"{arm}-s{s}", s, gaze, {("t", 0): ok}, init_from=f"/w/warm-s{s}")
        for s in range(3)
        for arm, gaze, ok in (("baseline", "none", False), ("gaze", "g", True))
    ]
    assert set(arms(runs)) == {"baseline", "gaze"}
    assert _arm_name(["run10", "run11"]) == "run10+run11"
    assert _arm_name(["base_seed3", "base_seed12"]) == "base"


def _seeded(name: str, seed: int, gaze: str, successes: dict, **config):
    from gaze_train.evaluation.results import EpisodeResult, EvalResult
    from gaze_train.evaluation.stats import summarise
    from gaze_train.paired import SeededRun

    episodes = [
        {"task": t, "seed": s, "success": ok, "instruction": t, "steps": 1}
        for (t, s), ok in successes.items()
    ]
    summary = summarise([EpisodeResult.from_json(e) for e in episodes]).to_json()
    result = {"key": "k", "suite": "s", "protocol": "standard"} | summary | {"episodes": episodes}
    config = {"gaze": gaze, "lambda": 0.1, "seed": seed, "output": name} | config
    return SeededRun(name, config, EvalResult.from_json(result))


def test_the_schedule_floor_takes_one_and_a_huge_seed_names_one_bound():
    from gaze_train.config import FitConfig
    from gaze_train.errors import ConfigError

    FitConfig(lr_floor=1.0).check()
    with pytest.raises(ConfigError) as refused:
        FitConfig(split_seed=10**30).check()
    assert str(refused.value).endswith("must be an integer >= 0 and < 4294967296")


# --- sizing a study from a pilot --------------------------------------------------------------------------


def test_chi_square_quantiles_match_scipy():
    from scipy import stats

    from gaze_train.seed_level import chi2_cdf, chi2_quantile

    for df in (1, 5, 11, 200):
        for p in (0.025, 0.5, 0.975):
            assert chi2_quantile(p, df) == pytest.approx(stats.chi2.ppf(p, df), rel=1e-9)
    assert chi2_cdf(3.0, 4) == pytest.approx(stats.chi2.cdf(3.0, 4), rel=1e-12)


def test_tau_interval_by_hand():
    # README's two seeds: d = +1/3, -11/30; s_d^2 = 0.245; sampling part mean(q_s / 30)
    r = KIN_VS_BASE
    sampling = ((10 / 30 - (10 / 30) ** 2) + (15 / 30 - (11 / 30) ** 2)) / 2 / 30
    low = math.sqrt(r.sd**2 / 5.023886187314888 - sampling)  # chi2(1) quantile 0.975
    assert r.tau_interval() == pytest.approx((low, 1.0))  # the upper end capped at 1
    assert r.tau_interval()[0] < r.tau < r.tau_interval()[1]
    assert SeedLevel((0,), (PairedTable(1, 1, 0, 1),)).tau_interval() == (0.0, 1.0)


def test_seeds_needed_is_the_smallest_study_that_reaches_the_power():
    from scipy import stats

    r = KIN_VS_BASE
    for tau, episodes in ((r.tau, 30), (0.1, 30), (0.0, 100)):
        n = r.seeds_needed(0.10, episodes, tau=tau)
        v = tau**2 + r.within.mean() / episodes

        def reaches(s: int, v: float = v) -> bool:
            return 0.10 / math.sqrt(v / s) >= stats.t.ppf(0.975, s - 1) + stats.t.ppf(0.8, s - 1)

        assert reaches(n) and (n == 6 or not reaches(n - 1))
    # the README's 48.5 pp seed SD needs on the order of 200 seeds for 10 pp; no seed variance, a handful
    assert 150 < r.seeds_needed(0.10, 30) < 250
    assert r.seeds_needed(0.10, 100, tau=0.0) < 20
