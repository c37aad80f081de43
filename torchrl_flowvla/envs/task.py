"""The dm_control task of one tabletop task spec: physics, observations, the success
predicate (:class:`TabletopTask`), initial-state placement and the control env."""

from __future__ import annotations

import collections
import warnings

import numpy as np

with warnings.catch_warnings():
    # with MUJOCO_GL unset, dm_control probes GLFW first when it is imported (a "DISPLAY is
    # missing" GLFWError on a headless machine) and falls back; these envs never render
    # through dm_control (envs/rendering.py builds their renderers)
    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable")
    from dm_control.rl import control
    from dm_control.suite import base
from dm_env import specs

from torchrl_flowvla.envs import scene as sc
from torchrl_flowvla.envs.predicates import (
    SETTLE_STEPS,
    contact_pairs,
    subgoal_pose_done,
    subgoal_released,
)
from torchrl_flowvla.envs.suites import ACTION_DIM, CONTROL_SUBSTEPS, MAX_DELTA, Subgoal, TaskSpec

__all__ = [
    "gripper_state",
    "TabletopTask",
    "apply_init_state",
    "make_physics",
    "make_control_env",
]


# ------------------------------------------------------------------ dm_control task
def gripper_state(physics) -> np.ndarray:
    """Proprioception ``[8]``: gripper xyz, finger openings (2), gripper xyz velocity."""
    index = physics.__dict__.get("_flowvla_gripper_index")
    if index is None:  # slide joints: one qpos and one qvel each
        names = ("gx", "gy", "gz", "finger_left", "finger_right")
        ids = [physics.model.name2id(n, "joint") for n in names]
        index = (physics.model.jnt_qposadr[ids], physics.model.jnt_dofadr[ids[:3]])
        physics.__dict__["_flowvla_gripper_index"] = index
    qpos, dof = index
    return np.concatenate([physics.data.qpos[qpos], physics.data.qvel[dof]])


class TabletopTask(base.Task):
    """A dm_control task: applies an init state, maps actions to actuator targets, and
    reports success (terminating the episode) from privileged state.

    Success: every subgoal holds (a placed object touches its support and not the gripper)
    for :data:`SETTLE_STEPS` consecutive control steps.

    Action ``[4]`` in [-1, 1]: target = gripper xyz + action[:3] * MAX_DELTA (clipped to
    the workspace); action[3] is the gripper command, -1 open and +1 closed.
    """

    def __init__(self, spec: TaskSpec, goals: tuple[Subgoal, ...] | None = None):
        super().__init__(random=0)
        self.spec = spec
        self.goals = spec.goals if goals is None else goals
        self.init_state: np.ndarray | None = None
        self.last_success = False
        self.streak = 0
        self._proprio_cache: np.ndarray | None = None
        self._low = np.array([r[0] for r in sc.GRIPPER_RANGE])
        self._high = np.array([r[1] for r in sc.GRIPPER_RANGE])

    def action_spec(self, physics):
        return specs.BoundedArray((ACTION_DIM,), np.float64, -1.0, 1.0, name="action")

    def initialize_episode(self, physics):
        if self.init_state is None:
            raise RuntimeError("TabletopTask.init_state must be set before reset")
        apply_init_state(physics, self.spec, self.init_state)
        self._proprio_cache = None
        self.streak = 0
        self.last_success = False

    def after_step(self, physics):
        self._proprio_cache = None  # the physics moved
        # success = every subgoal holds for SETTLE_STEPS consecutive control steps
        self.streak = self.streak + 1 if self.success(physics) else 0
        self.last_success = self.streak >= SETTLE_STEPS  # read by reward, termination, obs

    def before_step(self, action, physics):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        pos = self._proprio(physics)[:3]
        target = np.clip(pos + action[:3] * MAX_DELTA, self._low, self._high)
        finger = sc.FINGER_OPEN * (1.0 - (action[3] + 1.0) / 2.0)
        physics.set_control(np.concatenate([target, [finger, finger]]))

    def success(self, physics) -> bool:
        """Every subgoal holds now (placed objects resting and released); the episode's
        success (:attr:`last_success`) also needs it to hold for :data:`SETTLE_STEPS` steps.
        Contacts are read only once every pose predicate holds (the cheap check first)."""
        if not all(subgoal_pose_done(physics, self.spec, g) for g in self.goals):
            return False
        pairs = contact_pairs(physics)
        return all(subgoal_released(physics, self.spec, g, pairs) for g in self.goals)

    def _proprio(self, physics) -> np.ndarray:
        """The gripper state, read once per physics state (before_step and the observation
        both need it; nothing moves between the observation and the next action)."""
        if self._proprio_cache is None:
            self._proprio_cache = gripper_state(physics)
        return self._proprio_cache

    def get_observation(self, physics):
        return collections.OrderedDict(
            state=self._proprio(physics), success=np.array([self.last_success])
        )

    def get_reward(self, physics):
        return float(self.last_success)

    def get_termination(self, physics):
        return 0.0 if self.last_success else None


def apply_init_state(physics, spec: TaskSpec, state: np.ndarray, settle: int = 20) -> None:
    """Place the objects and the gripper, open the fingers, settle ``settle`` substeps."""
    n = len(spec.objects)
    expected = n * 4 + 3
    if state.shape != (expected,):
        raise ValueError(
            f"init state for {spec.name} must have shape ({expected},), got {tuple(state.shape)}"
        )
    rows = state[: n * 4].reshape(n, 4)
    q = physics.named.data.qpos
    with physics.reset_context():
        for obj, (x, y, z, yaw) in zip(spec.objects, rows, strict=True):
            q[f"{obj.name}_joint"] = [x, y, z, *sc.yaw_quat(yaw)]
        q["gx"], q["gy"], q["gz"] = state[n * 4 :]
        q["finger_left"] = q["finger_right"] = sc.FINGER_OPEN
    physics.set_control(np.concatenate([state[n * 4 :], [sc.FINGER_OPEN] * 2]))
    for _ in range(settle):
        physics.step()


def make_physics(spec: TaskSpec, look: sc.Look | None = None, image_size: int = 64):
    """A dm_control ``Physics`` of the task's scene (objects parked until an init state)."""
    from dm_control import mujoco as dm_mujoco

    xml = sc.build_mjcf(list(spec.objects), list(spec.fixtures), look or sc.Look(), image_size)
    return dm_mujoco.Physics.from_xml_string(xml)


def make_control_env(physics, task: TabletopTask) -> control.Environment:
    return control.Environment(physics, task, n_sub_steps=CONTROL_SUBSTEPS, time_limit=float("inf"))
