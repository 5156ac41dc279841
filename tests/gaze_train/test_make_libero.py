"""`make libero-gpu`: the LIBERO loop with the gpu profile (`make libero LIBERO_PROFILE=gpu`). Its full size
needs a GPU machine; here the same target runs end to end at a CPU size (one task, the session's two
recorded demonstrations, two steps per arm, one benchmark init state, a few evaluation steps), and its
full-size commands, recording included, are checked as `make -n` prints them.

Slow: three trainings, overlaps and evaluations, each in its own process.
`-o install` keeps make from reinstalling the package under the running suite.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.support.rendering import needs_gl

ROOT = Path(__file__).resolve().parents[2]


def make(*args: str, dry: bool = False, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MAKEFLAGS": "", **(env or {})}
    command = ["make", "--no-print-directory", "-o", "install", *(["-n"] if dry else []), *args]
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, env=env, timeout=1800)


def test_libero_gpu_is_make_libero_with_the_gpu_profile():
    dry = make("libero-gpu", dry=True)
    assert dry.returncode == 0, dry.stderr
    assert "libero LIBERO_PROFILE=gpu" in dry.stdout


def test_the_cpu_protocol_trains_every_arm_per_seed_and_reports_them_together(tmp_path):
    dry = make("libero-cpu", dry=True)
    assert dry.returncode == 0, dry.stderr
    assert 'LIBERO_K=5 LIBERO_N=10 LIBERO_SEEDS="0 1"' in dry.stdout.replace("\\\n", "")
    dry = make("libero", "LIBERO_SEEDS=0 1", f"LIBERO_DATA={tmp_path}/data", dry=True)
    assert dry.returncode == 0, dry.stderr
    assert "for seed in 0 1; do s=-s$seed;" in dry.stdout and "--seed $seed" in dry.stdout
    arms = [f"runs/libero/{arm}-s{seed}" for seed in (0, 1) for arm in ("baseline", "gaze", "uniform")]
    (report,) = [line for line in dry.stdout.splitlines() if " report " in line]
    assert report.split(" report ")[1].startswith(" ".join(arms))


def test_the_gpu_profile_records_trains_and_evaluates_at_gpu_size(tmp_path):
    dry = make("libero", "LIBERO_PROFILE=gpu", f"LIBERO_DATA={tmp_path}/data", dry=True)
    assert dry.returncode == 0, dry.stderr
    record, *_ = [line for line in dry.stdout.splitlines() if "sim record" in line]
    assert "--task libero_spatial --episodes 20 --size 128" in record
    (follow,) = [line for line in dry.stdout.splitlines() if "--render-quality" in line]
    assert "--render-quality full --workers 16" in follow
    fits = [line for line in dry.stdout.splitlines() if " fit " in line]
    assert len(fits) == 3 and all(
        "--config configs/libero-gpu.json --steps 5000 --grid 16" in f for f in fits
    )
    evals = [line for line in dry.stdout.splitlines() if "--episodes-per-task" in line]
    assert evals and "--episodes-per-task 10" in evals[0]
    # 6 training seeds (sized from make libero-pilot), every run on the same episodes
    assert "for seed in 0 1 2 3 4 5; do s=-s$seed;" in dry.stdout
    assert (ROOT / "configs" / "libero-gpu.json").is_file()


def test_a_lerobot_vla_keeps_its_own_grid_under_the_gpu_profile(tmp_path):
    """SmolVLA's grid is 8 x 8 at any size (a 16 x 16 sidecar would be refused by its fit); Pi0's 16 x 16."""
    for policy, grid, geometry in (("smolvla", 8, "pad-bottomright"), ("pi0", 16, "pad-center")):
        dry = make(
            "libero", "LIBERO_PROFILE=gpu", f"POLICY={policy}", f"LIBERO_DATA={tmp_path}/data", dry=True
        )
        assert dry.returncode == 0, dry.stderr
        lines = dry.stdout.replace("\\\n", " ").splitlines()  # the recipe's continued lines joined
        (annotate,) = [line for line in lines if "gaze-prep annotate" in line]
        assert f"--for-policy {policy} --patch-grid {grid}" in annotate and "--geometry" not in annotate
        assert f"kinematic-{geometry}-{grid}" in annotate  # the sidecar's folder
        fits = dry.stdout.split("gaze-train fit ")[1:]  # the three arms share one shell loop
        assert len(fits) == 3 and all(f"--grid {grid} " in f and f"--policy {policy} " in f for f in fits)


@needs_gl
@pytest.mark.slow
@pytest.mark.e2e
def test_make_libero_gpu_runs_end_to_end_at_a_cpu_size(tmp_path):
    """Annotate, three fits, overlaps, paired evals and the report on two LIBERO demonstrations recorded
    from seed 1 (`make libero` would record from seed 0, whose scene the expert fails after all its steps;
    a data folder that exists is not recorded again, and the record command is the dry run's above)."""
    from typer.testing import CliRunner

    from gaze_train.cli import app
    from tests.support.datasets import record_libero_args

    data, runs = tmp_path / "data", tmp_path / "runs"
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path / "config"))
    recorded = CliRunner().invoke(app, [*record_libero_args(data, episodes=2), "--no-progress"])
    assert recorded.exit_code == 0, recorded.stdout + recorded.stderr
    small = [
        "LIBERO_TASKS=libero_spatial:1", "LIBERO_N=1", "LIBERO_GRID=8", "LIBERO_STEPS=2", "LIBERO_RENDER=fast",
        "LIBERO_SEEDS=0",
        "LIBERO_WORKERS=1", "LIBERO_EVAL_STEPS=3", "LIBERO_FIT_ARGS=--workers 0 --batch-size 8",
        f"LIBERO_DATA={data}", f"LIBERO_RUNS={runs}",
    ]  # fmt: skip
    # libero-gpu's own sub-make would reinstall (make does not pass -o on); the profile is the same call
    run = make("libero", "LIBERO_PROFILE=gpu", *small, env={"LIBERO_CONFIG_PATH": str(tmp_path / "config")})
    assert run.returncode == 0, (run.stdout + run.stderr)[-4000:]
    assert "sim record" not in run.stdout
    report = (runs / "report" / "report.md").read_text()
    assert "Checkpoints paired" in report
    for arm in ("baseline", "gaze", "uniform"):
        config = json.loads((runs / arm / "config.json").read_text())
        assert config["steps"] == 2 and config["policy"]["dim"] == 256  # configs/libero-gpu.json's policy
        (result,) = (runs / arm / "eval").glob("eval-*.json")
        episodes = json.loads(result.read_text())["episodes"]
        assert [(e["task"], e["seed"]) for e in episodes] == [("libero_spatial:1", 0)]


def test_the_pilot_trains_two_arms_per_seed_on_rotated_scenes(tmp_path):
    dry = make("libero-pilot", dry=True)
    assert dry.returncode == 0, dry.stderr
    assert (
        "libero-pilot-runs LIBERO_TASKS=libero_spatial:0,libero_spatial:1,libero_spatial:2 LIBERO_K=5"
        in dry.stdout
    )
    dry = make(
        "libero-pilot-runs", "PILOT_SEEDS=0 1 2", f"LIBERO_DATA={tmp_path}/data", "LIBERO_TASKS=libero_spatial:0",
        dry=True,
    )  # fmt: skip
    assert dry.returncode == 0, dry.stderr
    assert "for seed in 0 1 2; do for arm in baseline gaze;" in dry.stdout
    assert "--seed $seed" in dry.stdout and "--episodes-per-task 3 --rotate" in dry.stdout
    (report,) = [line for line in dry.stdout.splitlines() if " report " in line]
    runs = [f"runs/libero-pilot/{arm}-s{seed}" for seed in (0, 1, 2) for arm in ("baseline", "gaze")]
    assert report.split(" report ")[1].startswith(" ".join(runs))


def test_demo_seeds_trains_each_recipe_per_seed_and_reports_them_together():
    dry = make("demo-seeds", "DEMO_SEEDS=0 1", dry=True)
    assert dry.returncode == 0, dry.stderr
    assert "for seed in 0 1; do for arm in baseline gaze uniform;" in dry.stdout
    # a killed study resumes: a started fit continues, an evaluation keeps its finished episodes
    assert "--seed $seed --output $run $again" in dry.stdout and "--resume || exit 1" in dry.stdout
    assert "again=$([ -f $run/config.json ] && echo --resume || echo --overwrite)" in dry.stdout
    (report,) = [line for line in dry.stdout.splitlines() if " report " in line]
    runs = [f"runs/demo-seeds/{arm}-s{seed}" for seed in (0, 1) for arm in ("baseline", "gaze", "uniform")]
    assert report.split(" report ")[1].startswith(" ".join(runs))
