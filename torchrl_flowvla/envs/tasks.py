"""The four LIBERO-style suites (spatial, object, goal, long), 10 tasks each.

A task is data: the objects and fixtures of its scene, a nominal layout with its noise,
an instruction (and a paraphrase), and a list of subgoals whose conjunction is success.
:class:`TabletopTask` turns one into a dm_control ``base.Task``. Success is a predicate
over privileged state (object and fixture poses); the policy never observes those.

Positions are in the world frame of :mod:`torchrl_flowvla.envs.scene` ("left" is -y and
"front" is +x, as seen from the ``agentview`` camera).

The module gathers :mod:`.suites` (the tasks as data and their initial states),
:mod:`.predicates` (success) and :mod:`.task` (the dm_control task); import from those.
"""

from torchrl_flowvla.envs.predicates import *  # noqa: F403
from torchrl_flowvla.envs.predicates import __all__ as _predicates
from torchrl_flowvla.envs.suites import *  # noqa: F403
from torchrl_flowvla.envs.suites import __all__ as _suites
from torchrl_flowvla.envs.task import *  # noqa: F403
from torchrl_flowvla.envs.task import __all__ as _task

__all__ = [*_suites, *_predicates, *_task]
