"""Paired comparison of evaluation runs: McNemar, Newcombe's interval, the join and its refusal."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gaze_train.errors import RunError
from gaze_train.evaluation.results import EpisodeResult
from gaze_train.evaluation.stats import summarise
from gaze_train.paired import PairedTable, mcnemar_exact, pair, paired_difference_ci


def test_mcnemar_exact_against_hand_computed_tails():
    # 12 vs 2 discordant: 2 * (C(14,0) + C(14,1) + C(14,2)) / 2^14 = 2 * 106 / 16384
    assert mcnemar_exact(12, 2) == pytest.approx(212 / 16384, abs=1e-12)
    # 3 vs 0: 2 * 1/8
    assert mcnemar_exact(0, 3) == pytest.approx(0.25, abs=1e-12)
    # balanced discordance and no discordance are no evidence at all
    assert mcnemar_exact(4, 4) == 1.0 and mcnemar_exact(0, 0) == 1.0


def test_newcombe_interval_matches_the_published_example():
    # Newcombe (1998), paired example a=36, b=12, c=2, d=0: difference 0.200, method 10 0.0569 to 0.3404
    t = PairedTable(both=36, a_only=12, b_only=2, neither=0)
    lo, hi = paired_difference_ci(t)
    assert t.difference == pytest.approx(0.2)
    assert lo == pytest.approx(0.0569, abs=5e-5) and hi == pytest.approx(0.3404, abs=5e-5)
    # identical arms: an interval symmetric around 0 that contains it
    lo, hi = paired_difference_ci(PairedTable(2, 1, 1, 1))
    assert lo == pytest.approx(-hi) and lo < 0 < hi


def _result(successes: dict[tuple[str, int], bool]) -> dict:
    episodes = [
        {"task": task, "seed": seed, "success": ok, "instruction": task, "steps": 10}
        for (task, seed), ok in successes.items()
    ]
    summary = summarise([EpisodeResult.from_json(e) for e in episodes]).to_json()
    return (
        {"key": "libero-spatial-standard", "suite": "libero_spatial", "protocol": "standard"}
        | summary
        | {
            "episodes": episodes,
            "split": {"checked": True, "dataset": "d", "overlapping_episodes": 0},
        }
    )


def test_pair_joins_by_episode_not_by_position():
    a = {("t0", 0): True, ("t0", 1): False, ("t1", 0): True}
    b = {("t1", 0): False, ("t0", 1): False, ("t0", 0): True}  # same episodes, another order
    t = pair(a, b, ("a", "b"))
    assert (t.both, t.a_only, t.b_only, t.neither) == (1, 1, 0, 1)


def test_pair_refuses_runs_on_different_episodes():
    a = {("t0", 0): True, ("t0", 1): False}
    b = {("t0", 0): True, ("t0", 2): False}
    with pytest.raises(
        RunError, match=r"episode lists differ \(1 episodes only in a, 1 only in b, e\.g\. task t0 seed 1\)"
    ):
        pair(a, b, ("a", "b"))


def _run(root: Path, name: str, outcomes: dict[tuple[str, int], bool], **config) -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"foveate": False, "gaze": "none", "lambda": 0.0} | config))
    (run / "eval" / "eval-libero-spatial-standard.json").write_text(json.dumps(_result(outcomes)))
    return run


def test_report_shows_the_paired_table_and_refuses_unpaired_runs(tmp_path):
    from gaze_train.report import write_report

    episodes = [(f"libero_spatial:{t}", s) for t in range(3) for s in range(4)]
    base = {e: i % 3 == 0 for i, e in enumerate(episodes)}  # 4 of 12
    gaze = {e: i % 3 != 2 for i, e in enumerate(episodes)}  # 8 of 12, every baseline success kept
    runs = [_run(tmp_path, "baseline", base), _run(tmp_path, "gaze", gaze)]
    text = write_report(runs, tmp_path / "report").read_text()
    assert "### Checkpoints paired: libero_spatial, standard" in text
    p = mcnemar_exact(0, 4)
    assert "| baseline vs gaze | 12 | 4 | 0 | 4 | 4 | -33.3 pp [" in text and f"| {p:.3g} |" in text

    fewer = _run(tmp_path, "fewer", dict(list(gaze.items())[:-1]))
    with pytest.raises(RunError, match="cannot pair baseline with fewer"):
        write_report([runs[0], fewer], tmp_path / "report2")


def _seeded(name: str, seed: int, gaze: str, successes: dict[tuple[str, int], bool]):
    from gaze_train.evaluation.results import EvalResult
    from gaze_train.paired import SeededRun

    config = {
        "gaze": gaze,
        "lambda": 0.1,
        "seed": seed,
        "output": f"runs/{name}",
        "val_episodes_list": [seed],
    }
    return SeededRun(name, config, EvalResult.from_json(_result(successes)))


def test_seeds_of_one_recipe_pool_into_one_arm_paired_seed_by_seed():
    from gaze_train.paired import arms, pooled_markdown

    episodes = [("t0", 0), ("t0", 1), ("t1", 0)]
    runs = [
        _seeded("baseline-s0", 0, "none", dict(zip(episodes, [True, False, False], strict=True))),
        _seeded("baseline-s1", 1, "none", dict(zip(episodes, [False, False, True], strict=True))),
        _seeded("gaze-s0", 0, "g", dict(zip(episodes, [True, True, False], strict=True))),
        _seeded("gaze-s1", 1, "g", dict(zip(episodes, [True, True, True], strict=True))),
    ]
    pooled = arms(runs)
    assert set(pooled) == {"baseline", "gaze"} and set(pooled["gaze"]) == {0, 1}
    # seed 0: both 1, gaze only 1, neither 1; seed 1: both 1, gaze only 2; summed: 2 both, 0, 3, 1 neither
    text = pooled_markdown(runs)
    p = mcnemar_exact(0, 3)
    assert "| baseline vs gaze (0, 1) | 6 | 2 | 0 | 3 | 1 | -50.0 pp [" in text and f"| {p:.3g} |" in text
    # a seed only one arm has is left out of that pair, not paired with another seed
    text = pooled_markdown(runs[:3])
    assert "| baseline vs gaze (0) | 3 | 1 | 0 | 1 | 1 |" in text


def test_nothing_is_pooled_without_two_seeds_of_a_recipe():
    from gaze_train.paired import arms, pooled_markdown

    ok = {("t0", 0): True}
    one_each = [_seeded("baseline", 0, "none", ok), _seeded("gaze", 0, "g", ok)]
    assert arms(one_each) == {} and pooled_markdown(one_each) == ""
    same_seed_twice = [_seeded("a", 0, "none", ok), _seeded("b", 0, "none", ok), _seeded("c", 1, "g", ok)]
    assert arms(same_seed_twice) == {}


def test_report_pools_the_seeds_of_each_arm(tmp_path):
    from gaze_train.report import write_report

    episodes = [(f"libero_spatial:{t}", s) for t in range(2) for s in range(3)]
    runs = [
        _run(
            tmp_path,
            f"{arm}-s{seed}",
            {e: (i + seed) % k == 0 for i, e in enumerate(episodes)},
            seed=seed,
            gaze=g,
        )
        for arm, g, k in (("baseline", "none", 3), ("uniform", "uniform", 2))
        for seed in (0, 1)
    ]
    text = write_report(runs, tmp_path / "report").read_text()
    assert "### Checkpoints paired, seeds pooled: libero_spatial, standard" in text
    assert "| baseline vs uniform (0, 1) | 12 |" in text
