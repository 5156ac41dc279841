"""Evaluation step time with cameras rendered on every step (what `eval --render-every-step` does) against
rendering only the frames the policy reads (the default), and against physics alone, in one run on the
same episodes.

    python bench/render_on_demand.py [--scenes libero-fast,libero-full,pick-fast] [--steps 40] [--episodes 2]

Each scene is built once (two cameras at `--size` px) with the lean policy of `configs/libero.json` (random
weights: 8 actions predicted, 4 executed per chunk). Per episode (seed 0, 1, ...) it runs, in turn:
every step rendered; on demand (a step renders only when the policy's queue is empty after it, i.e. when
the next observation is read); physics only (the every-step run's actions replayed with no camera
rendered). The three runs step the same actions: on demand has to reproduce the every-step run's actions
bit for bit, which is checked. Seconds per step include the policy (its time is printed on its own);
render = every-step step time minus physics-only step time. The every-step run resets as before on-demand
rendering (LIBERO's reset sampled the cameras 12 times and the episode read the last), the others as
now. The last line puts the reset and the steps together for an episode of the benchmark's own length
(the suite's limit for LIBERO, 280 steps for LIBERO-Spatial; 300 for robosuite): reset + length x
seconds per step, as measured here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()

SCENES = {  # name -> (task, render quality)
    "libero-fast": ("libero_spatial:0", "fast"),
    "libero-full": ("libero_spatial:0", "full"),
    "pick-fast": ("pick", "fast"),
    "pick-full": ("pick", "full"),
}


def lean_policy(instruction: str):
    """The lean policy of configs/libero.json at random weights, for the scene's two cameras."""
    import torch

    from gaze_train.backbones.lean import build_policy
    from gaze_train.config import PolicyConfig
    from gaze_train.model.language import build_vocab
    from gaze_train.sim.env import DEFAULT_CAMERAS

    torch.manual_seed(0)
    spec = json.loads((ROOT / "configs" / "libero.json").read_text())["policy"]
    cfg = PolicyConfig(**spec, cameras=list(DEFAULT_CAMERAS), state_dim=8, action_dim=7)
    cfg.vocab = build_vocab([instruction])
    return build_policy(cfg).eval()


def episode(env, policy, seed: int, mode: str, replay: list[np.ndarray] | None = None) -> dict:
    """One episode of `mode` (every, demand, physics); seconds in the steps and in the policy."""
    from gaze_train.evaluation.rollout import reads_next_observation

    start = time.perf_counter()
    if mode == "every":  # today's every-step rendering: the reset's discarded samples rendered too
        with drawing_always(env):
            obs = env.reset(seed)
    else:
        obs = env.reset(seed)
    reset_s = time.perf_counter() - start
    policy.reset()
    actions, step_s, policy_s = [], 0.0, 0.0
    task = env.instruction
    for t in range(env.max_steps):
        if replay is not None:
            action = replay[t]
        else:
            start = time.perf_counter()
            observation = {k: obs[k] for k in policy.cfg.cameras if k in obs}
            observation |= {"observation.state": obs["state"], "task": task}
            action = np.clip(policy.select_action(observation), -1.0, 1.0)
            policy_s += time.perf_counter() - start
        actions.append(action)
        last = t + 1 >= env.max_steps
        render = mode == "every" or (mode == "demand" and reads_next_observation(policy) and not last)
        start = time.perf_counter()
        obs = env.step(action, render=render)
        step_s += time.perf_counter() - start
    return {"actions": actions, "step": step_s, "policy": policy_s, "reset": reset_s}


@contextmanager
def drawing_always(env) -> Iterator[None]:
    """The scene's reset as it was before on-demand rendering: every sampled camera frame rendered."""
    from gaze_train.sim.env import SimEnv

    env._drawing = lambda on: SimEnv._drawing(env, True)
    try:
        yield
    finally:
        del env._drawing


def default_steps(task: str) -> int:
    """The episode limit `eval` uses for `task` (the suite's for LIBERO, 300 for robosuite scenes)."""
    from gaze_train.sim.robosuite_env import MAX_STEPS
    from gaze_train.sim.tasks import TaskName

    suite = TaskName.parse(task).libero
    return MAX_STEPS if suite is None else suite.max_steps


def bench(name: str, size: int, steps: int, episodes: int) -> None:
    from gaze_train.sim.env import SceneSettings
    from gaze_train.sim.scenes import make_env

    task, quality = SCENES[name]
    env = make_env(SceneSettings(task, size=size, max_steps=steps, quality=quality))
    policy = lean_policy(env.instruction)
    try:
        episode(env, policy, 99, "demand")  # renderer, caches and torch warm
        total = {m: {"step": 0.0, "policy": 0.0, "reset": 0.0} for m in ("every", "demand", "physics")}
        identical = True
        for seed in range(episodes):
            every = episode(env, policy, seed, "every")
            demand = episode(env, policy, seed, "demand")
            physics = episode(env, policy, seed, "physics", replay=every["actions"])
            identical &= all(
                a.tobytes() == b.tobytes() for a, b in zip(every["actions"], demand["actions"], strict=True)
            )
            for mode, run in (("every", every), ("demand", demand), ("physics", physics)):
                for part in ("step", "policy", "reset"):
                    total[mode][part] += run[part]
        n = steps * episodes
        per = {m: (t["step"] + t["policy"]) / n for m, t in total.items()}
        physics_s = total["physics"]["step"] / n
        render_s = total["every"]["step"] / n - physics_s
        policy_s = total["every"]["policy"] / n
        chunk = policy.cfg.n_action_steps
        resets = {m: t["reset"] / episodes for m, t in total.items()}
        full_length = default_steps(task)
    finally:
        env.close()
    print(f"\n{name}: {task}, {quality} rendering, 2 cameras at {size} px, {episodes} x {steps} steps")
    print(f"  physics only          {per['physics']:.4f} s/step")
    print(f"  every step rendered   {per['every']:.4f} s/step (policy included)")
    print(f"  on demand             {per['demand']:.4f} s/step (policy included)")
    ratio, vs_physics = per["demand"] / per["every"], per["demand"] / per["physics"]
    print(f"  on demand / every step  {ratio:.3f}  (target <= 0.45)")
    print(f"  on demand / physics     {vs_physics:.2f}x (target <= 1.8x)")
    print(
        f"  split of a step: physics {physics_s:.4f} s, render {render_s:.4f} s (every step), policy "
        f"{policy_s:.4f} s a step ({policy_s * chunk:.4f} s a chunk of {chunk})"
    )
    print(f"  bit-identical actions on demand and every step: {'yes' if identical else 'NO'}")
    print(
        f"  reset: {resets['every']:.3f} s rendering every sampled frame, {resets['demand']:.3f} s on demand, "
        f"{resets['physics']:.3f} s physics only"
    )
    # An evaluation episode of the benchmark's length: its reset plus that many steps at these rates.
    episode_s = {m: resets[m] + full_length * per[m] for m in per}
    print(
        f"  a {full_length}-step episode, reset included: physics {episode_s['physics']:.1f} s, every step "
        f"{episode_s['every']:.1f} s, on demand {episode_s['demand']:.1f} s: on demand / every step "
        f"{episode_s['demand'] / episode_s['every']:.3f}, / physics "
        f"{episode_s['demand'] / episode_s['physics']:.2f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenes", default="libero-fast,libero-full,pick-fast")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (eval takes one per core; 1 on a shared machine)",
    )
    args = parser.parse_args()
    import os

    import torch

    from gaze_train.sim.quiet import silence_library_bars

    silence_library_bars()
    torch.set_num_threads(args.threads)
    gl = os.environ.get("MUJOCO_GL", "egl")
    print(f"{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}, MUJOCO_GL={gl}")
    for name in args.scenes.split(","):
        bench(name, args.size, args.steps, args.episodes)


if __name__ == "__main__":
    main()
