"""The evaluation env and actor: the tabletop (or LIBERO) env of one worker, the worker
pool, the per-episode decoding noise and the chunking actor, and a collector worker's env.

Two ways to execute a query's ``r`` actions, with the same episodes (tested episode for
episode):

- **one TorchRL step per action** (any env): ``MultiStepActorWrapper`` caches the chunk and
  hands out one action a step; ``InitTracker``, the chunk primer and a ``StepCounter`` ride
  on the env (:func:`make_eval_workers`, :func:`collector_env`);
- **one TorchRL step per query** (our env, ``chunked=True``): the actor writes the chunk's
  first ``r`` actions under :data:`EXECUTED_KEY` and TorchRL's ``MultiAction`` executes them
  inside one env step, stopping at the episode's end (:func:`chunked_env`); the env counts
  its own steps (``TabletopEnv(step_count=True)``), so the transforms, the worker round trip
  and the collector's bookkeeping are paid once a query instead of once an action.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.envs import (
    EnvBase,
    MultiAction,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.modules import MultiStepActorWrapper

from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.components.samplers import check_flow_steps, check_noise_scale
from torchrl_flowvla.envs import TabletopEnv
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.envs.suites import SUITE_VERSION
from torchrl_flowvla.evaluation.config import EVAL_INIT_INDEX, EVAL_TASK_ID, STEP_COUNT
from torchrl_flowvla.policies import FlowVLAPolicy, actor_transforms
from torchrl_flowvla.policies.modules import CHUNK_KEY

__all__ = [
    "EXECUTED_KEY",
    "EpisodeNoise",
    "ExecuteActions",
    "PolledParallelEnv",
    "StepsQuery",
    "chunked_env",
    "collector_env",
    "episode_seed",
    "make_eval_actor",
    "make_eval_env",
    "make_eval_workers",
]


#: the first ``r`` actions of a query's chunk ``[*B, r, action_dim]``: what ``MultiAction``
#: executes in one env step (chunked evaluation)
EXECUTED_KEY = ("vla_action", "executed")


# -- the env and the actor ------------------------------------------------------------------------
def make_eval_env(
    queue: EpisodeQueue,
    *,
    image_size: int = 64,
    wrist: bool = True,
    max_steps: int | None = None,
    release_render_context: bool = False,
    perturbation: str | None = None,
    suite_version: int = SUITE_VERSION,
    render_every: int | None = None,
    step_count: bool = False,
) -> TabletopEnv:
    """One worker's env: a :class:`TabletopEnv` that claims its episodes from ``queue``
    (module-level, so spawned ``ParallelEnv`` workers can import it).
    ``release_render_context``: see :class:`TabletopEnv` (the Ray backend sets it);
    ``perturbation``: a probe, or ``"varied"``; ``suite_version``: the benchmark's version
    (see :class:`EvalConfig`); ``render_every``: render only where the policy reads (see
    :class:`TabletopEnv`)."""
    return TabletopEnv(
        jobs=queue,
        image_size=image_size,
        wrist_camera="wrist" if wrist else None,
        max_steps=max_steps,
        release_render_context=release_render_context,
        perturbation=perturbation,
        suite_version=suite_version,
        render_every=render_every,
        step_count=step_count,
    )


class PolledParallelEnv(ParallelEnv):
    """TorchRL's ``ParallelEnv`` whose main process sleeps ``poll_s`` between looks at its
    workers' done flags, where TorchRL's spins on them: a spinning main process holds a
    core the workers it waits for need (two workers on two cores: 1.14x the chunked env
    steps/s side by side, benchmarks/README.md). A look costs one sleep's latency (tens
    of microseconds) on steps of milliseconds. Every other wait is TorchRL's."""

    poll_s = 2e-5
    #: looks between two checks that no worker died
    health_every = 1000

    def _wait_for_workers(self, workers_range):
        # the shared-memory flags TorchRL 0.15 spins on; any other version waits its own way
        flags = getattr(self, "_shm_done_flags", None)
        index = getattr(self, "_worker_indices", None)
        if not self._use_buffers or flags is None or index is None:
            return super()._wait_for_workers(workers_range)
        start, looks = time.monotonic(), 0
        while not all(flags[index[i]] for i in workers_range):
            time.sleep(self.poll_s)
            looks += 1
            if looks % self.health_every:
                continue
            if time.monotonic() - start > self.BATCHED_PIPE_TIMEOUT:
                raise RuntimeError(
                    f"Failed to run all workers within the {self.BATCHED_PIPE_TIMEOUT} s limit "
                    "(the BATCHED_PIPE_TIMEOUT env variable)"
                )
            for i in workers_range:
                if not flags[index[i]] and not self._workers[i].is_alive():
                    try:
                        self._shutdown_workers()
                    finally:
                        raise RuntimeError(f"Cannot proceed, worker {i} dead.")
        for i in workers_range:
            flags[index[i]] = 0


def make_eval_workers(
    policy: FlowVLAPolicy,
    queue: EpisodeQueue,
    workers: int,
    *,
    env_factory: Callable[..., EnvBase] = make_eval_env,
    max_steps: int | None = None,
    perturbation: str | None = None,
    suite_version: int | None = None,
    render_every: int | None = None,
    chunked: int | None = None,
) -> TransformedEnv:
    """``workers`` envs claiming from ``queue`` (a spawned ``ParallelEnv``; one in-process
    env for 1), rendered for ``policy``, with ``InitTracker``, the chunk primer and a
    ``StepCounter``: batch ``[workers]``. ``perturbation``, ``suite_version`` and
    ``render_every`` are passed to ``env_factory`` only when set. ``chunked=r``: each
    worker is a :func:`chunked_env` executing ``r`` actions a step (``env_factory`` must
    take ``step_count=``), and no transform is added."""
    cfg = policy.config
    if chunked is not None:
        env_factory = partial(chunked_env, env_factory, replan=chunked)
    factory = partial(
        env_factory,
        queue,
        image_size=cfg.image_size,
        wrist="wrist_image" in cfg.cameras,
        max_steps=max_steps,
        **({"perturbation": perturbation} if perturbation is not None else {}),
        **({"suite_version": suite_version} if suite_version is not None else {}),
        **({"render_every": render_every} if render_every is not None else {}),
    )
    if workers == 1:
        base = SerialEnv(1, factory)
    else:
        base = PolledParallelEnv(workers, factory, mp_start_method="spawn")
    if chunked is not None:
        return base
    env = TransformedEnv(base, actor_transforms(policy))
    env.append_transform(StepCounter())
    return env


class EpisodeNoise(TensorDictModuleBase):
    """Writes the decoding noise ``("flow", "x0")`` ``[B, H, D]`` of each row from a generator
    seeded by ``(seed, task_id, init_index, step_count)``: the same episode and step always get
    the same draw, whatever the batch, the worker or ``fs``. Drawn on CPU, then moved to
    ``device``, so CPU and CUDA runs decode from the same noise. ``scale`` multiplies the draw
    (the decoding temperature; at 1, the default, nothing is multiplied)."""

    in_keys = [EVAL_TASK_ID, EVAL_INIT_INDEX, STEP_COUNT]
    out_keys = [NOISE]

    def __init__(
        self, H: int, width: int, *, seed: int = 0, device=None, scale: float = 1.0
    ) -> None:
        super().__init__()
        self.H, self.width, self.seed, self.device = H, width, int(seed), device
        self.scale = check_noise_scale(scale)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rows = torch.stack(
            [
                tensordict.get(EVAL_TASK_ID).reshape(-1),
                tensordict.get(EVAL_INIT_INDEX).reshape(-1),
                tensordict.get(STEP_COUNT).reshape(-1),
            ],
            -1,
        ).tolist()
        noise = torch.empty(len(rows), self.H, self.width)
        g = torch.Generator()
        for k, (task, init, step) in enumerate(rows):
            g.manual_seed(episode_seed(self.seed, task, init, step))
            noise[k] = torch.randn(self.H, self.width, generator=g)
        if self.scale != 1.0:
            noise = noise * self.scale
        device = self.device or tensordict.device or "cpu"
        tensordict.set(NOISE, noise.reshape(*tensordict.batch_size, self.H, self.width).to(device))
        return tensordict


def episode_seed(seed: int, task_id: int, init_index: int, step: int) -> int:
    """A 63-bit seed for one query of one episode (numpy's SeedSequence mixing)."""
    state = np.random.SeedSequence([int(seed), int(task_id), int(init_index), int(step)])
    return int(state.generate_state(1, np.uint64)[0] >> np.uint64(1))


class StepsQuery(TensorDictModuleBase):
    """``policy`` queried at ``fs`` Euler steps on every call: ``fs`` is this module's
    argument to the policy, never an attribute written on the policy, so two evaluations of
    one policy in one process cannot see each other's choice."""

    def __init__(self, policy: FlowVLAPolicy, fs: int) -> None:
        super().__init__()
        self.policy = policy
        self.fs = check_flow_steps(fs)
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.policy(tensordict, fs=self.fs)


def make_eval_actor(
    policy: FlowVLAPolicy,
    replan_steps: int,
    *,
    fs: int | None = None,
    seed: int = 0,
    noise_scale: float = 1.0,
    chunked: bool = False,
):
    """``MultiStepActorWrapper`` over (episode noise -> policy at ``fs`` Euler steps, its
    ``config.fs`` when None): a query every ``r`` actions, decoded from
    :class:`EpisodeNoise` (times ``noise_scale``). ``chunked``: a query on every call
    instead, its first ``r`` actions written under :data:`EXECUTED_KEY` (for a
    :func:`chunked_env`, whose ``MultiAction`` executes them in one step)."""
    cfg = policy.config
    noise = EpisodeNoise(
        cfg.H,
        cfg.model_action_dim,
        seed=seed,
        device=policy.action_low.device,
        scale=noise_scale,
    )
    query = StepsQuery(policy, cfg.fs if fs is None else fs)
    if chunked:
        if not 1 <= replan_steps <= cfg.H:
            raise ValueError(f"replan_steps must be in [1, H={cfg.H}], got {replan_steps!r}")
        first = TensorDictModule(_FirstActions(replan_steps), [CHUNK_KEY], [EXECUTED_KEY])
        return TensorDictSequential(noise, query, first)
    return MultiStepActorWrapper(
        TensorDictSequential(noise, query),
        n_steps=cfg.H,
        replan_interval=replan_steps,
        chunk_keys=[CHUNK_KEY],
    )


def collector_env(env_factory, queue, H: int, action_dim: int, **kwargs) -> TransformedEnv:
    """One collector worker's env: the evaluation env with InitTracker, the chunk primer and
    a StepCounter (the transforms the batched path adds in the main process)."""
    from torchrl_flowvla.policies.actor import chunk_transforms

    env = TransformedEnv(env_factory(queue, **kwargs), chunk_transforms(H, action_dim))
    env.append_transform(StepCounter())
    return env


class _FirstActions(torch.nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.n = int(n)

    def forward(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk[..., : self.n, :]


class ExecuteActions(MultiAction):
    """TorchRL's ``MultiAction`` for exactly ``n`` actions a step: the ``[n, action_dim]``
    actions under ``chunk_key`` are executed one after the other in the parent env,
    stopping at the episode's end, and the last observation is returned. The chunk's spec
    has ``n`` rows (``MultiAction``'s is dynamic), so a ``ParallelEnv`` or a collector can
    preallocate its buffers. Rewards are the last executed step's (``reward_aggregation=
    "last"``; ours are the success flag). On one env with nothing before this transform
    (the evaluator's worker) the chunk runs in a direct loop over the env's ``_step``
    (:meth:`_execute_direct`); anywhere else through ``MultiAction``'s own loop."""

    def __init__(self, n: int, *, chunk_key=EXECUTED_KEY, action_key="action") -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be an int >= 1, got {n!r}")
        super().__init__(
            action_key=action_key,
            chunk_key=chunk_key,
            stack_rewards=False,
            reward_aggregation="last",
        )
        self.n = n

    @property
    def parent(self):
        """The env this transform steps: the base env itself when no transform comes before
        this one (TorchRL's parent is then an empty ``TransformedEnv`` around it, whose
        ``step`` clones each action's input and completes its done flags again)."""
        parent = super().parent
        if isinstance(parent, TransformedEnv) and not len(parent.transform):
            return parent.base_env
        return parent

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        parent = super().parent
        direct = isinstance(parent, TransformedEnv) and not len(parent.transform)
        if not direct or tensordict.batch_dims:
            return super()._inv_call(tensordict)  # TorchRL's loop: any parent, any batch
        return self._execute_direct(parent.base_env, tensordict)

    def _execute_direct(self, env: EnvBase, tensordict: TensorDictBase) -> TensorDictBase:
        """``MultiAction``'s loop for one env stepped directly (the evaluator's worker): the
        first ``n - 1`` actions go to the env's ``_step`` with nothing else done between
        them (no ``EnvBase.step`` wrapper, ``step_mdp`` or per-step reward bookkeeping: the
        intermediate observations are never read), and the last one is left for the outer
        step, as in ``MultiAction``. Where the episode ends inside the chunk, the outer
        step is skipped and its ``next`` is the ending step's output. It returns the same
        tensordicts as TorchRL's loop, entry for entry (``test_the_direct_chunk_loop_*``)."""
        chunk_key, action_key = self.out_keys_inv[0], self.in_keys_inv[0]
        actions = tensordict.get(chunk_key, None)
        if actions is None:
            raise KeyError(f"ExecuteActions expected the chunk under {chunk_key!r}")
        # what MultiAction._step reads after the outer step: the last action's reward
        self._reward_batch_size, self._reward_total = tensordict.batch_size, None
        self._final_active, self._final_global_idx = torch.ones((), dtype=torch.bool), None
        done_spec = env.full_done_spec
        for index in range(actions.shape[0] - 1):
            tensordict.set(action_key, actions[index])
            nxt = env._complete_done(done_spec, env._step(tensordict))
            if nxt.get("done").any():  # the outer step is skipped: its next is this one
                return nxt.set("_step", torch.zeros((), dtype=torch.bool))
        return tensordict.set(action_key, actions[-1])

    def transform_input_spec(self, input_spec):
        action = input_spec["full_action_spec", self.in_keys_inv[0]].clone()
        input_spec = super().transform_input_spec(input_spec)
        nd = input_spec.ndim
        shape = (*action.shape[:nd], self.n, *action.shape[nd:])
        input_spec["full_action_spec", self.out_keys_inv[0]] = action.unsqueeze(nd).expand(shape)
        return input_spec


def chunked_env(env_factory, queue, *, replan: int, **kwargs) -> TransformedEnv:
    """One worker's env executing a query's ``replan`` actions in one step: ``env_factory(
    queue, step_count=True, **kwargs)`` (it counts its own steps, so ``step_count`` is the
    actions executed, not the TorchRL steps) under :class:`ExecuteActions`. Needs no
    ``InitTracker``, primer or ``StepCounter``: the actor queries on every step."""
    return TransformedEnv(env_factory(queue, step_count=True, **kwargs), ExecuteActions(replan))
