"""What lowers a recipe's seed-to-seed spread: the weight average, the schedule's floor, the forked design
(fit from another run's weights) and rotated evaluation scenes."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from gaze_train.averaging import WeightAverage
from gaze_train.checkpoint import resolve_checkpoint
from gaze_train.errors import RunError
from gaze_train.trainer import fit, lr_factor
from tests.support.train import tiny_fit


def test_the_schedule_decays_to_its_floor():
    assert lr_factor(99, 0, 100, floor=0.0) == pytest.approx(0.0, abs=1e-3)
    assert lr_factor(100, 0, 100) == pytest.approx(0.1)  # today's default: 10 % of the peak
    assert lr_factor(100, 0, 100, floor=0.0) == 0.0
    assert lr_factor(50, 0, 100, floor=0.0) == pytest.approx(0.5, abs=0.02)


def test_the_weight_average_follows_its_formula():
    net = torch.nn.Linear(2, 1)
    average = WeightAverage(net, decay=0.75)
    start = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(4.0)
    average.update(net)  # start + (1 - 0.75) * 4
    assert torch.allclose(average.policy.weight, start + 1.0)
    assert not average.policy.weight.requires_grad
    with pytest.raises(ValueError):
        WeightAverage(net, decay=1.0)


def test_checkpoints_hold_the_average_and_a_resume_continues_both_exactly(tiny_dataset, tmp_path):
    common = dict(steps=12, save_every=6, ema_decay=0.9)
    whole = fit(tiny_fit(tiny_dataset, tmp_path / "whole", **common), progress=False)
    last = fit(tiny_fit(tiny_dataset, tmp_path / "last", steps=12, save_every=6), progress=False)
    averaged = load_file(resolve_checkpoint(whole) / "model.safetensors")
    plain = load_file(resolve_checkpoint(last) / "model.safetensors")
    state = torch.load(resolve_checkpoint(whole) / "training_state.pt", weights_only=True)
    # the same training (seed, batches): the optimiser's weights equal the plain run's, the checkpoint
    # holds something else, the average
    trained = state["trained_weights"]
    assert all(torch.equal(trained[k], plain[k]) for k in plain)
    assert any(not torch.equal(averaged[k], plain[k]) for k in plain if plain[k].is_floating_point())

    parted = tmp_path / "parted"
    fit(tiny_fit(tiny_dataset, parted, **common), progress=False, stop_after=6)
    fit(tiny_fit(tiny_dataset, parted, **common), resume=True, progress=False)
    resumed = load_file(resolve_checkpoint(parted) / "model.safetensors")
    assert all(torch.equal(resumed[k], averaged[k]) for k in averaged)


def test_a_forked_run_starts_from_the_other_runs_weights(tiny_dataset, tmp_path):
    warmup = fit(tiny_fit(tiny_dataset, tmp_path / "warmup", steps=6, save_every=6), progress=False)
    source = load_file(resolve_checkpoint(warmup) / "model.safetensors")
    # lr 0: the forked run's weights are the warm-up's, untouched (a fresh init would differ)
    forked = fit(
        tiny_fit(tiny_dataset, tmp_path / "forked", steps=2, lr=1e-12, init_from=str(warmup), seed=5),
        progress=False,
    )
    after = load_file(resolve_checkpoint(forked) / "model.safetensors")
    assert all(torch.allclose(after[k], source[k], atol=1e-6) for k in source)
    config = json.loads((forked / "config.json").read_text())
    assert config["init_from"] == str(resolve_checkpoint(warmup).absolute())
    # another architecture is refused in one line, naming the flag
    with pytest.raises(RunError, match=r"weights do not fit this run's policy \(--init-from"):
        fit(
            tiny_fit(tiny_dataset, tmp_path / "other", steps=2, init_from=str(warmup), policy={"dim": 16}),
            progress=False,
        )
    with pytest.raises(RunError, match="neither a run directory"):
        fit(tiny_fit(tiny_dataset, tmp_path / "none", steps=2, init_from=str(tmp_path)), progress=False)
    assert not (tmp_path / "none").exists()  # refused before anything is written


def test_rotated_scenes_give_each_training_seed_its_own_block(tiny_dataset, tmp_path):
    from gaze_train.errors import ConfigError
    from gaze_train.evaluation.episodes import episode_jobs
    from gaze_train.evaluation.settings import EvalSettings

    seeds = {}
    for s in (0, 3):
        run = tmp_path / f"run-s{s}"
        run.mkdir()
        tiny_fit(tiny_dataset, run, seed=s).save(run / "config.json")
        settings = EvalSettings(
            suite="libero_spatial:0", checkpoint=str(run), episodes_per_task=4, rotate=True
        )
        seeds[s] = [j.seed for j in episode_jobs(settings.checked())]
    assert seeds == {0: [0, 1, 2, 3], 3: [12, 13, 14, 15]}
    plain = EvalSettings(suite="libero_spatial:0", checkpoint=str(tmp_path / "run-s3"), episodes_per_task=4)
    assert [j.seed for j in episode_jobs(plain.checked())] == [0, 1, 2, 3]
    with pytest.raises(ConfigError, match="--rotate"):
        episode_jobs(EvalSettings(suite="robosuite:lift", policy="scripted", rotate=True).checked())
