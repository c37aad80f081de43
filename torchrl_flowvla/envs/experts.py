"""Scripted experts: one state machine per subgoal family over privileged poses.

Pick-and-place (on, in, stack, zone, lift): hover, descend, close, lift, carry (through an
optional detour waypoint), lower, open, retreat. Push: close, go behind the object on
the line to the mat, lower, push from behind the object's current position, retreat.
The machine is closed-loop (it re-reads the poses each step) and re-grasps when the
object slips. Per-episode randomness (speed, grasp offset, carry height, detour side,
release offset, gripper dwell, action noise) comes from one seeded ``numpy`` generator,
so demos are varied and multimodal yet reproducible.
"""

from __future__ import annotations

import numpy as np

from torchrl_flowvla.envs import scene as sc
from torchrl_flowvla.envs.predicates import object_pose
from torchrl_flowvla.envs.suites import MAX_DELTA, Subgoal, TaskSpec
from torchrl_flowvla.envs.task import gripper_state

OPEN, CLOSE = -1.0, 1.0


class ScriptedExpert:
    """``act(physics) -> action [4]`` for the subgoals of one task, in order.

    Args:
        spec: the task (objects, fixtures).
        goals: the subgoals to achieve in order (defaults to ``spec.goals``).
        seed: seeds the per-episode randomness; ``reset(seed)`` reseeds.
    """

    def __init__(self, spec: TaskSpec, goals: tuple[Subgoal, ...] | None = None, seed: int = 0):
        self.spec = spec
        self.goals = spec.goals if goals is None else goals
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.goal_index = 0
        self._start_goal()

    def _start_goal(self) -> None:
        r = self.rng
        self.phase = "approach"
        self.dwell = 0
        self.speed = r.uniform(0.65, 1.0)
        self.grasp_offset = np.clip(r.normal(0, 0.003, 2), -0.006, 0.006)
        self.carry_z = r.uniform(0.1, 0.16)
        self.release_offset = r.uniform(-0.01, 0.01, 2)
        self.detour = r.uniform(0.04, 0.08) * r.choice([-1.0, 1.0]) if r.random() < 0.5 else 0.0
        self.close_steps = int(r.integers(4, 7))
        self.noise = r.uniform(0.0, 0.08)
        self.via: np.ndarray | None = None
        self.via_reached = False

    @property
    def done(self) -> bool:
        return self.goal_index >= len(self.goals)

    # -- helpers ---------------------------------------------------------------------
    def _move(self, pos: np.ndarray, target: np.ndarray, grip: float, noisy: bool = False):
        delta = (target - pos) / MAX_DELTA
        norm = np.abs(delta).max()
        if norm > self.speed:
            delta = delta * (self.speed / norm)
        if noisy:
            delta = delta + self.rng.normal(0.0, self.noise, 3)
        return np.concatenate([np.clip(delta, -1.0, 1.0), [grip]])

    def _destination(self, physics, goal: Subgoal, obj: sc.ObjectSpec) -> tuple[np.ndarray, float]:
        """Release point xy and release height of the grasp point."""
        if goal.kind == "stack":
            ref = self.spec.object(goal.ref)
            q = object_pose(physics, goal.ref)
            return q[:2].copy(), q[2] + ref.half_height + obj.half_height + 0.008
        fx, pos = self.spec.fixture(goal.ref)
        xy = np.asarray(pos, dtype=float) + self.release_offset + np.array([goal.slot, 0.0])
        floor = {"plate": sc.PLATE_TOP, "basket": 0.006, "mat": 0.0}[fx.kind]
        lift = 0.025 if fx.kind == "basket" else 0.008
        return xy, floor + obj.half_height + lift

    # -- the state machine -----------------------------------------------------------
    def act(self, physics) -> np.ndarray:
        if self.done:
            return np.array([0.0, 0.0, 0.0, OPEN])
        goal = self.goals[self.goal_index]
        action = self._push(physics, goal) if goal.kind == "push" else self._pick(physics, goal)
        if self.phase == "finished":
            self.goal_index += 1
            if not self.done:
                self._start_goal()
        return action

    def _pick(self, physics, goal: Subgoal) -> np.ndarray:
        obj = self.spec.object(goal.obj)
        pos = gripper_state(physics)[:3]
        o = object_pose(physics, goal.obj)
        grasp_xy = o[:2] + self.grasp_offset
        grasp_z = max(o[2] + 0.002, 0.024)  # fingertips clear the plate
        hover_z = max(self.carry_z, o[2] + obj.half_height + 0.06)
        if self.phase == "approach":
            target = np.array([*grasp_xy, hover_z])
            if np.linalg.norm(target[:2] - pos[:2]) < 0.008:
                self.phase = "descend"
            return self._move(pos, target, OPEN)
        if self.phase == "descend":
            target = np.array([*grasp_xy, grasp_z])
            if np.linalg.norm(target[:2] - pos[:2]) > 0.02:
                self.phase = "approach"
            elif abs(pos[2] - grasp_z) < 0.005:
                self.phase, self.dwell = "close", 0
            return self._move(pos, target, OPEN)
        if self.phase == "close":
            self.dwell += 1
            if self.dwell >= self.close_steps:
                self.phase = "lift"
            return np.array([0.0, 0.0, 0.0, CLOSE])
        held = np.linalg.norm(o - pos) < 0.03
        if self.phase in ("lift", "carry", "lower") and not held:
            self.phase = "approach"  # slipped: re-grasp
            return np.array([0.0, 0.0, 0.5, OPEN])
        if self.phase == "lift":
            target = np.array([pos[0], pos[1], 0.17 if goal.kind == "lift" else self.carry_z])
            if goal.kind == "lift":
                if o[2] - obj.half_height > 0.115:
                    self.phase = "hold"
            elif pos[2] > self.carry_z - 0.01:
                self.phase = "carry"
            return self._move(pos, target, CLOSE)
        if self.phase == "hold":
            return np.array([0.0, 0.0, 0.0, CLOSE])
        if goal.kind == "lift":
            return self._move(pos, np.array([pos[0], pos[1], 0.17]), CLOSE)
        dest, release_z = self._destination(physics, goal, obj)
        if self.phase == "carry":
            if self.via is None:
                path = dest - pos[:2]
                normal = np.array([-path[1], path[0]]) / (np.linalg.norm(path) + 1e-9)
                self.via = (pos[:2] + dest) / 2 + normal * self.detour
                self.via_reached = not self.detour
            if not self.via_reached and np.linalg.norm(self.via - pos[:2]) < 0.02:
                self.via_reached = True
            goal_xy = dest if self.via_reached else self.via
            target = np.array([*goal_xy, self.carry_z])
            if self.via_reached and np.linalg.norm(dest - pos[:2]) < 0.008:
                self.phase = "lower"
            return self._move(pos, target, CLOSE, noisy=True)
        if self.phase == "lower":
            target = np.array([*dest, release_z])
            if abs(pos[2] - release_z) < 0.006:
                self.phase, self.dwell = "release", 0
            return self._move(pos, target, CLOSE)
        if self.phase == "release":
            self.dwell += 1
            if self.dwell >= 3:
                self.phase = "retreat"
            return np.array([0.0, 0.0, 0.0, OPEN])
        # retreat
        target = np.array([pos[0], pos[1], release_z + 0.06])
        if pos[2] > release_z + 0.05:
            self.phase = "finished"
        return self._move(pos, target, OPEN)

    def _push(self, physics, goal: Subgoal) -> np.ndarray:
        obj = self.spec.object(goal.obj)
        pos = gripper_state(physics)[:3]
        o = object_pose(physics, goal.obj)
        _, mat = self.spec.fixture(goal.ref)
        to_mat = np.asarray(mat, dtype=float) - o[:2]
        dist = np.linalg.norm(to_mat)
        direction = to_mat / (dist + 1e-9)
        behind = o[:2] - direction * (obj.half_height + 0.032)
        if self.phase == "approach":
            target = np.array([*behind, max(self.carry_z * 0.6, 0.07)])
            if np.linalg.norm(target[:2] - pos[:2]) < 0.006:
                self.phase = "descend"
            return self._move(pos, target, CLOSE)
        if self.phase == "descend":
            target = np.array([*behind, 0.018])
            if abs(pos[2] - 0.018) < 0.005:
                self.phase = "push"
            return self._move(pos, target, CLOSE)
        if self.phase == "push":
            lateral = (pos[:2] - behind) - np.dot(pos[:2] - behind, direction) * direction
            if np.linalg.norm(lateral) > 0.015 or np.dot(o[:2] - pos[:2], direction) < 0.01:
                self.phase = "approach"  # lost the object: go behind it again
                return self._move(pos, np.array([*pos[:2], 0.07]), CLOSE)
            if dist < 0.012:
                self.phase = "retreat"
            contact = o[:2] - direction * (obj.half_height + 0.008)
            target = np.array([*(contact + direction * min(0.02, dist + 0.004)), 0.018])
            return self._move(pos, target, CLOSE)
        target = np.array([pos[0] - direction[0] * 0.02, pos[1] - direction[1] * 0.02, 0.08])
        if pos[2] > 0.06:
            self.phase = "finished"
        return self._move(pos, target, CLOSE)
