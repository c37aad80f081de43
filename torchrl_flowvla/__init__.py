"""torchrl_flowvla: flow-matching action policies for TorchRL.

Paper coordinate throughout: flow time ``t = 0`` is noise and ``t = 1`` is data.

Importing the package changes nothing in the process's environment: the envs choose their
OpenGL backend where they build a renderer (:mod:`torchrl_flowvla.envs.rendering`:
``MUJOCO_GL`` when set, else headless EGL), whatever order torchrl and MuJoCo were imported in.
"""

__version__ = "0.1.0"
