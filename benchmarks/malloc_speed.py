"""A training step with glibc's allocator as it starts against tuned (``tune_malloc``), in one run.

The allocator's thresholds are a process's own, and once fixed they stay fixed, so the two
settings cannot be stepped in turn in one process as ``step_speed.py paired=true`` does.
Instead each round spawns one fresh process per setting (the order alternating from round
to round), each building the cpu-preset policy, stepping it ``warmup`` times, then timing
``steps`` AdamW steps of every mode on the same pre-drawn batches, and counting the minor
page faults of the timed steps. A mode's ratio is the geometric mean over the rounds of
its per-round median step time untuned over tuned, with a 95% bootstrap interval and an
exact sign test over the rounds. The losses are compared too: a block's address never
changes what is computed, so they must be equal.

    python benchmarks/malloc_speed.py data=/tmp/demos_s2_dart01 rounds=6 steps=40
    python benchmarks/malloc_speed.py data=D "modes=[fp32,bf16+fused_adamw]" threads=1
"""

from __future__ import annotations

import math
import multiprocessing as mp
import platform
import resource
import statistics
import time

import torch
from step_speed import MODES, make_mode

from torchrl_flowvla.cli import REQUIRED, script_options
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.evaluation.statistics import mcnemar_exact, paired_bootstrap
from torchrl_flowvla.training.host import tune_malloc


def child(data: str, modes: list[str], tuned: bool, steps: int, warmup: int, threads: int):
    """One process's measure: ``{mode: (median step s, minor faults per step, losses)}``."""
    if tuned and not tune_malloc():
        raise RuntimeError("tune_malloc() did not apply (not glibc, or MALLOC_* set)")
    torch.set_num_threads(threads)
    demos = TabletopDemos(data)
    loader = demos.chunk_loader(10, 64, seed=0)
    batches = [loader.sample() for _ in range(warmup + steps)]
    out = {}
    for mode in modes:
        step, own, _ = make_mode(demos, {}, mode, batches, own_draws=True)
        for batch in own[:warmup]:
            step(batch)
        times, losses = [], []
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for batch in own[warmup:]:
            t0 = time.perf_counter()
            losses.append(step(batch))
            times.append(time.perf_counter() - t0)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        out[mode] = (statistics.median(times), faults / steps, losses)
    return out


def main():
    args = script_options(
        {"data": REQUIRED, "modes": ["fp32", "bf16+fused_adamw"], "rounds": 6, "steps": 40,
         "warmup": 4, "threads": 1},
        __doc__,
    )  # fmt: skip
    parts = {p for m in args.modes for p in m.split("+")}
    if sorted(parts - set(MODES)):
        raise SystemExit(f"unknown modes {sorted(parts - set(MODES))}; {list(MODES)}")
    for name in ("rounds", "steps", "warmup", "threads"):
        if getattr(args, name) < 1:
            raise SystemExit(f"{name} must be >= 1, got {getattr(args, name)}")
    TabletopDemos(args.data)  # a bad path is refused here, before any process starts
    ctx = mp.get_context("spawn")
    runs = {False: [], True: []}
    with ctx.Pool(1, maxtasksperchild=1) as pool:  # a fresh process for every measure
        for r in range(args.rounds):
            for tuned in (False, True) if r % 2 == 0 else (True, False):
                task = (args.data, list(args.modes), tuned, args.steps, args.warmup, args.threads)
                runs[tuned].append(pool.apply(child, task))
                print(f"round {r + 1}/{args.rounds}, {'tuned' if tuned else 'default'}: "
                      + ", ".join(f"{m} {v[0] * 1e3:.1f} ms" for m, v in runs[tuned][-1].items()),
                      flush=True)  # fmt: skip
    print(
        f"\ntorch {torch.__version__}, {args.threads} thread(s), batch 64, {args.steps} timed "
        f"steps per process, {args.rounds} rounds, {platform.processor() or platform.machine()}"
    )
    print(
        "| mode | default ms | tuned ms | tuned vs default (95% CI) | rounds faster / slower "
        "| sign test p | minor faults / step, default and tuned | losses equal |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mode in args.modes:
        base = [run[mode][0] for run in runs[False]]
        tuned = [run[mode][0] for run in runs[True]]
        diff = [math.log(a) - math.log(b) for a, b in zip(base, tuned, strict=True)]
        boot = paired_bootstrap([0.0] * len(diff), diff)
        pairs = list(zip(base, tuned, strict=True))
        sign = mcnemar_exact([b > a for a, b in pairs], [b < a for a, b in pairs])
        faults = [statistics.mean(run[mode][1] for run in runs[k]) for k in (False, True)]
        equal = all(a[mode][2] == b[mode][2] for a, b in zip(runs[False], runs[True], strict=True))
        print(
            f"| {mode} | {statistics.median(base) * 1e3:.1f} | {statistics.median(tuned) * 1e3:.1f} "
            f"| {math.exp(boot['mean']):.3f}x ({math.exp(boot['low']):.3f}-{math.exp(boot['high']):.3f}) "
            f"| {sign['b01']} / {sign['b10']} | {sign['p_value']:.2g} | {faults[0]:.0f} / {faults[1]:.0f} "
            f"| {'yes' if equal else 'NO'} |"
        )  # fmt: skip
    print("\nEach mode against the first, per setting (the geometric mean over the rounds of the "
          "per-round median step-time ratio):")  # fmt: skip
    first = args.modes[0]
    for tuned in (False, True):
        cells = []
        for mode in args.modes[1:]:
            logs = [math.log(run[first][0] / run[mode][0]) for run in runs[tuned]]
            cells.append(f"{mode} {math.exp(statistics.mean(logs)):.3f}x")
        print(f"- {'tuned' if tuned else 'default'}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
