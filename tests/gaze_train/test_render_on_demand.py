"""Render on demand (issue 34): `eval` renders only the frames a policy reads, with the same episodes as
rendering every step.

The scenes are real robosuite and LIBERO ones; the policies are tiny ones trained on the session's
recordings (conftest). Actions are compared bit for bit, episode by episode, and the frames the policy
read are compared with the every-step run's, so a stale or wrongly skipped frame fails.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from gaze_train.evaluation import rollout
from gaze_train.evaluation.results import EpisodeJob
from gaze_train.evaluation.rollout import Worker
from gaze_train.evaluation.settings import EvalSettings, scene_defaults
from gaze_train.sim.env import SceneSettings, SimEnv
from tests.support.rendering import needs_gl
from tests.support.train import tiny_fit, train_cli

pytestmark = needs_gl

AGENT, WRIST = "observation.images.image", "observation.images.wrist_image"
CHUNK = {"chunk": 8, "n_action_steps": 4}  # configs/libero.json's: 4 executed actions per chunk


def moves(steps: int, seed: int = 0) -> np.ndarray:
    """Random arm motions with the gripper closing half way, so every frame differs from the last."""
    a = np.random.default_rng(seed).uniform(-1, 1, (steps, 7))
    a[:, -1] = np.where(np.arange(steps) < steps // 2, -1.0, 1.0)
    return a


def test_skipped_frames_change_nothing_and_rendered_ones_are_the_scenes_own():
    """robosuite `pick`: the same actions stepped rendering every frame and every fourth. The state, the
    objects, the success check and the calibration are bit-identical on every step; the frames rendered
    on demand are bit-identical to the every-step run's; a skipped step's observation has no images."""
    from gaze_train.sim.robosuite_env import RobosuiteEnv

    env = RobosuiteEnv(SceneSettings("pick", size=48))
    try:
        actions = moves(12)
        runs = []
        for pattern in ("every", "fourth"):
            obs = env.reset(3)
            seen = [obs]
            for t, a in enumerate(actions):
                obs = env.step(a, render=pattern == "every" or t % 4 == 3)
                seen.append(obs | {"success": env.success(), "calib": env.calibration(WRIST)})
            runs.append(seen)
        every, fourth = runs
        for t, (a, b) in enumerate(zip(every, fourth, strict=True)):
            for key in ("state", "eef_pos", "objects"):
                assert np.array_equal(a[key], b[key]), (t, key)
            if t:
                assert a["success"] == b["success"]
                assert all(np.array_equal(x, y) for x, y in zip(a["calib"], b["calib"], strict=True))
            assert (AGENT in b) == (t == 0 or t % 4 == 0), t  # images only where asked for
            if AGENT in b:
                assert np.array_equal(a[AGENT], b[AGENT]) and np.array_equal(a[WRIST], b[WRIST]), t
        # The comparison can see a stale frame: consecutive frames of the moving arm differ.
        assert all(not np.array_equal(every[t][WRIST], every[t + 1][WRIST]) for t in range(len(actions)))
    finally:
        env.close()


# --- a tiny trained policy evaluated both ways, in this process, so actions and frames can be compared


def traced(worker: Worker, job: EpisodeJob) -> dict:
    """One episode of `worker`, with every action the scene received, which steps rendered and the frames
    the policy read (its camera images whenever its queue was empty)."""
    trace: dict = {"actions": [], "rendered": [], "read": []}
    policy, env = worker.policy, worker.env(job.task)
    assert policy is not None
    select, step = policy.select_action, env.step

    def select_action(observation: dict) -> np.ndarray:
        if rollout.reads_next_observation(policy):
            trace["read"].append([observation[k].copy() for k in policy.cfg.cameras])
        return select(observation)

    def env_step(action: np.ndarray, render: bool = True) -> dict:
        trace["actions"].append(np.asarray(action).copy())
        trace["rendered"].append(render)
        return step(action, render)

    policy.select_action, env.step = select_action, env_step  # type: ignore[method-assign]
    # SmolVLA samples its flow's noise from torch's generator: both runs start from the same state
    import torch

    torch.manual_seed(0)
    try:
        trace["result"] = worker.run(job)
    finally:
        del policy.select_action, env.step  # the instance attributes: the methods again
    return trace


def run_both_ways(worker: Worker, jobs: list[EpisodeJob]) -> list[tuple[dict, dict]]:
    """Each job run by `worker` rendering every step, then on demand."""
    out = []
    for job in jobs:
        worker.s.render_every_step = True
        every = traced(worker, job)
        worker.s.render_every_step = False
        out.append((every, traced(worker, job)))
    return out


def both_ways(settings: EvalSettings, jobs: list[EpisodeJob]) -> list[tuple[dict, dict]]:
    """Each job run rendering every step, then on demand, by one worker (the same scenes)."""
    worker = Worker(scene_defaults(settings))
    try:
        return run_both_ways(worker, jobs)
    finally:
        worker.close()


def assert_same_episodes(pairs: list[tuple[dict, dict]], n_action_steps: int) -> None:
    for every, demand in pairs:
        assert every["result"] == demand["result"]  # steps, success, instruction, seed
        steps = every["result"].steps
        assert len(every["actions"]) == len(demand["actions"]) == steps
        for t, (a, b) in enumerate(zip(every["actions"], demand["actions"], strict=True)):
            assert a.tobytes() == b.tobytes(), f"step {t}: actions differ"
        # the policy read the same frames, bit for bit, once per chunk
        assert len(every["read"]) == len(demand["read"]) == -(-steps // n_action_steps)
        for a, b in zip(every["read"], demand["read"], strict=True):
            assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert all(every["rendered"])
        # on demand: exactly the steps whose observation the policy reads next, never the last one
        reads = [(t + 1) % n_action_steps == 0 and t + 1 < steps for t in range(steps)]
        assert demand["rendered"] == reads


@pytest.fixture(scope="module")
def pick_run(pick_recording, tmp_path_factory):
    """A 6-step lean policy on the two recorded `pick` episodes, 4 actions executed per chunk."""
    from gaze_train.trainer import fit

    out = tmp_path_factory.mktemp("pick-run")
    return fit(
        tiny_fit(pick_recording, out / "run", steps=6, log_every=3, val_episodes=0, policy=CHUNK),
        progress=False,
    )


def pick_settings(run, **changes) -> EvalSettings:
    base = dict(suite="robosuite:pick", checkpoint=str(run), tasks=["pick:red", "pick:green"], max_steps=14)
    return EvalSettings(**{**base, **changes})


@pytest.mark.slow
def test_pick_policy_gives_the_same_episodes_on_demand_as_every_step(pick_run):
    jobs = [EpisodeJob("pick:red", 100000, False), EpisodeJob("pick:green", 100001, False)]
    pairs = both_ways(pick_settings(pick_run), jobs)
    assert_same_episodes(pairs, CHUNK["n_action_steps"])


@pytest.mark.slow
def test_a_wrong_skip_is_caught_not_hidden(pick_run, monkeypatch):
    """Two ways rendering on demand could go wrong. Asking one step late: the policy's read step was
    not rendered, and the episode stops with an error instead of acting on it. A scene that handed out
    its last rendered frame on the steps it skipped (a stale frame, what a frame cache would do) gives
    other actions than rendering every step, which `assert_same_episodes` sees."""
    from gaze_train.errors import RunError

    job = EpisodeJob("pick:red", 100000, False)
    worker = Worker(scene_defaults(pick_settings(pick_run)))
    actor = Worker._actor

    def late(self: Worker, *args):  # asks whether the policy reads one step before it does
        act, _ = actor(self, *args)
        return act, lambda: len(self.policy._queue) == 1

    try:
        monkeypatch.setattr(Worker, "_actor", late)
        with pytest.raises(RunError, match="were not rendered"):
            worker.run(job)

        observation, last = SimEnv.observation, {}

        def stale(env: SimEnv) -> dict:  # keeps the last frames and hands them out when none are fresh
            out = observation(env)
            last.update({k: out[k] for k in env.cameras if k in out})
            return last | out

        monkeypatch.setattr(SimEnv, "observation", stale)
        worker.s.render_every_step = True
        every = traced(worker, job)
        worker.s.render_every_step = False
        wrong = traced(worker, job)
        with pytest.raises(AssertionError, match="actions differ"):
            assert_same_episodes([(every, wrong)], CHUNK["n_action_steps"])
    finally:
        worker.close()


@pytest.mark.slow
def test_render_every_step_flag_writes_the_same_result(pick_run, tmp_path):
    """`gaze-train eval --render-every-step` and the default give the same result file, but for the
    setting itself."""
    args = ["eval", pick_run, "--suite", "robosuite:pick:red", "--episodes-per-task", 1, "--max-steps", 9]
    args += ["--no-progress"]
    train_cli(*args, "--render-every-step", "--output", tmp_path / "every")
    train_cli(*args, "--output", tmp_path / "demand")
    name = "eval-robosuite-pick-red-standard.json"
    every, demand = (json.loads((tmp_path / d / name).read_text()) for d in ("every", "demand"))
    assert every["settings"].pop("render_every_step") is True
    assert demand["settings"].pop("render_every_step") is False
    for d in (every, demand):
        d.pop("created", None)
    assert every == demand


@pytest.mark.slow
def test_smolvla_through_eval_gives_the_same_episodes_on_demand(pick_recording, tmp_path):
    """lerobot's SmolVLA (a tiny random SmolVLM, two training steps) keeps its own action queue: it too
    is rendered only when it reads, with the same actions."""
    pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
    from gaze_train.trainer import fit
    from tests.support.tiny_vlm import write_tiny_smolvlm

    vlm = write_tiny_smolvlm(tmp_path / "vlm", ["pick up the red cube", "pick up the green cube"])
    policy = {"backbone": "smolvla", "vlm": str(vlm), "chunk": 4, "n_action_steps": 2}
    base = dict(steps=2, batch_size=2, log_every=1, eval_every=2, save_every=2, val_episodes=0, lr=1e-3)
    run = fit(tiny_fit(pick_recording, tmp_path / "run", policy=policy, **base), progress=False)
    pairs = both_ways(pick_settings(run, tasks=["pick:red"], max_steps=7), [EpisodeJob("pick:red", 7, False)])
    assert_same_episodes(pairs, 2)


@pytest.fixture(scope="module")
def libero_run(libero_recording, tmp_path_factory):
    """A 4-step lean policy on the session's LIBERO-Spatial task-1 demonstration (64 px, fast)."""
    from gaze_train.trainer import fit

    out = tmp_path_factory.mktemp("libero-run") / "run"
    cfg = tiny_fit(libero_recording, out, steps=4, log_every=2, val_episodes=0, policy=CHUNK)
    return fit(cfg, progress=False)


@pytest.mark.slow
def test_libero_policy_gives_the_same_episodes_on_demand_as_every_step(libero_run):
    """LIBERO-Spatial task 1 from two benchmark init states: the same actions, steps and successes, and
    the reset's first frame (only the last of its 12 camera samples is rendered now) is the one that
    rendering every sample gives."""
    from gaze_train.sim.libero_env import LiberoEnv

    settings = EvalSettings(
        suite="libero_spatial:1", checkpoint=str(libero_run), tasks=["libero_spatial:1"], max_steps=10
    )
    jobs = [EpisodeJob("libero_spatial:1", 0, False), EpisodeJob("libero_spatial:1", 1, False)]
    worker = Worker(scene_defaults(settings))
    try:
        env = worker.env("libero_spatial:1")
        assert isinstance(env, LiberoEnv) and env.quality == "fast"
        env._drawing = lambda on: SimEnv._drawing(env, True)  # type: ignore[method-assign]
        always = env.reset(1)
        del env._drawing
        now = env.reset(1)
        for key in (AGENT, WRIST, "state", "objects"):
            assert np.array_equal(always[key], now[key]), key
        out = run_both_ways(worker, jobs)
    finally:
        worker.close()
    assert_same_episodes(out, CHUNK["n_action_steps"])
