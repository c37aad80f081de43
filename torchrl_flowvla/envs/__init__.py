"""MuJoCo tabletop suites through dm_control: scenes, tasks, experts, perturbations.

``MUJOCO_GL`` defaults to ``egl`` (headless CPU rendering through Mesa) and must be set
before dm_control is imported, so it is set here.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
