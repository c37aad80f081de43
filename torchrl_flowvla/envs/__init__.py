"""MuJoCo tabletop suites through dm_control: scenes, tasks, experts, perturbations.

Renderers are built on an explicitly chosen OpenGL backend (``MUJOCO_GL`` when set, else
headless EGL: :mod:`torchrl_flowvla.envs.rendering`); importing sets no environment variable.
"""

from torchrl_flowvla.envs.perturbations import PERTURBATIONS
from torchrl_flowvla.envs.suites import STEP_LIMITS, SUITES, TASKS_PER_SUITE, get_task, suite_tasks
from torchrl_flowvla.envs.tabletop import TabletopEnv, make_env, task_id

__all__ = [
    "PERTURBATIONS",
    "STEP_LIMITS",
    "SUITES",
    "TASKS_PER_SUITE",
    "TabletopEnv",
    "get_task",
    "make_env",
    "suite_tasks",
    "task_id",
]
