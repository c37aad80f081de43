"""MuJoCo tabletop suites through dm_control: scenes, tasks, experts, perturbations.

``MUJOCO_GL`` defaults to ``egl`` (headless CPU rendering through Mesa) and must be set
before dm_control is imported, so it is set here.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from torchrl_flowvla.envs.perturbations import PERTURBATIONS  # noqa: E402
from torchrl_flowvla.envs.tabletop import TabletopEnv, make_env, task_id  # noqa: E402
from torchrl_flowvla.envs.tasks import STEP_LIMITS, SUITES, get_task, suite_tasks  # noqa: E402

__all__ = [
    "PERTURBATIONS",
    "STEP_LIMITS",
    "SUITES",
    "TabletopEnv",
    "get_task",
    "make_env",
    "suite_tasks",
    "task_id",
]
