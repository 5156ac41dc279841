"""One evaluation process's worker: the policy (loaded once), a scene per task (built on first use), and
the episode loop, with a video of the first episodes of each task (attention overlaid)."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gaze_train.choices import EvalPolicy, Perturbation, RenderQuality
from gaze_train.errors import ConfigError, RunError
from gaze_train.evaluation.protocols import LIGHT_SCALE, paraphrase, perturb_observation
from gaze_train.evaluation.results import EpisodeJob, EpisodeResult
from gaze_train.evaluation.settings import DEFAULT_SIZE, EvalSettings
from gaze_train.sim.record import recorded_actions

if TYPE_CHECKING:
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_train.model.policy import GazePolicy
    from gaze_train.sim.env import SimEnv

Actor = Callable[[dict], np.ndarray]
Reads = Callable[[], bool]


def never() -> bool:
    return False


def reads_next_observation(policy: Any) -> bool:
    """Whether `policy.select_action` will read its next observation's images: a chunking policy (the lean
    `GazePolicy`, lerobot's VLAs through `gaze_train.backbones.trainable`) reads them only when its queue
    of predicted actions is empty. A policy without such a queue reads every observation."""
    queue = getattr(policy, "_queue", None)
    return queue is None or len(queue) == 0


class Worker:
    """Everything one process needs: the policy (loaded once) and a scene per task (built on first use)."""

    def __init__(self, s: EvalSettings):
        self.s = s
        self.envs: dict[str, SimEnv] = {}
        self.policy: GazePolicy | None = None
        if s.policy is EvalPolicy.checkpoint:
            import torch

            from gaze_train.checkpoint import load_policy

            torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(1, s.workers)))
            self.policy = load_policy(s.checkpoint_dir, s.device)
        self.replay_actions: dict[int, np.ndarray] = {}
        self.reader: LeRobotReader | None = None  # replay: the dataset, opened once

    def env(self, task: str) -> SimEnv:
        if task not in self.envs:
            from gaze_train.sim.env import SceneSettings
            from gaze_train.sim.scenes import make_env

            s = self.s
            self.envs[task] = make_env(
                SceneSettings(
                    task,
                    s.cameras,
                    DEFAULT_SIZE if s.size is None else s.size,
                    s.control_freq,
                    s.max_steps,
                    s.renders,
                    quality=s.render_quality or RenderQuality.full,
                )
            )
        return self.envs[task]

    def close(self) -> None:
        # Free the renderers while EGL is still up; left to interpreter exit they print tracebacks.
        for env in self.envs.values():
            env.close()
        self.envs.clear()

    def actions_of(self, episode_index: int) -> np.ndarray:
        if episode_index not in self.replay_actions:
            if self.reader is None:
                from gaze_common.lerobot_io import LeRobotReader

                self.reader = LeRobotReader.open(self.s.dataset_dir)
            self.replay_actions[episode_index] = recorded_actions(self.reader, episode_index)
        return self.replay_actions[episode_index]

    def run(self, job: EpisodeJob) -> EpisodeResult:
        s, env = self.s, self.env(job.task)
        rng = np.random.default_rng(job.seed)
        obs = env.reset(job.seed, None if job.init_state is None else np.asarray(job.init_state))
        if s.perturb is Perturbation.lighting:
            obs = env.scale_lights(LIGHT_SCALE)
        instruction = paraphrase(env.instruction, job.seed) if s.paraphrase else env.instruction
        act, reads_next = self._actor(env, job, instruction)
        video = bool(job.video and s.video_dir and env.render)
        # Render on demand: a step's images only when the policy reads them. Videos show every frame, and
        # sensor noise draws from the episode's generator on every frame, so both keep every frame.
        every_step = s.render_every_step or video or s.perturb is Perturbation.noise
        frames: list[np.ndarray] = []
        success = False
        while env.steps < env.max_steps:
            seen = perturb_observation(obs, s, list(env.cameras), rng)
            action = act(seen)
            if video:
                frames.append(self._video_frame(seen, list(env.cameras)))
            last = env.steps + 1 >= env.max_steps  # nothing reads the observation after the last step
            obs = env.step(action, render=every_step or (reads_next() and not last))
            if env.success():
                success = True
                break
        path = None
        if frames and s.video_dir:
            path = str(self._write_video(Path(s.video_dir), job, frames, env.control_freq))
        return EpisodeResult(
            job.task, job.seed, job.video, instruction, success, env.steps, job.episode_index, path
        )

    def _actor(self, env: SimEnv, job: EpisodeJob, instruction: str) -> tuple[Actor, Reads]:
        """The episode's actor, and whether it will read the images of the next observation (asked after
        each action, before the step that makes that observation)."""
        if self.s.policy is EvalPolicy.scripted:
            from gaze_train.sim.experts import ScriptedExpert

            return ScriptedExpert(env).act, never  # the experts act on state and object positions
        if self.s.policy is EvalPolicy.replay:
            if job.episode_index is None:
                raise ConfigError(f"{job.task} seed {job.seed}: a replay job names no recorded episode")
            actions = self.actions_of(job.episode_index)
            zero = np.zeros(actions.shape[1], np.float32)
            return (lambda obs: actions[env.steps] if env.steps < len(actions) else zero), never
        policy = self.policy
        if policy is None:
            raise ConfigError(f"--policy {self.s.policy}: no policy to act with")
        policy.reset()

        def act(obs: dict) -> np.ndarray:
            missing = [k for k in policy.cfg.cameras if k not in obs]
            if missing and reads_next_observation(policy):  # a wrong skip fails here, never goes stale
                raise RunError(f"step {env.steps}: the policy reads {missing}, which were not rendered")
            observation = {k: obs[k] for k in policy.cfg.cameras if k in obs}
            observation |= {"observation.state": obs["state"], "task": instruction}
            return np.clip(policy.select_action(observation), -1.0, 1.0)

        return act, lambda: reads_next_observation(policy)

    def _video_frame(self, obs: dict, cameras: list[str]) -> np.ndarray:
        from gaze_common.render import overlay, patches_to_frame

        tiles = []
        policy = self.policy
        for key in cameras:
            frame = obs[key]
            attn = policy.last_attention if policy is not None else None
            if policy is not None and attn is not None and key in policy.cfg.cameras:
                i = policy.cfg.cameras.index(key)
                heat = patches_to_frame(
                    attn[i].numpy(), policy.cfg.grid, frame.shape[:2], policy.cfg.geometry
                )
                frame = overlay(frame, heat.astype(np.float32), None)
            tiles.append(frame)
        return np.concatenate(tiles, axis=1)

    def _write_video(self, out: Path, job: EpisodeJob, frames: list[np.ndarray], fps: int) -> Path:
        from gaze_common.render import write_mp4

        out.mkdir(parents=True, exist_ok=True)
        path = out / f"{job.task.replace(':', '-')}-seed{job.seed}.mp4"
        write_mp4(path, frames, fps)
        return path


class PoolWorker:
    """A `Worker` in a spawned process of `gaze_train.sim.pool`, which carries jobs and results as plain
    dicts (their JSON)."""

    def __init__(self, settings: dict[str, Any]):
        self.worker = Worker(EvalSettings(**settings))

    def run(self, job: dict[str, Any]) -> dict[str, Any]:
        return self.worker.run(EpisodeJob.from_json(job)).to_json()

    def close(self) -> None:
        self.worker.close()


def pool_args(s: EvalSettings) -> tuple[dict[str, Any]]:
    """What a spawned `PoolWorker` is built from (picklable)."""
    return (asdict(s),)
