"""Closed-loop evaluation throughput: env steps/s with the policy in the loop (fs=1 and
fs=10, r=10), against the same workers stepping a constant action ("raw"), for both
evaluator backends. Everything is measured side by side in one run (these machines are
noisy, so compare the ratios):

- ``batched``: lockstep workers (a spawned ``ParallelEnv``; one in-process env for 1
  worker), the policy queried in this process, batched across the workers;
- ``collector``: ``MultiAsyncCollector``, each worker runs its env and its own policy copy
  (``collector_sync=true``: only that against the ``MultiSyncCollector`` it replaced and the
  floor, the chunked fs=1 measure, in interleaved rounds).

Each policy measure runs twice: rendering every step, and rendering only on the policy's
query steps (``render_every=10``, the evaluator's ``skip_renders`` default). Reported:
fs=1 / raw (raw renders every step), fs=10 / fs=1, the same with skipped renders, the
scaling from 1 to 2 workers, and the collector against the batched backend. Then each
backend against its floor: the bare env (no TorchRL transforms, no ``SerialEnv`` or
``ParallelEnv``, no collector) and the same policy calls (a batch-1 query every 10 steps)
in a plain loop, one process per worker, both cores busy at 2 workers: the evaluator's
machinery is what separates a backend from its floor. The floor steps its env through
TorchRL's ``EnvBase.step_and_maybe_reset`` one action at a time; the chunked evaluator
(``chunk_steps``) steps a chunk's first ``r - 1`` actions straight through the env's
``_step``, so it can run above its floor.

    python benchmarks/eval_throughput.py checkpoint=PATH steps=1000 rounds=3 [round_trip=true]
    python benchmarks/eval_throughput.py checkpoint=PATH steps=1500 rounds=3 collector_sync=true
    python benchmarks/eval_throughput.py checkpoint=PATH steps=3000 lockstep=true
    python benchmarks/eval_throughput.py checkpoint=PATH steps=3000 rounds=2 async_pool=true
"""

from __future__ import annotations

import statistics
import tempfile
import time
from functools import partial

import torch

from torchrl_flowvla.cli import script_options
from torchrl_flowvla.compat import shutdown_collector
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.evaluation.actors import make_eval_actor, make_eval_env, make_eval_workers
from torchrl_flowvla.evaluation.backends import COLLECTOR_QUERIES, COLLECTOR_T
from torchrl_flowvla.evaluation.latency import torch_threads
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.modules import CHUNK_KEY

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
    """The evaluator's order: 50 init states of one task, then the next task."""
    return [("goal", (k // 50) % 10, k % 50) for k in range(n)]


class _ZeroAction(torch.nn.Module):
    def forward(self, state):
        return torch.zeros(*state.shape[:-1], 4)


def _actions(step) -> int:
    """Env actions one TorchRL step executed, over all workers (``MultiAction``: up to r)."""
    return int((step.get(("next", "step_count")) - step.get("step_count")).sum())


def batched_steps_per_s(
    policy,
    workers: int,
    steps: int,
    *,
    fs: int | None,
    render_every: int | None = None,
    chunked: bool = False,
) -> float:
    """The batched backend: lockstep workers (``ParallelEnv``; one in-process env for 1),
    the policy in this process. Env steps/s over all workers; ``fs=None``: constant action;
    ``chunked``: each TorchRL step executes a query's 10 actions (``chunk_steps``)."""
    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000))
        env = make_eval_workers(
            policy, queue, workers, render_every=render_every, chunked=10 if chunked else None
        )
        actor = make_eval_actor(policy, 10, fs=fs, seed=0, chunked=chunked)
        td = env.reset()
        zero = torch.zeros(*env.batch_size, 4)
        done, start = 0, None
        while done < (WARMUP + steps) * workers:
            if start is None and done >= WARMUP * workers:
                start, done0 = time.perf_counter(), done
            if fs is None:
                td.set("action", zero)
            else:
                td = actor(td)
            step, td = env.step_and_maybe_reset(td)
            done += _actions(step) if chunked else workers
        rate = (done - done0) / (time.perf_counter() - start)
        env.close()
    return rate


def collector_steps_per_s(
    policy,
    workers: int,
    steps: int,
    *,
    fs: int | None,
    render_every: int | None = None,
    chunked: bool = False,
    synchronous: bool = False,
) -> float:
    """The collector backend: ``MultiAsyncCollector`` (``synchronous``: the
    ``MultiSyncCollector`` it replaced), env and policy copy in each worker; ``chunked``:
    each TorchRL step executes a query's 10 actions; the evaluator's batch sizes."""
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import MultiAsyncCollector, MultiSyncCollector

    from torchrl_flowvla.evaluation.actors import chunked_env, collector_env

    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000))
        kw = {"render_every": render_every} if render_every else {}
        if chunked:
            make = partial(chunked_env, make_eval_env, queue, replan=10, **kw)
        else:
            make = partial(collector_env, make_eval_env, queue, policy.config.H, 4, **kw)
        if fs is None:
            actor = TensorDictModule(_ZeroAction(), [("observation", "state")], ["action"])
        else:
            actor = make_eval_actor(policy, 10, fs=fs, seed=0, chunked=chunked)
        per_worker = COLLECTOR_QUERIES if chunked else COLLECTOR_T  # the evaluator's batches
        cls = MultiSyncCollector if synchronous else MultiAsyncCollector
        collector = cls(
            [make] * workers,
            actor,
            frames_per_batch=per_worker * (workers if synchronous else 1),
            total_frames=-1,
        )
        it = iter(collector)
        for _ in range(1 if synchronous else workers):
            next(it)  # worker start-up
        start = time.perf_counter()
        done = 0
        while done < steps * workers:
            batch = next(it)
            done += _actions(batch) if chunked else batch.numel()
        rate = done / (time.perf_counter() - start)
        shutdown_collector(collector)
    return rate


def _floor_worker(args) -> float:
    """One process of :func:`floor_steps_per_s`: its own env and policy copy, on every second
    job of the evaluator's order from ``offset`` (at one worker too: init states 0, 2, 4, ...
    of a task), so each process runs the same job stream whether one or two run."""
    policy, steps, fs, render_every, offset = args
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000)[offset::2])
        env = make_eval_env(queue, image_size=policy.config.image_size, render_every=render_every)
        td = env.reset()
        chunk, k = None, 0
        for n in range(WARMUP + steps):
            if n == WARMUP:
                start = time.perf_counter()
            if chunk is None or k == 10:  # a query on the reset observation and every r=10
                with torch.no_grad():
                    chunk = policy(td.unsqueeze(0), fs=fs).get(CHUNK_KEY)[0]
                k = 0
            td.set("action", chunk[k])
            k += 1
            step, td = env.step_and_maybe_reset(td)
            if bool(step.get(("next", "done"))):
                chunk = None  # a new episode: query its reset observation
        rate = steps / (time.perf_counter() - start)
        env.close()
    return rate


def floor_steps_per_s(
    policy, workers: int, steps: int, *, fs: int, render_every: int | None = None
) -> float:
    """The floor the evaluator is measured against: ``workers`` processes at once, each a
    bare env (no TorchRL transforms, no ``SerialEnv``/``ParallelEnv``, no collector) and the
    same policy calls (a batch-1 query every 10 steps), in a plain loop. Steps/s over all."""
    import multiprocessing

    jobs = [(policy, steps, fs, render_every, w) for w in range(workers)]
    if workers == 1:
        return _floor_worker(jobs[0])
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        return sum(pool.map(_floor_worker, jobs))


def lockstep_parts(policy, workers: int, steps: int, *, fs: int) -> dict:
    """The batched backend's lockstep cycle against the floor's, in ms (chunked, rendering on
    query steps): per TorchRL step of ``workers`` workers, the actor's wall time (the policy
    at batch ``workers``), the step's wall time (the workers' chunks of 10 actions and
    ``ParallelEnv``'s exchange) and this process's CPU time in the step; and in one process
    the floor's cycle: the policy at batch 1 and the bare env's 10 actions. The cycle is
    serial (the workers wait for the policy, the policy for the workers), so the batched
    backend runs at ``(policy_1 + env) / (actor + step)`` of the floor, and at most
    ``(policy_1 + env) / (actor + env)`` with a free exchange."""
    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000))
        env = make_eval_workers(policy, queue, workers, render_every=10, chunked=10)
        actor = make_eval_actor(policy, 10, fs=fs, seed=0, chunked=True)
        td = env.reset()
        parts: dict[str, list[float]] = {"actor": [], "step": [], "step_cpu": []}
        for n in range(WARMUP + steps // 10):
            t0 = time.perf_counter()
            td = actor(td)
            t1, c1 = time.perf_counter(), time.process_time()
            _, td = env.step_and_maybe_reset(td)
            t2, c2 = time.perf_counter(), time.process_time()
            if n >= WARMUP:
                parts["actor"].append(t1 - t0)
                parts["step"].append(t2 - t1)
                parts["step_cpu"].append(c2 - c1)
        env.close()
        out = {k: 1000 * statistics.median(v) for k, v in parts.items()}
        queue = EpisodeQueue(root + "/floor", _jobs(10_000)[::2])
        bare = make_eval_env(queue, image_size=policy.config.image_size, render_every=10)
        td = bare.reset()
        query, chunk_ms = [], []
        for n in range(WARMUP + steps // 10):
            t0 = time.perf_counter()
            with torch.no_grad():
                chunk = policy(td.unsqueeze(0), fs=fs).get(CHUNK_KEY)[0]
            t1 = time.perf_counter()
            for k in range(10):
                td.set("action", chunk[k])
                step, td = bare.step_and_maybe_reset(td)
                if bool(step.get(("next", "done"))):
                    break
            if n >= WARMUP:
                query.append(t1 - t0)
                chunk_ms.append((time.perf_counter() - t1) / (k + 1) * 10)
        bare.close()
    out["policy_1"] = 1000 * statistics.median(query)
    out["env"] = 1000 * statistics.median(chunk_ms)
    floor = out["policy_1"] + out["env"]
    out["predicted"] = floor / (out["actor"] + out["step"])
    out["ceiling"] = floor / (out["actor"] + out["env"])
    return out


def async_pool_steps_per_s(policy, workers: int, steps: int, *, fs: int) -> float:
    """TorchRL's ``AsyncEnvPool`` (multiprocessing) of chunked workers rendering on query
    steps, the policy queried in this process on whichever workers are ready (``min_get=1``)
    and sent straight back: the batched backend without its lockstep. Env steps/s."""
    from torchrl.envs import AsyncEnvPool

    from torchrl_flowvla.evaluation.actors import chunked_env

    with tempfile.TemporaryDirectory() as root:
        queue = EpisodeQueue(root, _jobs(10_000))
        make = partial(
            chunked_env, make_eval_env, queue, replan=10, render_every=10,
            image_size=policy.config.image_size,
        )  # fmt: skip
        pool = AsyncEnvPool([make] * workers, backend="multiprocessing", exchange="auto")
        actor = make_eval_actor(policy, 10, fs=fs, seed=0, chunked=True)
        with torch.no_grad():
            pool.async_step_and_maybe_reset_send(actor(pool.reset()))
            queries, done, start = 0, 0, None
            while done < steps * workers:
                if start is None and queries >= WARMUP * workers:
                    start, done = time.perf_counter(), 0
                step, nxt = pool.async_step_and_maybe_reset_recv(min_get=1)
                queries += step.shape[0]
                done += _actions(step)
                pool.async_step_and_maybe_reset_send(actor(nxt))
            rate = done / (time.perf_counter() - start)
            pool.async_step_and_maybe_reset_recv(min_get=workers)
        print(f"  (AsyncEnvPool exchange: {pool.resolved_exchange})")
        pool.close()
    return rate


def _plain_env():
    from torchrl_flowvla.envs import TabletopEnv

    return TabletopEnv("goal", 0)


def _textless_env():
    from torchrl.envs import ExcludeTransform, TransformedEnv

    return TransformedEnv(_plain_env(), ExcludeTransform("language_instruction"))


def round_trip_steps_per_s(kind: str, workers: int, steps: int, *, text: bool = True) -> float:
    """Constant-action steps/s of goal/0 in ``SerialEnv`` or ``ParallelEnv`` (``text=False``
    drops the instruction string): isolates the ``ParallelEnv`` per-step round trip."""
    from torchrl.envs import ParallelEnv, SerialEnv

    make = _plain_env if text else _textless_env
    if kind == "serial":
        env = SerialEnv(workers, make)
    else:
        env = ParallelEnv(workers, make, mp_start_method="spawn")
    td = env.reset()
    for k in range(WARMUP + steps):
        if k == WARMUP:
            start = time.perf_counter()
        td.set("action", torch.zeros(*env.batch_size, 4))
        _, td = env.step_and_maybe_reset(td)
    rate = steps * workers / (time.perf_counter() - start)
    env.close()
    return rate


def collector_sync(policy, steps: int, rounds: int) -> None:
    """Env steps/s of 2 workers at fs=1, rendering on query steps and a query's 10 actions
    in one TorchRL step: the 2-process floor, the synchronous and the asynchronous collector,
    interleaved over ``rounds``; medians."""
    kw = {"fs": 1, "render_every": 10}
    runs: dict[str, list[float]] = {}
    with torch_threads(1):
        for _ in range(rounds):
            for name, measure in (
                ("floor, 2 processes", lambda: floor_steps_per_s(policy, 2, steps, **kw)),
                ("MultiSyncCollector", lambda: collector_steps_per_s(
                    policy, 2, steps, **kw, chunked=True, synchronous=True)),
                ("MultiAsyncCollector", lambda: collector_steps_per_s(
                    policy, 2, steps, **kw, chunked=True)),
            ):  # fmt: skip
                runs.setdefault(name, []).append(measure())
    rates = {k: statistics.median(v) for k, v in runs.items()}
    floor, sync = rates["floor, 2 processes"], rates["MultiSyncCollector"]
    print(f"{rounds} interleaved rounds, medians; 2 workers, fs=1, render_every=10, chunked\n")
    print("| measure | steps/s | / floor | / MultiSyncCollector | rounds |\n|---|---|---|---|---|")
    for name, rate in rates.items():
        each = ", ".join(f"{r:.0f}" for r in runs[name])
        print(f"| {name} | {rate:.0f} | {rate / floor:.2f} | {rate / sync:.2f} | {each} |")


def main() -> None:
    # checkpoint: a policy.pt (null: untrained); steps: env steps per worker per measure;
    # round_trip: also isolate ParallelEnv's cost
    # rounds: every measure once per round, interleaved; the median is kept
    # collector_sync: only the asynchronous collector against the synchronous one
    # lockstep: only the batched backend's lockstep cycle, part by part, against the floor's
    # async_pool: only TorchRL's AsyncEnvPool against the lockstep backend and the floor
    args = script_options(
        {"checkpoint": None, "steps": 1000, "round_trip": False, "rounds": 3,
         "collector_sync": False, "lockstep": False, "async_pool": False},
        __doc__,
    )  # fmt: skip
    for name in ("steps", "rounds"):
        if getattr(args, name) < 1:
            raise SystemExit(f"{name} must be >= 1, got {getattr(args, name)}")
    policy = _policy(args.checkpoint)
    if args.collector_sync:
        collector_sync(policy, args.steps, args.rounds)
        return
    if args.async_pool:
        print("2 workers, fs=1, chunked, rendering on query steps: env steps/s, "
              f"{args.rounds} interleaved rounds")  # fmt: skip
        for _ in range(args.rounds):
            for name, measure in (
                ("floor, 2 processes", lambda: floor_steps_per_s(
                    policy, 2, args.steps, fs=1, render_every=10)),
                ("batched (lockstep)", lambda: batched_steps_per_s(
                    policy, 2, args.steps, fs=1, render_every=10, chunked=True)),
                ("AsyncEnvPool, min_get=1", lambda: async_pool_steps_per_s(
                    policy, 2, args.steps, fs=1)),
            ):  # fmt: skip
                with torch_threads(1):
                    print(f"| {name} | {measure():.0f} |", flush=True)
        return
    if args.lockstep:
        print(
            "The batched backend's lockstep cycle at 2 workers (chunked, rendering on query "
            "steps; ms, medians) against the floor's in one process:\n"
        )
        print(
            "| fs | actor (batch 2) | step wall | this process's CPU in it | policy (batch 1) "
            "| bare env, 10 actions | predicted / floor | ceiling (free exchange) |"
        )
        print("|---|---|---|---|---|---|---|---|")
        with torch_threads(1):
            for fs in (1, 10):
                p = lockstep_parts(policy, 2, args.steps, fs=fs)
                print(
                    f"| {fs} | {p['actor']:.2f} | {p['step']:.2f} | {p['step_cpu']:.2f} "
                    f"| {p['policy_1']:.2f} | {p['env']:.2f} | {p['predicted']:.2f} "
                    f"| {p['ceiling']:.2f} |"
                )
        return
    runs: dict[tuple, list[float]] = {}
    # (fs, render_every, chunked); "chunk": the evaluator's defaults (skip and chunk_steps)
    measures = [
        (None, None, False),
        (1, None, False),
        (10, None, False),
        (1, 10, False),
        (10, 10, False),
        (1, 10, True),
        (10, 10, True),
    ]
    with torch_threads(1):
        for _ in range(args.rounds):
            for fs, every, chunked in measures:
                name = "raw" if fs is None else f"fs={fs}" + (" skip" if every else "")
                name += " chunk" if chunked else ""
                kw = {"fs": fs, "render_every": every}
                for backend, w, measure in (
                    ("batched", 1, batched_steps_per_s),
                    ("batched", 2, batched_steps_per_s),
                    ("collector", 2, collector_steps_per_s),
                    *([("floor", 1, floor_steps_per_s), ("floor", 2, floor_steps_per_s)]
                      if fs is not None else []),
                ):  # fmt: skip
                    # the chunked rows get floors of their own, measured beside them (the
                    # machine drifts within a round); every measure starts at one thread
                    # (TorchRL's collector and ParallelEnv raise it when they shut down)
                    extra = {"chunked": True} if chunked and backend != "floor" else {}
                    with torch_threads(1):
                        rate = measure(policy, w, args.steps, **kw, **extra)
                    runs.setdefault((backend, w, name), []).append(rate)
    rates = {k: statistics.median(v) for k, v in runs.items()}
    print(f"{args.rounds} interleaved rounds, the median of each measure")
    print(
        f"policy: {policy.num_parameters() / 1e6:.2f}M parameters, r=10, H={policy.config.H}, "
        f"{args.steps} steps per worker per measure, jobs ordered as the evaluator's; "
        "skip: rendering only on query steps (render_every=10); chunk: each TorchRL step "
        "executes a query's 10 actions (MultiAction, the evaluator's chunk_steps)\n"
    )
    print("| backend | workers | raw | fs=1 | fs=10 | fs=1 skip | fs=10 skip | fs=1 / raw "
          "| fs=1 skip / raw | fs=10 / fs=1 | skip / every step (fs=1) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    names = ("raw", "fs=1", "fs=10", "fs=1 skip", "fs=10 skip")
    for backend, w in (("batched", 1), ("batched", 2), ("collector", 2)):
        raw, one, ten, one_s, ten_s = (rates[(backend, w, n)] for n in names)
        print(
            f"| {backend} | {w} | {raw:.0f} | {one:.0f} | {ten:.0f} | {one_s:.0f} | {ten_s:.0f} "
            f"| {one / raw:.2f} | {one_s / raw:.2f} | {ten / one:.2f} | {one_s / one:.2f} |"
        )
    names = (*names, "fs=1 skip chunk", "fs=10 skip chunk")
    # a chunked measure's floor: the same renders, one action a step, measured beside it
    floors = {(w, n): rates[("floor", w, n)] for w in (1, 2) for n in names[1:]}
    print(
        "\nAgainst the floor (the bare env and the same policy calls in a plain loop, one "
        "process per worker, both cores busy at 2): steps/s, and the evaluator / floor; "
        "chunk: a query's 10 actions in one TorchRL step (chunk_steps), against the skip "
        "floor measured beside it (the floor's env steps one action at a time, through "
        "TorchRL's EnvBase.step; the chunked evaluator steps a chunk's first 9 through the "
        "env's _step)\n"
    )
    print("| measure | floor, 1 | batched, 1 | / floor | floor, 2 | batched, 2 | / floor "
          "| collector, 2 | / floor |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for name in names[1:]:
        f1, f2 = floors[(1, name)], floors[(2, name)]
        b1_, b2_, c2 = (rates[(b, w, name)] for b, w in
                        (("batched", 1), ("batched", 2), ("collector", 2)))  # fmt: skip
        print(
            f"| {name} | {f1:.0f} | {b1_:.0f} | {b1_ / f1:.2f} | {f2:.0f} | {b2_:.0f} "
            f"| {b2_ / f2:.2f} | {c2:.0f} | {c2 / f2:.2f} |"
        )
    b1 = rates[("batched", 1, "fs=1")]
    print(
        f"\n2 workers / 1 (fs=1): batched {rates[('batched', 2, 'fs=1')] / b1:.2f}, "
        f"collector {rates[('collector', 2, 'fs=1')] / b1:.2f}; collector / batched at 2 "
        f"workers (fs=1): {rates[('collector', 2, 'fs=1')] / rates[('batched', 2, 'fs=1')]:.2f}"
    )
    if args.round_trip:
        with torch_threads(1):
            trip = {
                "SerialEnv x1": round_trip_steps_per_s("serial", 1, args.steps),
                "ParallelEnv x1": round_trip_steps_per_s("parallel", 1, args.steps),
                "ParallelEnv x1, no instruction": round_trip_steps_per_s(
                    "parallel", 1, args.steps, text=False
                ),
                "ParallelEnv x2": round_trip_steps_per_s("parallel", 2, args.steps),
                "ParallelEnv x2, no instruction": round_trip_steps_per_s(
                    "parallel", 2, args.steps, text=False
                ),
            }
        print("\nThe ParallelEnv round trip (goal/0, constant action, steps/s, all workers):\n")
        print("| env | steps/s |\n|---|---|")
        for name, rate in trip.items():
            print(f"| {name} | {rate:.0f} |")
        extra_ms = 1000 * (1 / trip["ParallelEnv x1"] - 1 / trip["SerialEnv x1"])
        print(f"\nParallelEnv x1 adds {extra_ms:.1f} ms per step to the in-process env.")


if __name__ == "__main__":
    main()
