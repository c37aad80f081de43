"""Closed-loop evaluation throughput: env steps/s with the policy in the loop, against the
same workers stepping a constant action. Everything is measured side by side in one run
(these machines are noisy, so compare the ratios):

- ``raw xW``: the evaluator's envs (a ``ParallelEnv`` of W spawned workers, one in-process
  env for W=1) stepped with a constant action through ``step_and_maybe_reset``;
- ``eval xW, fs=F``: the evaluator's loop, ``make_eval_actor(policy, r)`` (seeded episode
  noise, then the policy batched across the workers) at ``fs=F``;
- ``MultiSyncCollector xW``: the same policy and envs run by TorchRL's collector, one
  policy copy per worker process (no batching across workers).

Reported: eval/raw (the target is >= 0.8), the scaling from 1 to 2 workers, fs=10 against
fs=1, and the collector against the ParallelEnv loop.

    python benchmarks/eval_throughput.py --checkpoint PATH --steps 1000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from functools import partial

import torch

import torchrl_flowvla  # noqa: F401  (sets MUJOCO_GL)
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.evaluation.closed_loop import (
    make_eval_actor,
    make_eval_env,
    make_eval_workers,
    torch_threads,
)
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy

WARMUP = 50


def _policy(checkpoint: str | None) -> FlowVLAPolicy:
    if checkpoint:
        return FlowVLAPolicy.from_checkpoint(checkpoint)
    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.envs import get_task

    vocab = WordTokenizer.build_vocab([get_task("goal", t).instruction for t in range(10)])
    torch.manual_seed(0)  # the cpu preset's shape (0.28M parameters), untrained
    return FlowVLAPolicy(
        FlowVLAConfig(
            encoder_width=16,
            tokens_per_camera=16,
            d_model=64,
            depth=3,
            heads=4,
            mlp_dim=256,
            vocab=vocab,
        )
    )


def _jobs(n: int) -> list:
    return [("goal", k % 10, (k // 10) % 50) for k in range(n)]


def steps_per_s(policy, workers: int, steps: int, *, fs: int | None) -> float:
    """Env steps/s summed over the workers; ``fs=None`` steps a constant action."""
    with tempfile.TemporaryDirectory() as root:
        env = make_eval_workers(policy, EpisodeQueue(root, _jobs(10_000)), workers)
        actor = make_eval_actor(policy, 10, seed=0)
        if fs is not None:
            policy.fs = fs
        td = env.reset()
        zero = torch.zeros(*env.batch_size, 4)
        for k in range(WARMUP + steps):
            if k == WARMUP:
                start = time.perf_counter()
            if fs is None:
                td.set("action", zero)
            else:
                td = actor(td)
            _, td = env.step_and_maybe_reset(td)
        rate = steps * workers / (time.perf_counter() - start)
        env.close()
    return rate


def collector_steps_per_s(policy, workers: int, steps: int) -> float:
    from torchrl.collectors import MultiSyncCollector

    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000))
        make = partial(_collector_env, queue, policy.config.H, policy.config.action_dim)
        actor = make_eval_actor(policy, 10, seed=0)
        frames = 200 * workers
        collector = MultiSyncCollector(
            [make] * workers,
            actor,
            frames_per_batch=frames,
            total_frames=-1,
        )
        it = iter(collector)
        next(it)  # warm-up batch (worker start-up)
        start = time.perf_counter()
        done = 0
        while done < steps * workers:
            done += next(it).numel()
        rate = done / (time.perf_counter() - start)
        collector.shutdown()
    return rate


def _collector_env(queue, H, action_dim):
    import torch as _torch
    from torchrl.data import Composite, Unbounded
    from torchrl.envs import Compose, InitTracker, StepCounter, TensorDictPrimer, TransformedEnv

    _torch.set_num_threads(1)
    primer = TensorDictPrimer(
        Composite(
            {
                ("vla_action", "chunk"): Unbounded((H, action_dim)),
                "counter": Unbounded((1,), dtype=_torch.int32),
            }
        ),
        expand_specs=True,
    )
    return TransformedEnv(make_eval_env(queue), Compose(InitTracker(), primer, StepCounter()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoint", default=None, help="a policy.pt (default: untrained, cpu shape)"
    )
    parser.add_argument("--steps", type=int, default=1000, help="env steps per worker per measure")
    parser.add_argument("--no-collector", action="store_true")
    args = parser.parse_args()
    policy = _policy(args.checkpoint)
    rates = {}
    with torch_threads(1):
        for w in (1, 2):
            rates[f"raw x{w}"] = steps_per_s(policy, w, args.steps, fs=None)
            rates[f"eval x{w}, fs=1"] = steps_per_s(policy, w, args.steps, fs=1)
            rates[f"eval x{w}, fs=10"] = steps_per_s(policy, w, args.steps, fs=10)
        if not args.no_collector:
            rates["MultiSyncCollector x2, fs=1"] = collector_steps_per_s(policy, 2, args.steps)
    print(
        f"policy: {policy.num_parameters() / 1e6:.2f}M parameters, r=10, H={policy.config.H}, "
        f"{args.steps} steps per worker per measure, 1 torch thread in the main process\n"
    )
    print("| setup | env steps/s (all workers) |\n|---|---|")
    for name, rate in rates.items():
        print(f"| {name} | {rate:.0f} |")
    print("\n| ratio | value |\n|---|---|")
    for w in (1, 2):
        print(
            f"| eval x{w} fs=1 / raw x{w} | {rates[f'eval x{w}, fs=1'] / rates[f'raw x{w}']:.2f} |"
        )
        print(
            f"| eval x{w} fs=10 / eval x{w} fs=1 | "
            f"{rates[f'eval x{w}, fs=10'] / rates[f'eval x{w}, fs=1']:.2f} |"
        )
    print(f"| raw x2 / raw x1 | {rates['raw x2'] / rates['raw x1']:.2f} |")
    print(f"| eval x2 / eval x1 (fs=1) | {rates['eval x2, fs=1'] / rates['eval x1, fs=1']:.2f} |")
    if "MultiSyncCollector x2, fs=1" in rates:
        print(
            f"| MultiSyncCollector x2 / eval x2 (fs=1) | "
            f"{rates['MultiSyncCollector x2, fs=1'] / rates['eval x2, fs=1']:.2f} |"
        )


if __name__ == "__main__":
    main()
