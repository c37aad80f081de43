"""The roofline of a closed-loop evaluation episode: where an episode's time goes, per part.

Measured side by side in one run, one process, one torch thread, ``replan`` r:

- ``physics``: the dm_control task stepping alone (10 substeps, the action mapping, the
  success predicate), no pixels;
- ``renders``: both 64x64 cameras drawn (llvmpipe under EGL), per step;
- ``env wrapper``: ``TabletopEnv`` and TorchRL's ``step_and_maybe_reset`` with the rendering
  stubbed, minus physics;
- ``policy``: one query (encode + fs Euler steps, batch 1) every r steps, per step;
- ``evaluator``: the evaluator's loop (one in-process worker, the policy in the loop, every
  step rendered, with ``render_every=r``, and with ``render_every=r`` and a query's r
  actions in one TorchRL step, ``chunk_steps``), minus the parts above: its bookkeeping.

Each part's share of an evaluator step, and episodes per second per core for an episode of
``episode_steps`` steps (the mean length of a committed cell: ``cell=PATH`` reads it).

    python benchmarks/episode_roofline.py [checkpoint=PATH cell=PATH steps=1000 fs=[1,10]]
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs import TabletopEnv
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.evaluation.actors import make_eval_actor, make_eval_workers
from torchrl_flowvla.evaluation.latency import probe_observation, query_latency, torch_threads
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy

WARMUP = 50


def _policy(checkpoint: str | None) -> FlowVLAPolicy:
    if checkpoint:
        return load_policy(checkpoint)
    from torchrl_flowvla.components.encoders import WordTokenizer
    from torchrl_flowvla.envs import get_task

    vocab = WordTokenizer.build_vocab([get_task("goal", t).instruction for t in range(10)])
    torch.manual_seed(0)  # the cpu preset's shape (0.28M parameters), untrained
    return FlowVLAPolicy(FlowVLAConfig(encoder_width=16, tokens_per_camera=16, d_model=64,
                                       depth=3, heads=4, mlp_dim=256, vocab=vocab))  # fmt: skip


def _timed(fn, steps: int) -> float:
    """Seconds per call of ``fn`` over ``steps`` calls, after ``WARMUP``."""
    for _ in range(WARMUP):
        fn()
    return _timed_once(fn, steps)


def env_parts(steps: int) -> dict[str, float]:
    """Seconds per step of physics, of both renders, and of the env with rendering stubbed."""
    env = TabletopEnv("goal", 0)
    env.reset()
    rng = np.random.default_rng(0)
    physics = _timed(lambda: env.dm_env.step(rng.uniform(-1, 1, 4)), steps)
    renders = _timed(lambda: (env.render("agentview"), env.render("wrist")), steps)
    frame = env.render("agentview")
    env.render = lambda camera: frame
    td = {"td": env.reset()}
    actions = torch.rand(steps + WARMUP, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    k = iter(range(10**9))

    def step():
        td["td"]["action"] = actions[next(k) % len(actions)]
        td["td"] = env.step_and_maybe_reset(td["td"])[1]

    stubbed = _timed(step, steps)
    env.close()
    return {"physics": physics, "renders": renders, "env_stubbed": stubbed}


def evaluator_step(policy, steps: int, fs: int, replan: int, render_every, chunked=False) -> float:
    """Seconds per env step of the batched evaluator's loop, one in-process worker
    (``chunked``: a query's ``replan`` actions in one TorchRL step; ``steps`` counts those)."""
    with tempfile.TemporaryDirectory() as root:
        jobs = [("goal", (k // 50) % 10, k % 50) for k in range(10_000)]
        env = make_eval_workers(
            policy,
            EpisodeQueue(root, jobs),
            1,
            render_every=render_every,
            chunked=replan if chunked else None,
        )
        actor = make_eval_actor(policy, replan, fs=fs, seed=0, chunked=chunked)
        state = {"td": env.reset(), "actions": 0}

        def step():
            out, state["td"] = env.step_and_maybe_reset(actor(state["td"]))
            if chunked:
                count = out.get(("next", "step_count")) - out.get("step_count")
                state["actions"] += int(count.sum())

        if not chunked:
            seconds = _timed(step, steps)
        else:  # as many env actions as the unchunked measure, in about steps / r calls
            calls = max(1, steps // replan)
            for _ in range(WARMUP // replan + 1):
                step()
            state["actions"] = 0
            seconds = _timed_once(step, calls) * calls / state["actions"]
        env.close()
    return seconds


def _timed_once(fn, calls: int) -> float:
    """Seconds per call of ``fn`` over ``calls`` calls, no warm-up."""
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls


def main() -> None:
    args = script_options(
        {"checkpoint": None, "cell": None, "steps": 1000, "fs": [1, 10], "replan": 10,
         "episode_steps": 100},
        __doc__,
    )  # fmt: skip
    if args.steps < 1:
        raise SystemExit(f"steps must be >= 1, got {args.steps}")
    episode_steps = float(args.episode_steps)
    if args.cell:
        path = Path(args.cell)
        path = path / "episodes.jsonl" if path.is_dir() else path
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        episode_steps = float(np.mean([r["steps"] for r in rows if r["fs"] == min(args.fs)]))
    policy = _policy(args.checkpoint)
    r = int(args.replan)
    with torch_threads(1):
        parts = env_parts(args.steps)
        probe = probe_observation(policy, "goal", 0)
        table = []
        for fs in args.fs:
            query = query_latency(policy, probe, int(fs), repeats=50) / 1000
            for every, chunked in ((None, False), (r, False), (r, True)):
                total = evaluator_step(policy, args.steps, int(fs), r, every, chunked)
                render = parts["renders"] / (1 if every is None else r)
                wrapper = max(parts["env_stubbed"] - parts["physics"], 0.0)
                shares = {"physics": parts["physics"], "renders": render, "env wrapper": wrapper,
                          "policy": query / r}  # fmt: skip
                shares["evaluator bookkeeping"] = max(total - sum(shares.values()), 0.0)
                table.append((fs, every, chunked, total, shares))
    print(f"policy {policy.num_parameters() / 1e6:.2f}M parameters, r={r}, {args.steps} steps "
          f"per measure, one thread; an episode of {episode_steps:.1f} steps\n")  # fmt: skip
    names = ["physics", "renders", "env wrapper", "policy", "evaluator bookkeeping"]
    print("| fs | renders | ms per step | " + " | ".join(names) + " | episodes/s per core |")
    print("|---|---|---|" + "---|" * len(names) + "---|")
    for fs, every, chunked, total, shares in table:
        cells = " | ".join(f"{1000 * shares[n]:.2f} ({100 * shares[n] / total:.0f}%)"
                           for n in names)  # fmt: skip
        how = "every step" if every is None else f"every {every}th"
        how += ", chunked" if chunked else ""
        print(f"| {fs} | {how} | {1000 * total:.2f} | {cells} | "
              f"{1 / (total * episode_steps):.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
