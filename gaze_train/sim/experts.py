"""Scripted experts: waypoint controllers over the simulator's object poses, OSC_POSE delta actions.

Each expert is a list of phases (target position, gripper command, how close is close enough); a
proportional controller moves the hand toward the phase's target, with the orientation held. They are
the demonstrators of the recorder and the harness checks of evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaze_train.errors import SimError
from gaze_train.sim.env import SimEnv

OPEN, CLOSE = -1.0, 1.0
MAX_DELTA = 0.05  # metres per step at action 1.0 (robosuite's OSC_POSE default output range)


@dataclass
class Phase:
    target: np.ndarray
    gripper: float
    tolerance: float = 0.01
    hold: int = 0  # extra steps after reaching the target (gripper closing / opening)
    timeout: int = 60  # give up on precision after this many steps (the hand may be blocked by contact)


EXPERT_TASKS = ("lift", "stack", "pick", "pickplace", "libero_spatial:", "libero_object:")


def check_expert(task: str) -> None:
    """Refuse a task name without a scripted expert (before any scene is built)."""
    if not task.startswith(EXPERT_TASKS):
        raise SimError(
            f"no scripted expert for {task!r} yet (lift, stack, pick, pickplace, libero_spatial:<id>, "
            "libero_object:<id>)"
        )


class ScriptedExpert:
    """Plans its waypoints from the scene's object poses at the first step of an episode."""

    def __init__(self, env: SimEnv):
        check_expert(env.task)
        self.env = env
        self.phase = 0
        self.held = 0
        self.in_phase = 0
        self.plan: list[Phase] | None = None
        # LIBERO's bowl: the place targets are planned again once the bowl is in the air (phase 4)
        self.replan_at = 4 if env.spec.env_name == "LIBERO" else -1
        self.replanned = False

    def phases(self, obs: dict) -> list[Phase]:
        o = obs["objects"]
        name = self.env.spec.env_name
        above = np.array([0, 0, 0.10])
        if name == "Lift" or (name == "Stack" and self.env.spec.target):  # lift / pick the named cube
            cube = o[0]
            return [
                Phase(cube + above, OPEN, 0.02),
                Phase(cube + [0, 0, -0.005], OPEN, 0.008),
                Phase(cube + [0, 0, -0.005], CLOSE, 1.0, hold=8),
                Phase(cube + [0, 0, 0.25], CLOSE, 0.02),
            ]
        if name == "Stack":
            a, b = o
            carry = b + [0, 0, 0.12]
            return [
                Phase(a + above, OPEN, 0.02),
                Phase(a + [0, 0, -0.005], OPEN, 0.008),
                Phase(a + [0, 0, -0.005], CLOSE, 1.0, hold=8),
                Phase(np.r_[a[:2], 1.0], CLOSE, 0.03),
                Phase(carry, CLOSE, 0.01),
                Phase(b + [0, 0, 0.055], CLOSE, 0.008),
                Phase(b + [0, 0, 0.055], OPEN, 1.0, hold=6),
                Phase(b + [0, 0, 0.15], OPEN, 0.02),
            ]
        if name == "LIBERO" and self.env.task.startswith("libero_object:"):
            return self._object_phases(obs)
        if name == "LIBERO":  # LIBERO-Spatial: the black bowl (grasped by its rim) onto the plate
            bowl, plate = o[0], o[1]
            rim = np.array([0, -0.045, 0.02])  # the fingers close across the rim: one inside, one outside
            # Where the bowl hangs under the hand: re-measured once it is lifted (REPLAN_AT), since the
            # bowl shifts in the fingers while they close.
            carry = (obs["eef_pos"] - bowl)[:2] if self.phase >= self.replan_at else rim[:2]
            grasp, over = bowl + rim, np.r_[plate[:2] + carry, bowl[2] + 0.2]
            down = np.r_[plate[:2] + carry, plate[2] + 0.07]
            return [
                Phase(grasp + [0, 0, 0.10], OPEN, 0.02),
                Phase(grasp, OPEN, 0.01, timeout=40),
                Phase(grasp, CLOSE, 1.0, hold=12),
                Phase(np.r_[grasp[:2], bowl[2] + 0.2], CLOSE, 0.03),
                Phase(over, CLOSE, 0.02),
                Phase(down, CLOSE, 0.015, timeout=40),
                Phase(down, OPEN, 1.0, hold=10),
                Phase(down + [0, 0, 0.1], OPEN, 0.03),
            ]
        obj, bin_pos = o
        drop = np.r_[bin_pos[:2], bin_pos[2] + 0.15]
        return [
            Phase(obj + [0, 0, 0.08], OPEN, 0.02),
            Phase(obj + [0, 0, -0.01], OPEN, 0.015, timeout=30),
            Phase(obj + [0, 0, -0.01], CLOSE, 1.0, hold=10),
            Phase(np.r_[obj[:2], 1.05], CLOSE, 0.03),
            Phase(np.r_[drop[:2], 1.05], CLOSE, 0.03),
            Phase(drop, CLOSE, 0.02),
            Phase(drop, OPEN, 1.0, hold=8),
            Phase(np.r_[drop[:2], 1.1], OPEN, 0.03),
        ]

    def _object_phases(self, obs: dict) -> list[Phase]:
        """LIBERO-Object: a grocery item (grasped from above at its middle) into the basket."""
        item, basket = obs["objects"][0], obs["objects"][1]
        grasp = item + [0, 0, 0.01]
        # the item's offset under the hand, re-measured once it is lifted (as for the bowl)
        carry = (obs["eef_pos"] - item)[:2] if self.phase >= self.replan_at else np.zeros(2)
        travel = max(item[2], basket[2]) + 0.25
        drop = np.r_[basket[:2] + carry, basket[2] + 0.16]
        return [
            Phase(grasp + [0, 0, 0.10], OPEN, 0.02),
            Phase(grasp, OPEN, 0.01, timeout=40),
            Phase(grasp, CLOSE, 1.0, hold=12),
            Phase(np.r_[grasp[:2], travel], CLOSE, 0.03),
            Phase(np.r_[drop[:2], travel], CLOSE, 0.02),
            Phase(drop, CLOSE, 0.02, timeout=40),
            Phase(drop, OPEN, 1.0, hold=10),
            Phase(drop + [0, 0, 0.1], OPEN, 0.03),
        ]

    def act(self, obs: dict) -> np.ndarray:
        # Planned from the first observation: objects stay put until grasped, and a grasped object
        # moves with the hand, so later poses would drag the targets along.
        if self.plan is None:
            self.plan = self.phases(obs)
        elif self.phase == self.replan_at and not self.replanned:
            self.plan = self.plan[: self.phase] + self.phases(obs)[self.phase :]
            self.replanned = True
        phases = self.plan
        phase = phases[min(self.phase, len(phases) - 1)]
        error = phase.target - obs["eef_pos"]
        self.in_phase += 1
        reached = (
            np.linalg.norm(error) < phase.tolerance or phase.tolerance >= 1.0 or self.in_phase > phase.timeout
        )
        if reached:
            if self.held >= phase.hold:
                self.phase = min(self.phase + 1, len(phases) - 1)
                self.held = self.in_phase = 0
            else:
                self.held += 1
        move = np.clip(error / MAX_DELTA * 1.5, -1.0, 1.0)
        if phase.tolerance >= 1.0:
            move = np.zeros(3)
        return np.concatenate([move, np.zeros(3), [phase.gripper]]).astype(np.float32)


def run_expert(env: SimEnv, seed: int, extra_steps: int = 5, on_step=None) -> tuple[bool, int]:
    """One episode with the scripted expert; `on_step(obs, action)` sees every (observation, action)
    pair as recorded. Stops `extra_steps` after success. Returns (success, steps)."""
    obs = env.reset(seed)
    expert = ScriptedExpert(env)
    after = None
    while env.steps < env.max_steps:
        action = expert.act(obs)
        if on_step is not None:
            on_step(obs, action)
        obs = env.step(action)
        if after is None and env.success():
            after = env.steps
        if after is not None and env.steps - after >= extra_steps:
            return True, env.steps
    return env.success(), env.steps
