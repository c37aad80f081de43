"""Real LIBERO step time: stock robosuite rendering against ``fast_render=True``.

Run it in the LIBERO environment (``bash scripts/setup_libero.sh``)::

    .venv-libero/bin/python benchmarks/libero_step.py [suite=spatial] [size=64] [steps=20]

Times ``env.step`` (physics, both cameras, the 8-D state) of the two envs round-robin, one
step of each per round, so a slow moment of a noisy machine hits both alike, and prints the
median ms per step and their ratio, plus the bare physics of one control step (robosuite's
25 substeps).
"""

from __future__ import annotations

import statistics
import time

import torch

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.envs.libero import make_libero_env


def main() -> None:
    args = script_options({"suite": "spatial", "task": 0, "size": 64, "steps": 20}, __doc__)
    if args.steps < 3:
        raise SystemExit(f"steps must be >= 3, got {args.steps}")
    envs = {
        fast: make_libero_env(
            args.suite, args.task, image_size=args.size, fast_render=fast, init_state_mode="fixed"
        )  # fmt: skip
        for fast in (False, True)
    }
    tds = {fast: env.reset().set("action", torch.zeros(7)) for fast, env in envs.items()}
    times = {False: [], True: []}
    for _ in range(args.steps):
        for fast, env in envs.items():
            start = time.perf_counter()
            env.step(tds[fast])
            times[fast].append(time.perf_counter() - start)
    sim = envs[False]._env.env.sim
    start = time.perf_counter()
    for _ in range(25 * args.steps):
        sim.step()
    physics = (time.perf_counter() - start) / args.steps
    stock, fast = (1e3 * statistics.median(times[k]) for k in (False, True))
    print(f"{args.suite} task {args.task}, {args.size}x{args.size} cameras, {args.steps} rounds")
    print(f"  stock render: {stock:.1f} ms/step; fast_render: {fast:.1f} ms/step; "
          f"speedup {stock / fast:.2f}x; physics alone {1e3 * physics:.1f} ms/step")  # fmt: skip


if __name__ == "__main__":
    main()
