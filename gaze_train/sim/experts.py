"""Scripted experts: waypoint controllers over the simulator's object poses, OSC_POSE delta actions.

Each expert is a list of phases (target position, gripper command, how close is close enough); a
proportional controller moves the hand toward the phase's target, with the orientation held. They are
the demonstrators of the recorder and the harness checks of evaluation.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gaze_train.errors import SimError
from gaze_train.sim.env import SimEnv
from gaze_train.sim.tasks import LiberoSuite, RobosuiteTask, TaskName

OPEN, CLOSE = -1.0, 1.0
MAX_DELTA = 0.05  # metres per step at action 1.0 (robosuite's OSC_POSE default output range)
MAX_TURN = 0.5  # radians per step at action 1.0 (the same controller's rotation range)

# LIBERO's black bowl: the grasp point from its centre (the rim, radius ~5.3 cm) and above its base
RIM_RADIUS, RIM_HEIGHT = 0.045, 0.02
# The Panda hand around its grasp point, fingers open (its collision meshes): the outer finger spans
# 3.9-6.5 cm along the closing line and +-1.1 cm across, tips 1 cm below the grasp point; the hand
# +-10 cm along, +-3.5 cm across, its underside 3 cm above.
FINGER_REACH, FINGER_WIDTH, FINGERTIP_BELOW = (0.035, 0.07), 0.012, 0.015  # with margins
HAND_HALF_LENGTH, HAND_HALF_WIDTH, HAND_ABOVE = 0.10, 0.035, 0.03
ROBOT_BODIES = ("robot0", "gripper0", "mount0")


@dataclass
class Phase:
    target: np.ndarray
    gripper: float
    tolerance: float = 0.01
    hold: int = 0  # extra steps after reaching the target (gripper closing / opening)
    timeout: int = 60  # give up on precision after this many steps (the hand may be blocked by contact)


EXPERT_SUITES = (LiberoSuite.spatial, LiberoSuite.object)  # every robosuite task has an expert


def check_expert(task: str) -> None:
    """Refuse a task name without a scripted expert (before any scene is built)."""
    name = TaskName.parse(task)
    if name.libero is not None and name.libero not in EXPERT_SUITES:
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
        # LIBERO: the place targets are planned again once the object is in the air (the lift phase)
        if env.task_name.libero is None:
            self.replan_at = -1
        else:
            self.replan_at = 4 if env.task_name.libero is LiberoSuite.object else 5
        self.replanned = False
        self.rim_side: np.ndarray | None = None  # LIBERO-Spatial: unit xy vector, bowl centre -> grasp
        self.lift_z = 0.0
        self.grasp_shift: float | None = None  # LIBERO-Object: along x from the item's position

    def phases(self, obs: dict) -> list[Phase]:
        o = obs["objects"]
        task = self.env.task_name
        above = np.array([0, 0, 0.10])
        if task.robosuite in (RobosuiteTask.lift, RobosuiteTask.pick):  # lift / pick the named cube
            cube = o[0]
            return [
                Phase(cube + above, OPEN, 0.02),
                Phase(cube + [0, 0, -0.005], OPEN, 0.008),
                Phase(cube + [0, 0, -0.005], CLOSE, 1.0, hold=8),
                Phase(cube + [0, 0, 0.25], CLOSE, 0.02),
            ]
        if task.robosuite is RobosuiteTask.stack:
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
        if task.libero is LiberoSuite.object:
            return self._object_phases(obs)
        if task.libero is LiberoSuite.spatial:  # the black bowl (grasped by its rim) onto the plate
            bowl, plate = o[0], o[1]
            if self.rim_side is None:  # the first plan: the bowl where it stands
                self.rim_side = self._rim_side(bowl)
                self.lift_z = bowl[2] + 0.2  # carried at this height (the replan sees the bowl lifted)
            # the fingers close across the rim, one inside, one outside, on the side with room for them
            rim = np.r_[RIM_RADIUS * self.rim_side, RIM_HEIGHT]
            # Where the bowl hangs under the hand: re-measured once it is lifted (REPLAN_AT), since the
            # bowl shifts in the fingers while they close.
            carry = (obs["eef_pos"] - bowl)[:2] if self.phase >= self.replan_at else rim[:2]
            grasp, over = bowl + rim, np.r_[plate[:2] + carry, self.lift_z]
            down = np.r_[plate[:2] + carry, plate[2] + 0.07]
            # first across at the start height (or above the bowl's approach): a hand that descends on
            # the way would catch on a cabinet between it and the bowl
            cruise = max(obs["eef_pos"][2], grasp[2] + 0.10)
            return [
                Phase(np.r_[grasp[:2], cruise], OPEN, 0.03),
                Phase(grasp + [0, 0, 0.10], OPEN, 0.02),
                Phase(grasp, OPEN, 0.01, timeout=40),
                Phase(grasp, CLOSE, 1.0, hold=12),
                Phase(np.r_[grasp[:2], self.lift_z], CLOSE, 0.03),
                Phase(over, CLOSE, 0.02),
                Phase(down, CLOSE, 0.015, timeout=50),  # from a cabinet's top: 40 cm down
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
        """LIBERO-Object: a grocery item (grasped from above, fingers closing along y) into the basket."""
        item, basket = obs["objects"][0], obs["objects"][1]
        if self.grasp_shift is None:  # the first plan: the item where it stands
            self.grasp_shift = self._item_grasp_shift(item)
        grasp = item + [self.grasp_shift, 0, 0.01]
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

    def _item_grasp_shift(self, item: np.ndarray) -> float:
        """Where along x (across the fingers' closing line) to grasp the item: at its origin unless the
        hand or a finger would come down on a neighbour there (LIBERO-Object scenes are crowded), then
        the nearest clear point of the item's own length (kept 1.2 cm inside its ends)."""
        lo, hi = self._extent_x(item)
        closing = np.array([0.0, 1.0])
        for shift in (0.0, 0.01, -0.01, 0.02, -0.02, 0.03, -0.03, 0.04, -0.04):
            inside = lo + FINGER_WIDTH <= shift <= hi - FINGER_WIDTH
            if (shift == 0 or inside) and self._blocked(item + [shift, 0, 0.01], closing, True) <= 0:
                return shift
        return 0.0

    def _extent_x(self, item: np.ndarray) -> tuple[float, float]:
        """The item's collision geoms' extent along world x, relative to its observed position."""
        sim = self.env.sim
        model, data = sim.model._model, sim.data._data
        libero = self.env.robosuite_env
        body = sim.model.body_name2id(libero.objects_dict[libero.obj_of_interest[0]].root_body)
        xs = []
        for g in np.flatnonzero((model.geom_bodyid == body) & (model.geom_group == 0)):
            rot, pos, size = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g], model.geom_size[g]
            half = np.abs(rot[0]) @ size if model.geom_type[g] == 6 else model.geom_rbound[g]  # 6: box
            xs += [pos[0] - half, pos[0] + half]
        if not xs:
            return 0.0, 0.0
        return min(xs) - item[0], max(xs) - item[0]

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
        turn = np.zeros(3)
        if self.rim_side is not None:  # turn about the vertical until the fingers close along rim_side
            turn[2] = np.clip(_yaw_error(obs["state"][3:6], self.rim_side) / MAX_TURN * 1.5, -1.0, 1.0)
        return np.concatenate([move, turn, [phase.gripper]]).astype(np.float32)

    def _rim_side(self, bowl: np.ndarray) -> np.ndarray:
        """The side of the bowl to grasp its rim from: where the outer finger can reach down past the
        rim and the hand above it clears what stands around (a drawer's walls, the cabinet over a
        drawer, its handle, a box beside the bowl). Straight toward -y (the fingers' own closing line,
        no turn) when that is clear; else the clear side needing the least turn; else the least blocked."""
        best, least = np.array([0.0, -1.0]), np.inf
        for turn in (0, 30, -30, 60, -60, 90):
            for sign in (1, -1):
                a = np.radians(turn)
                side = sign * np.array([np.sin(a), -np.cos(a)])  # turn 0, sign 1: -y
                blocked = self._blocked(bowl + np.r_[RIM_RADIUS * side, RIM_HEIGHT], side)
                if blocked <= 0:
                    return side
                if blocked < least:
                    best, least = side, blocked
        return best

    def _blocked(self, grasp: np.ndarray, side: np.ndarray, both_fingers: bool = False) -> float:
        """How far (m) the scene rises above what the hand can pass at `grasp`, fingers closing along
        `side`: over the outer finger's footprint (both fingers': `both_fingers`) against the
        fingertips, over the hand's against its underside."""
        across = np.array([-side[1], side[0]])

        def footprint(along: np.ndarray, wide: float) -> list[np.ndarray]:
            return [grasp[:2] + side * t + across * w for t in along for w in (-wide, 0.0, wide)]

        reach = np.linspace(*FINGER_REACH, 4)
        finger = footprint(np.r_[reach, -reach] if both_fingers else reach, FINGER_WIDTH)
        hand = footprint(np.linspace(-HAND_HALF_LENGTH, HAND_HALF_LENGTH, 9), HAND_HALF_WIDTH)
        top = grasp[2] + 0.28  # rays start well above anything near the grasp
        return max(
            self._surface(finger, top) - (grasp[2] - FINGERTIP_BELOW),
            self._surface(hand, top) - (grasp[2] + HAND_ABOVE),
        )

    def _surface(self, points: list[np.ndarray], top: float) -> float:
        """The highest scene surface under xy `points` (rays cast straight down from `top`), the object
        to grasp and the robot aside."""
        import mujoco

        sim = self.env.sim
        model, data = sim.model._model, sim.data._data
        libero = self.env.robosuite_env
        target = sim.model.body_name2id(libero.objects_dict[libero.obj_of_interest[0]].root_body)
        group = np.array([1, 0, 0, 0, 0, 0], np.uint8)  # collision geoms only (robosuite's group 0)
        geom, down = np.zeros(1, np.int32), np.array([0, 0, -1.0])
        highest = -np.inf
        for xy in points:
            start = np.r_[xy, top]
            while (dist := mujoco.mj_ray(model, data, start, down, group, 1, target, geom)) >= 0:
                hit = start[2] - dist
                if not (sim.model.body_id2name(model.geom_bodyid[geom[0]]) or "").startswith(ROBOT_BODIES):
                    highest = max(highest, hit)
                    break
                start = np.r_[xy, hit - 1e-4]  # the arm itself: look below it
        return highest


def _yaw_error(axis_angle: np.ndarray, side: np.ndarray) -> float:
    """Turn about the vertical (radians, counter-clockwise positive) that brings the hand's finger
    closing axis onto the line of `side`; either finger may face the rim, so within +-90 degrees."""
    angle = float(np.linalg.norm(axis_angle))
    rot = np.eye(3)
    if angle > 1e-8:
        k = np.asarray(axis_angle, np.float64) / angle
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        rot = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    closing = rot[:2, 1]  # the hand's y axis: the direction its fingers close along
    err = np.arctan2(closing[0] * side[1] - closing[1] * side[0], closing @ side)
    return float((err + np.pi / 2) % np.pi - np.pi / 2)


def run_expert(
    env: SimEnv,
    seed: int,
    extra_steps: int = 5,
    on_step: Callable[[dict, np.ndarray], None] | None = None,
) -> tuple[bool, int]:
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
