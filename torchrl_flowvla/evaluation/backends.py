"""The evaluator's three ways to run one fs pass over its jobs. Results do not depend on
which (same jobs, same init states, same decoding noise); only the wall time does.

- :func:`run_batched`: lockstep ``ParallelEnv`` workers (one in-process env for one
  worker), the policy in this process batched across them;
- :func:`run_collector`: a ``MultiAsyncCollector``, each worker running its env and its own
  copy of the policy (no per-step inter-process traffic), each worker's batch of ``T``
  steps coming back as it is full;
- the same with TorchRL's ``RayCollector`` (``ray=True``), one Ray actor per worker.

Each calls ``record(state, job, next_td, wall_s)`` once per finished episode
(:class:`EpisodeRecorder`: the row and its video).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_flowvla.compat import shutdown_collector
from torchrl_flowvla.envs import task_id
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.envs.libero import LIBERO_SUITES, libero_task_id
from torchrl_flowvla.evaluation.config import EVAL_JOB, STEP_COUNT
from torchrl_flowvla.evaluation.store import CellStore

__all__ = ["EpisodeRecorder", "PassState", "frame", "run_batched", "run_collector", "video_jobs"]

#: TorchRL steps per worker in one collector batch: one env action each
COLLECTOR_T = 100
#: TorchRL steps per worker in one collector batch when each executes a query's ``r``
#: actions (500 actions at r=10): 1.08x the env steps/s of 10 queries a batch, where the
#: batch's hand-over to the main process was paid every 100 actions (benchmarks/README.md)
COLLECTOR_QUERIES = 50


@dataclasses.dataclass
class PassState:
    """One fs pass over its jobs: progress, running success, frames of recorded videos, and
    the jobs in flight (named when a pass fails)."""

    fs: int
    jobs: list
    video_jobs: set
    bar: object
    successes: list
    n_done: int = 0
    frames: dict = dataclasses.field(default_factory=dict)
    recorded: set = dataclasses.field(default_factory=set)
    in_flight: list = dataclasses.field(default_factory=list)

    def unrecorded(self, indices) -> list:
        """The jobs among ``indices`` that have no row yet."""
        return [
            self.jobs[j]
            for j in indices
            if j >= 0 and (self.fs, *self.jobs[j]) not in self.recorded
        ]


Record = Callable[[PassState, int, TensorDictBase, float], None]


@dataclasses.dataclass
class EpisodeRecorder:
    """The ``record`` of a pass: appends each finished episode's row to the cell's store
    (and its video, for a recorded job), and moves the pass's progress on."""

    store: CellStore
    horizon: int
    label: dict

    def __call__(self, state: PassState, j: int, nxt: TensorDictBase, wall: float) -> None:
        """The row of the finished episode of job ``j`` (``nxt``: its last step)."""
        cfg = self.store.config
        suite, task, init = state.jobs[j]
        success = bool(nxt.get("success").item())
        row = {
            "suite": suite,
            "task": task,
            "task_id": (libero_task_id if suite in LIBERO_SUITES else task_id)(suite, task),
            "init_index": init,
            "fs": state.fs,
            "r": cfg.replan,
            "H": self.horizon,
            "seed": cfg.seed,
            **({"noise_scale": cfg.noise_scale} if cfg.noise_scale != 1.0 else {}),
            **self.label,
            "success": success,
            "steps": int(nxt.get(STEP_COUNT).item()),
            "wall_s": round(wall, 3),
            "final_state": [round(v, 5) for v in nxt.get(("observation", "state")).tolist()],
        }
        self.store.append(row)
        state.recorded.add((state.fs, suite, task, init))
        state.successes.append(success)
        state.n_done += 1
        state.bar.update(1)
        state.bar.set_postfix(fs=state.fs, success=f"{np.mean(state.successes):.0%}")
        if j in state.frames:
            state.frames[j].append(frame(nxt))
            self._write_video(state.frames.pop(j), row, str(nxt["language_instruction"]))

    def _write_video(self, frames: list, row: dict, instruction: str) -> None:
        from torchrl_flowvla.evaluation.videos import write_episode_video

        name = f"{row['suite']}_t{row['task']}_i{row['init_index']}_fs{row['fs']}.mp4"
        write_episode_video(
            self.store.out_dir / "videos" / name,
            frames,
            instruction=instruction,
            success=row["success"],
        )


def video_jobs(jobs: list, k: int) -> set[int]:
    """Indices of the first ``k`` jobs of each (suite, task)."""
    seen: dict[tuple, int] = {}
    out = set()
    for index, (suite, task, _) in enumerate(jobs):
        n = seen.get((suite, task), 0)
        if n < k:
            out.add(index)
        seen[(suite, task)] = n + 1
    return out


def frame(td: TensorDictBase) -> np.ndarray:
    """``[S, 2S, 3]`` uint8: agentview and (when present) wrist, side by side."""
    obs = td.get("observation")
    views = [obs.get("image")]
    if "wrist_image" in obs.keys():
        views.append(obs.get("wrist_image"))
    return torch.cat([v.permute(1, 2, 0) for v in views], 1).cpu().numpy()


def run_batched(env, actor, state: PassState, record: Record) -> None:
    """Lockstep workers, ``actor`` in this process batched across them."""
    td = env.reset()
    started = [time.perf_counter()] * env.batch_size[0]
    while state.n_done < len(state.jobs):
        running = td.get(EVAL_JOB).reshape(-1).tolist()
        state.in_flight = [state.jobs[j] for j in running if j >= 0]
        for w, j in enumerate(running):
            if j in state.video_jobs:
                state.frames.setdefault(j, []).append(frame(td[w]))
        td = actor(td)
        step, td = env.step_and_maybe_reset(td)
        nxt = step.get("next")
        finished = nxt.get("done").reshape(-1).tolist()
        now = time.perf_counter()
        for w, (j, is_done) in enumerate(zip(running, finished, strict=True)):
            if is_done:
                if j >= 0:
                    record(state, j, nxt[w], now - started[w])
                started[w] = now
    state.in_flight = []


def run_collector(
    env_factory: Callable,
    actor,
    queue: EpisodeQueue,
    workers: int,
    state: PassState,
    record: Record,
    *,
    ray: bool = False,
    actions_per_step: int = 1,
) -> None:
    """``workers`` collector workers, each building its env with ``env_factory()`` and
    running its own copy of ``actor``; episodes are recorded as their batches come back.
    ``actions_per_step``: the env actions one TorchRL step executes (``r`` for a chunked
    env), which sizes the batches and times the episodes."""
    from torchrl.collectors import Collector, MultiAsyncCollector

    per_worker = COLLECTOR_T if actions_per_step == 1 else COLLECTOR_QUERIES
    if ray:
        from torchrl.collectors.distributed import RayCollector

        collector = RayCollector(
            [env_factory] * workers,
            actor,
            collector_class=Collector,
            num_collectors=workers,
            sync=True,
            frames_per_batch=workers * per_worker,
            total_frames=2**62,
            remote_configs={"num_cpus": 1},
        )
    else:
        # asynchronous: each worker's batch comes back as it is full, no worker waits for
        # the other (1.09x and 1.21x the synchronous collector's steps/s in two runs,
        # benchmarks/README.md)
        collector = MultiAsyncCollector(
            [env_factory] * workers, actor, frames_per_batch=per_worker, total_frames=-1
        )
    try:
        _record_batches(collector, workers, per_worker, state, record, actions_per_step)
    except Exception:
        state.in_flight = state.unrecorded(range(queue.claimed()))  # claimed, never recorded
        raise
    finally:
        shutdown_collector(collector)
    state.in_flight = []


def _record_batches(
    collector,
    workers: int,
    per_worker: int,
    state: PassState,
    record: Record,
    actions_per_step: int = 1,
) -> None:
    """Records the episodes that end in each batch (``[workers, T]`` from a synchronous
    collector, one worker's ``[T]`` from an asynchronous one) until the pass is done. An
    episode's wall time: its share of the batch's by the TorchRL steps it took, the batch's
    time counted on every worker."""
    frames: dict[int, list] = {}
    start = time.perf_counter()
    for batch in collector:
        batch = batch.reshape(-1, per_worker)
        per_step = (time.perf_counter() - start) * workers / batch.numel()
        start = time.perf_counter()
        for w in range(batch.shape[0]):
            row = batch[w]
            jobs_now = row.get(EVAL_JOB).reshape(-1).tolist()
            done = row.get(("next", "done")).reshape(-1).tolist()
            for t, (j, is_done) in enumerate(zip(jobs_now, done, strict=True)):
                if j in state.video_jobs:
                    frames.setdefault(j, []).append(frame(row[t]))
                if is_done and j >= 0:
                    if j in state.video_jobs:  # only recorded jobs get a video
                        state.frames[j] = frames.pop(j, [])
                    nxt = row[t].get("next")
                    steps = -(-int(nxt.get(STEP_COUNT).item()) // actions_per_step)
                    record(state, j, nxt, per_step * steps)
        state.in_flight = state.unrecorded(batch.get(EVAL_JOB)[:, -1].reshape(-1).tolist())
        if state.n_done >= len(state.jobs):
            break
