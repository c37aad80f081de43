"""Per-query latency: a probe observation, the median wall time of one query at each fs,
and a thread-count context."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_flowvla.envs import TabletopEnv
from torchrl_flowvla.envs.libero import LIBERO_SUITES, make_libero_env
from torchrl_flowvla.policies import FlowVLAPolicy

__all__ = ["probe_observation", "query_latency", "torch_threads"]


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Runs the block with ``torch.set_num_threads(n)`` (None: unchanged), then restores it."""
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def probe_observation(policy: FlowVLAPolicy, suite: str, task: int) -> TensorDictBase:
    """One reset observation of ``suite``/``task`` (a tabletop or a real LIBERO one)
    rendered for ``policy`` (batch ``[1]``)."""
    cfg = policy.config
    wrist = "wrist_image" in cfg.cameras
    if suite in LIBERO_SUITES:
        env = make_libero_env(suite, task, image_size=cfg.image_size, wrist=wrist)
    else:
        env = TabletopEnv(
            suite, task, image_size=cfg.image_size, wrist_camera="wrist" if wrist else None
        )
    try:
        return env.reset().unsqueeze(0)
    finally:
        env.close()


def query_latency(
    policy: FlowVLAPolicy, observation: TensorDictBase, fs: int, *, repeats: int = 20
) -> float:
    """Median wall time in ms of one policy query (encode once + ``fs`` Euler steps) on
    ``observation``, after two warm-up calls, with the threads already set (see
    :func:`torch_threads`). A report, never an assertion."""
    for _ in range(2):
        policy(observation.clone(), fs=fs)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        policy(observation.clone(), fs=fs)
        if observation.device is not None and observation.device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return 1000 * float(np.median(times))
