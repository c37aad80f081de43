"""The TorchRL actor of a FlowVLAPolicy: ``make_actor`` (a ``MultiStepActorWrapper`` that
replans every ``r`` steps) and the env transforms it needs."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer
from torchrl.modules import MultiStepActorWrapper

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.policies.modules import CHUNK_KEY

if TYPE_CHECKING:
    from torchrl_flowvla.policies.flow_vla import FlowVLAPolicy

__all__ = ["actor_transforms", "chunk_transforms", "make_actor"]


def make_actor(policy: FlowVLAPolicy, replan_steps: int | None = None) -> MultiStepActorWrapper:
    """The policy as a TorchRL actor that executes ``r = replan_steps`` actions per query
    (default ``H``): ``MultiStepActorWrapper(policy, n_steps=H, replan_interval=r)``. The env
    needs :func:`actor_transforms` (``InitTracker`` and the primer of the chunk cache)."""
    H = policy.config.H
    r = H if replan_steps is None else replan_steps
    if not is_int(r) or not 1 <= r <= H:
        raise ValueError(f"replan_steps must be an integer in [1, H={H}], got {r!r}")
    return MultiStepActorWrapper(policy, n_steps=H, replan_interval=r)


def actor_transforms(policy: FlowVLAPolicy) -> Compose:
    """``InitTracker`` plus a ``TensorDictPrimer`` for the chunk cache and replan counter, as
    ``MultiStepActorWrapper`` needs them in the env's specs (a ``ParallelEnv`` included)."""
    return chunk_transforms(policy.config.H, policy.config.action_dim)


def chunk_transforms(H: int, action_dim: int) -> Compose:
    """:func:`actor_transforms` from the chunk shape alone (for env factories that must not
    hold the policy, e.g. a collector's workers)."""
    primer = TensorDictPrimer(
        Composite(
            {
                CHUNK_KEY: Unbounded((H, action_dim)),
                "counter": Unbounded((1,), dtype=torch.int32),
            }
        ),
        expand_specs=True,
    )
    return Compose(InitTracker(), primer)
