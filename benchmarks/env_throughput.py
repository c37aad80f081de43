"""Tabletop env throughput: env steps/s with both cameras, beside its physical limits.

Measured side by side in one run (these machines are noisy, so compare the ratios):

- ``physics`` (each measure in fresh processes): the dm_control task stepping alone (10 substeps per control step, the
  action mapping and the success predicate), no rendering;
- ``render``: a raw ``mujoco.Renderer`` loop drawing both cameras, no physics;
- ``env x1``: ``TabletopEnv.step`` with both cameras, one process;
- ``env x1, rendering stubbed``: the same with a constant frame, so its gap to ``physics`` is
  the per-step cost of the env wrapper and TorchRL's ``step_and_maybe_reset``;
- ``env x2``: two independent processes at once (steps/s per process, and total);
- ``MultiSyncCollector x2``: the demo writer's setup (one env per worker).

    python benchmarks/env_throughput.py steps=2000 image_size=64
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np
import torch

from torchrl_flowvla.cli import script_options

WARMUP = 100


def _env(suite: str, task: int, image_size: int):
    from torchrl_flowvla.envs import make_env

    return make_env(suite, task, image_size=image_size)


def physics_steps_per_s(suite, task, steps) -> float:
    env = _env(suite, task, 64)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(WARMUP):
        env.dm_env.step(rng.uniform(-1, 1, 4))
    start = time.perf_counter()
    for _ in range(steps):
        env.dm_env.step(rng.uniform(-1, 1, 4))
    return steps / (time.perf_counter() - start)


def render_frames_per_s(suite, task, steps, image_size) -> float:
    env = _env(suite, task, image_size)
    env.reset()
    for _ in range(WARMUP):
        env.render("agentview")
    start = time.perf_counter()
    for _ in range(steps):
        env.render("agentview")
        env.render("wrist")
    return steps / (time.perf_counter() - start)


def env_steps_per_s(suite, task, steps, image_size, stub_render=False) -> float:
    env = _env(suite, task, image_size)
    if stub_render:  # the same frame every step: times the env without its rendering
        frame = env.render("agentview")
        env.render = lambda camera: frame
    torch.manual_seed(0)
    actions = torch.rand(WARMUP + steps, 4) * 2 - 1  # drawn up front: time the env only
    td = env.reset()
    for i in range(WARMUP + steps):
        if i == WARMUP:
            start = time.perf_counter()
        td["action"] = actions[i]
        _, td = env.step_and_maybe_reset(td)
    return steps / (time.perf_counter() - start)


def _worker(fn, args, queue) -> None:
    torch.set_num_threads(1)
    queue.put(fn(*args))


def in_processes(fn, args_list) -> list[float]:
    """Runs ``fn(*args)`` in one fresh process per entry of ``args_list``, all at once."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(fn, args, queue)) for args in args_list]
    for p in procs:
        p.start()
    rates = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return rates


def collector_steps_per_s(suite, steps, image_size) -> float:
    from functools import partial

    from torchrl.collectors import MultiSyncCollector

    from torchrl_flowvla.data.tabletop_demos import copy_expert_action
    from torchrl_flowvla.envs import TabletopEnv

    policy = copy_expert_action
    factories = [
        partial(TabletopEnv, suite, i, image_size=image_size, expert=True) for i in range(2)
    ]
    batch = 200
    collector = MultiSyncCollector(
        factories, policy, frames_per_batch=batch, total_frames=batch * (steps // batch + 3)
    )
    n, start = 0, None
    for i, data in enumerate(collector):
        if i == 2:  # skip the start-up batches
            start = time.perf_counter()
        elif start is not None:
            n += data.numel()
    rate = n / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def main() -> None:
    args = script_options({"steps": 2000, "image_size": 64, "suite": "goal", "task": 0}, __doc__)
    if args.steps < 100:
        raise SystemExit(f"steps must be >= 100, got {args.steps}")
    s, t, n, size = args.suite, args.task, args.steps, args.image_size
    torch.set_num_threads(1)
    # each measure runs in fresh processes, so none inherits another's GL contexts
    (phys,) = in_processes(physics_steps_per_s, [(s, t, n)])
    (render,) = in_processes(render_frames_per_s, [(s, t, n, size)])
    (env1,) = in_processes(env_steps_per_s, [(s, t, n, size)])
    (stub,) = in_processes(env_steps_per_s, [(s, t, n, size, True)])
    print(f"measured 1 process ({env1:.0f} steps/s); now 2 processes", flush=True)
    env2 = in_processes(env_steps_per_s, [(s, t, n, size), (s, t + 1, n, size)])
    print("measured 2 processes; now the collector", flush=True)
    coll = collector_steps_per_s(s, n, size)
    rows = [
        ("physics (no pixels)", phys, ""),
        (f"render, 2 cameras {size}x{size}", render, ""),
        (f"env x1, 2 cameras {size}x{size}", env1, ""),
        ("env x1, rendering stubbed", stub, ""),
        ("env x2, per process", float(np.mean(env2)), f"{np.mean(env2) / env1:.2f} of x1"),
        ("env x2, total", float(np.sum(env2)), f"{np.sum(env2) / env1:.2f}x of x1"),
        ("MultiSyncCollector x2, total", coll, f"{coll / env1:.2f}x of x1"),
    ]
    print(f"suite {s}/{t}, {n} steps each, torch threads 1")
    print(f"{'measure':34s} {'steps/s':>9s}  ratio")
    for name, rate, ratio in rows:
        print(f"{name:34s} {rate:9.0f}  {ratio}")
    budget = 1e3 / phys + 1e3 / render
    overhead = 1e3 / stub - 1e3 / phys  # ms per step of the wrapper and TorchRL
    step_ms = 1e3 / env1
    print(
        f"physics + render alone predict {1e3 / budget:.0f} steps/s; "
        f"the env reaches {env1 / (1e3 / budget):.2f} of that (env/budget ratio)"
    )
    print(
        f"per-step cost outside physics and rendering: {overhead:.2f} ms of a {step_ms:.2f} ms "
        f"step; the env reaches {1 - overhead / step_ms:.2f} of an overhead-free env"
    )


if __name__ == "__main__":
    main()
