"""gaze-train eval / overlap --figures / report: the harness reaches known success with scripted and
replayed policies, protocols change exactly what they should, and a trained run goes through the loop."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from gaze_train.cli import app as train_app
from gaze_train.evaluation.markdown import markdown_table
from gaze_train.evaluation.protocols import LIGHT_SCALE, paraphrase, perturb_observation, resolve_view
from gaze_train.evaluation.results import EpisodeResult
from gaze_train.evaluation.settings import EvalSettings
from gaze_train.evaluation.stats import summarise, wilson
from gaze_train.sim.env import DEFAULT_CAMERAS
from gaze_train.trainer import fit
from tests.support.prep import cli
from tests.support.train import tiny_fit

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"


def train_cli(*args, expect: int = 0):
    result = CliRunner().invoke(train_app, [str(a) for a in args])
    assert result.exit_code == expect, f"{result.stdout}\n{result.stderr}"
    return result


def last_rate(result) -> str:
    return result.stdout.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def picked(pick_recording, tmp_path_factory):
    """Two scripted `pick` episodes at 64 px (seed 0: red cube, seed 1: green cube), kinematic gaze."""
    out = shutil.copytree(pick_recording, tmp_path_factory.mktemp("sim") / "pick")
    cli(
        "annotate",
        out,
        "--source",
        "kinematic",
        "-o",
        "objects=observation.object_pos",
        "--patch-grid",
        "4",
        "--no-progress",
    )
    return out


@pytest.mark.slow
def test_pick_language_decides_the_cube(picked):
    meta = json.loads((picked / "meta" / "sim.json").read_text())
    assert [e["instruction"] for e in meta["episodes"]] == ["pick up the red cube", "pick up the green cube"]


def test_scripted_and_replay_policies_reach_their_known_success(picked, tmp_path):
    result = train_cli(
        "eval",
        "--policy",
        "scripted",
        "--suite",
        "robosuite:lift,pick:red,pick:green",
        "--episodes-per-task",
        2,
        "--output",
        tmp_path / "scripted",
        "--no-progress",
    )
    assert last_rate(result) == "success rate: 100.0% (6/6)"
    saved = json.loads(
        (tmp_path / "scripted" / "eval-robosuite-lift-pick-red-pick-green-standard.json").read_text()
    )
    assert saved["tasks"]["pick:green"]["instruction"] == "pick up the green cube"
    assert saved["tasks"]["lift"]["ci95"][0] > 0.3  # 2/2 successes: Wilson interval [0.34, 1]
    result = train_cli(
        "eval", "--policy", "replay", "--dataset", picked, "--output", tmp_path / "replay", "--no-progress"
    )
    assert last_rate(result) == "success rate: 100.0% (2/2)"


def test_scripted_libero_spatial_init_state(tmp_path):
    """LIBERO-Spatial task 0 from the benchmark's init state 0, a state the expert is known to solve."""
    result = train_cli(
        "eval",
        "--policy",
        "scripted",
        "--suite",
        "libero_spatial:0",
        "--episodes-per-task",
        1,
        "--output",
        tmp_path,
        "--no-progress",
    )
    assert last_rate(result) == "success rate: 100.0% (1/1)"


def test_paraphrase_table_applies():
    table = {"pick up": ["grab", "retrieve"], "pick": ["take"], "put": ["place"], "place": ["set"]}
    outs = {paraphrase("pick up the red cube", seed, table) for seed in range(20)}
    assert outs == {"grab the red cube", "retrieve the red cube"}  # "pick up" wins over "pick"
    # substitutes are never substituted again ("put" -> "place" stays "place")
    assert paraphrase("put the milk in its bin", 0, table) == "place the milk in its bin"
    # the shipped table covers the instructions of the built-in scenes, and keeps their length similar
    for text in [
        "pick up the red cube",
        "put the can in its bin",
        "stack the red cube on the green cube",
        "pick up the black bowl between the plate and the ramekin and place it on the plate",
    ]:
        new = paraphrase(text, 3)
        assert new != text and abs(len(new.split()) - len(text.split())) <= 2, new


def test_missing_view_blanks_exactly_one_camera_and_perturbations():
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    assert resolve_view("robot0_eye_in_hand", DEFAULT_CAMERAS) == WRIST
    assert resolve_view(AGENT, DEFAULT_CAMERAS) == AGENT
    with pytest.raises(Exception, match="cameras are"):
        resolve_view("frontview", DEFAULT_CAMERAS)
    env = RobosuiteEnv(SceneSettings("lift", size=64))
    obs = env.reset(0)
    before = {k: obs[k].copy() for k in (AGENT, WRIST)}
    cams = [AGENT, WRIST]
    rng = np.random.default_rng(0)
    seen = perturb_observation(obs, EvalSettings(missing_view=WRIST), cams, rng)
    assert not seen[WRIST].any() and np.array_equal(seen[AGENT], obs[AGENT])
    assert all(np.array_equal(obs[k], before[k]) for k in cams)  # the scene's own observation is untouched
    noisy = perturb_observation(obs, EvalSettings(perturb="noise"), cams, rng)
    diff = noisy[AGENT].astype(float) - obs[AGENT]
    assert 8 < diff.std() < 16  # 5 % of 255, a little less where clipping at 0 / 255 bites
    dim = env.scale_lights(LIGHT_SCALE)
    assert dim[AGENT].mean() < 0.8 * obs[AGENT].mean()
    env.close()


def test_wilson_interval_and_markdown_table():
    lo, hi = wilson(0, 5)
    assert lo == 0.0 and 0.4 < hi < 0.45
    lo, hi = wilson(5, 5)
    assert 0.55 < lo < 0.6 and hi == 1.0
    run = summarise(
        [
            EpisodeResult("a", 0, False, "do a", success=True, steps=40),
            EpisodeResult("a", 1, False, "do a", success=False, steps=150),
        ]
    )
    lo, hi = wilson(1, 2)
    assert run.tasks["a"].ci95 == (lo, hi) and run.overall.mean_steps == 95
    table = markdown_table({"base": run, "gaze": run})
    cell = f"50 % (1/2) [{100 * lo:.0f}-{100 * hi:.0f} %], 95 steps"
    assert "| task | base | gaze |" in table and f"| a (do a) | {cell} | {cell} |" in table
    assert f"| **all** | **{cell[:4]}**{cell[4:]} |" in table


# --- a trained run through eval, overlap --figures and report: one behaviour per test, on two 6-step runs
# of the picked dataset (baseline lambda 0, gaze lambda 1) built once for the module.

PICK_SUITE = "robosuite:pick:red,pick:green"
MISSING_WRIST = ["--missing-view", "robot0_eye_in_hand"]


@pytest.fixture(scope="module")
def trained(picked, tmp_path_factory) -> dict:
    """{"baseline": run, "gaze": run, "videos": dir}, both runs evaluated on PICK_SUITE without the wrist
    camera with the same step limit, so that report pairs them (the gaze run with 2 workers and videos)
    and measured by `overlap` on all episodes at k = 2."""
    root = tmp_path_factory.mktemp("trained")
    gaze = picked / "gaze" / "kinematic"
    runs = {}
    for name, lam in (("baseline", 0.0), ("gaze", 1.0)):
        cfg = tiny_fit(picked, root / name, str(gaze), lambda_=lam, steps=6, log_every=2, eval_every=3)
        runs[name] = fit(cfg, progress=False)
    videos = root / "videos"
    runs["gaze_stdout"] = train_cli(
        "eval", runs["gaze"], "--suite", PICK_SUITE, "--episodes-per-task", 1, "--workers", 2,
        "--max-steps", 6, *MISSING_WRIST, "--video-dir", videos, "--no-progress",
    ).stdout  # fmt: skip
    train_cli(
        "eval", runs["baseline"], "--suite", PICK_SUITE, "--episodes-per-task", 1, "--max-steps", 6,
        *MISSING_WRIST, "--no-progress",
    )  # fmt: skip
    for name in ("baseline", "gaze"):
        train_cli("overlap", runs[name], "--dataset", picked, "--gaze", gaze, "--episodes", "all", "--k", 2)
    return {**runs, "videos": videos}


@pytest.mark.slow
def test_eval_of_a_trained_run_writes_its_result_and_checks_the_split(trained):
    name = "eval-robosuite-pick-red-pick-green-missing-wrist_image.json"
    saved = json.loads((trained["gaze"] / "eval" / name).read_text())
    assert saved["overall"]["episodes"] == 2
    assert trained["gaze_stdout"].strip().splitlines()[-1].startswith("success rate:")
    assert saved["split"]["checked"] and saved["split"]["overlapping_episodes"] == 0


@pytest.mark.slow
def test_eval_writes_one_video_per_episode(trained):
    names = sorted(p.name for p in trained["videos"].iterdir())
    assert names == ["pick-green-seed100000.mp4", "pick-red-seed100000.mp4"]


@pytest.mark.slow
def test_a_training_scene_is_refused_and_marked_when_allowed(trained, tmp_path):
    """Seed 1 is a training scene (the recorded green-cube episode)."""
    args = ["eval", trained["gaze"], "--suite", "pick:red", "--seed", 1, "--episodes-per-task", 1]
    args += ["--max-steps", 2, "--output", tmp_path / "overlap", "--no-progress"]
    refused = train_cli(*args, expect=2)
    assert "1 of 1 evaluation scenes are scenes the policy was trained on (pick:red seed 1" in (
        refused.stdout + refused.stderr
    )
    assert not (tmp_path / "overlap").exists()
    train_cli(*args, "--allow-overlap")
    marked = (tmp_path / "overlap" / "eval-pick-red-standard.md").read_text()
    assert "1 of 1 episodes ran in scenes the policy was trained on" in marked


@pytest.mark.slow
def test_overlap_figures_draw_the_per_camera_plot_and_the_asked_frames(trained, picked, tmp_path):
    figures = tmp_path / "figures"
    train_cli(
        "overlap", trained["gaze"], "--dataset", picked, "--gaze", picked / "gaze" / "kinematic",
        "--episodes", "all", "--k", 2, "--figures", figures, "--baseline", trained["baseline"], "--frames", 2,
    )  # fmt: skip
    assert (figures / "overlap-per-camera.png").is_file() and len(list(figures.glob("frame-*.png"))) == 2


@pytest.mark.slow
def test_report_joins_the_runs_evals_and_overlaps(trained, tmp_path):
    out = tmp_path / "report"
    train_cli("report", trained["baseline"], trained["gaze"], "--out", out)
    text = (out / "report.md").read_text()
    assert "| task | baseline | gaze |" in text
    assert "## Success per task: robosuite:pick:red,pick:green, missing-wrist_image" in text
    assert "kinematic, lambda 1.0" in text and "(k=2, chance 0.125)" in text
    assert {p.name for p in out.glob("*.png")} == {
        "curves.png",
        "overlap.png",
        "success-robosuite-pick-red-pick-green-missing-wrist_image.png",
    }


def test_interrupted_eval_resumes_to_the_same_result_file(tmp_path):
    """Episodes finished before an interruption are kept from the journal; the others run; the result
    file is byte-identical to an uninterrupted run's, and the journal is gone."""
    args = ["eval", "--policy", "scripted", "--suite", "robosuite:lift,stack", "--episodes-per-task", 2]
    args += ["--max-steps", 40, "--no-progress"]
    name = "eval-robosuite-lift-stack-standard.json"
    first = train_cli(*args, "--output", tmp_path / "whole")
    whole = (tmp_path / "whole" / name).read_text()
    out = tmp_path / "cut"
    train_cli(*args, "--output", out, "--stop-after", 3, expect=130)
    journal = out / "eval-robosuite-lift-stack-standard.partial.jsonl"
    kept = [json.loads(line) for line in journal.read_text().splitlines()[1:]]
    assert [(r["task"], r["seed"]) for r in kept] == [("lift", 100000), ("lift", 100001), ("stack", 100000)]
    assert not (out / name).exists()
    # other settings refuse the journal instead of mixing episodes
    other = train_cli(*args[:-3], "--max-steps", 30, "--no-progress", "--output", out, "--resume", expect=2)
    assert "other settings" in other.stdout + other.stderr
    resumed = train_cli(*args, "--output", out, "--resume")
    assert last_rate(resumed) == last_rate(first)
    assert (out / name).read_text().replace(str(out), "") == whole.replace(str(tmp_path / "whole"), "")
    assert not journal.exists()


def test_scheduler_keeps_workers_on_their_tasks():
    from gaze_train.sim.pool import TaskScheduler

    jobs = [{"task": t, "seed": k} for t in ("a", "b", "c") for k in range(3)]
    sched = TaskScheduler(jobs)
    got = {0: [sched.next(0)], 1: [sched.next(1)]}
    assert got[0][0]["task"] == "a" and got[1][0]["task"] == "b"  # a free worker takes an untouched task
    for _ in range(2):
        got[0].append(sched.next(0))
    assert [j["task"] for j in got[0]] == ["a", "a", "a"]
    assert sched.next(0)["task"] == "c"  # its task is done: the task with most jobs left per worker
    rest = [sched.next(1) for _ in range(2)] + [sched.next(0) for _ in range(3)]
    assert [j["task"] if j else None for j in rest] == ["b", "b", "c", "c", None]


def test_pool_workers_write_their_output_to_the_log_not_the_terminal(tmp_path, capfd):
    from gaze_train.sim.pool import ScenePool
    from tests.support.pool import ChattyWorker

    log = tmp_path / "eval.log"
    jobs = [{"task": "a", "seed": k} for k in range(3)]
    with ScenePool(ChattyWorker, ("w",), 2, log) as pool:
        got = sorted(r["seed"] for _, r in pool.results(jobs))
    assert got == [0, 1, 2]
    out, err = capfd.readouterr()
    assert "banner" not in out + err and "warning" not in out + err and "job " not in out
    text = log.read_text()
    assert text.count("w: banner on stdout") == 2 and text.count("w: warning on stderr") == 2
    assert all(f"job {k}" in text for k in range(3))


def test_pool_workers_exit_when_their_parent_is_killed():
    """A parent killed by a signal runs no exit handlers; its workers must not live on mid-job."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen(
        [sys.executable, "-m", "tests.support.pool"], cwd=root, stdout=subprocess.PIPE, text=True
    )
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)

        def alive(pid: int) -> bool:  # a worker that exited may linger as a zombie until reaped
            try:
                return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
            except FileNotFoundError:
                return False

        deadline = time.monotonic() + 60  # each job would sleep 600 s
        while any(alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not any(alive(p) for p in pids), "pool workers outlived their killed parent"
    finally:
        parent.kill()


def test_libero_spatial_report_row_labels_the_papers_numbers():
    from gaze_train.config import FitConfig
    from gaze_train.report import paper_reference

    runs = {
        "baseline": FitConfig(gaze="kin", lambda_=0.0),
        "gaze": FitConfig(gaze="data/gaze/kinematic", lambda_=0.1),
        "uniform": FitConfig(gaze="uniform", lambda_=0.1),
    }
    text = paper_reference(runs)
    assert "| reference | baseline | gaze | uniform |" in text
    assert (
        "| the paper's Table 8 (other policy, data and budget) | 85.9 % (no gaze) | 95.5 % (gaze) | " in text
    )
    assert "57.1 % (uniform) |" in text
