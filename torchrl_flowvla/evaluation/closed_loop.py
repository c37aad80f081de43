"""Closed-loop evaluation of a :class:`~torchrl_flowvla.policies.FlowVLAPolicy` on the
tabletop suites.

An evaluation is a list of jobs ``(suite, task, init_index)`` run once per flow-step
count ``fs``. Env workers (a ``ParallelEnv``; one in-process env for ``workers=1``) claim
jobs from one :class:`~torchrl_flowvla.envs.jobs.EpisodeQueue`, so every episode starts
from exactly its init state whatever the worker count. The policy runs as
``make_actor(policy, replan_steps=r)``, batched across the workers, and decodes from noise
seeded by ``(task, init_index, seed, step)``: fs=1 and fs=10 see the same init states and
the same noise draws (paired). Each finished episode is appended to ``episodes.jsonl`` at
once, so a killed evaluation resumes where it stopped.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data (the policy integrates 0 -> 1).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from torchrl_flowvla.compat import shutdown_collector
from torchrl_flowvla.envs import task_id
from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.envs.libero import (
    LIBERO_SUITES,
    libero_task_id,
    make_libero_eval_env,
)
from torchrl_flowvla.evaluation.actors import (
    EpisodeNoise,
    collector_env,
    make_eval_actor,
    make_eval_env,
    make_eval_workers,
)
from torchrl_flowvla.evaluation.config import (
    EVAL_INIT_INDEX,
    EVAL_JOB,
    EVAL_TASK_ID,
    STEP_COUNT,
    EvalConfig,
    EvaluationError,
)
from torchrl_flowvla.evaluation.latency import probe_observation, query_latency, torch_threads
from torchrl_flowvla.evaluation.store import IDENTITY, JSONL, quarantine, valid_row
from torchrl_flowvla.io import atomic_write_text, write_json
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.config import LEVER_DEFAULTS

# the evaluator's parts live in evaluation/{config,store,actors,latency}.py; their public
# names are re-exported here, where the callers have always found them
__all__ = [
    "EVAL_TASK_ID",
    "EVAL_INIT_INDEX",
    "EVAL_JOB",
    "LEVER_BATCHES",
    "EvalConfig",
    "EvaluationError",
    "EpisodeNoise",
    "Evaluator",
    "collector_env",
    "make_eval_actor",
    "make_eval_env",
    "make_eval_workers",
    "probe_observation",
    "query_latency",
    "torch_threads",
]

#: the FlowVLAConfig fields added after the first cells, in the order they were added
LEVER_BATCHES = (("pooling", "film", "language_mode"), ("backbone", "vlm", "freeze_backbone"))


# -- the evaluator ------------------------------------------------------------------------------
class Evaluator:
    """Runs :class:`EvalConfig`'s jobs with ``policy`` and writes one JSONL row per episode.

    Args:
        policy: the policy (its ``fs`` is set per pass and restored afterwards).
        config: the evaluation.
        out_dir: where ``episodes.jsonl``, ``eval_config.json`` and ``videos/`` go.

    Keyword Args:
        label: free-form metadata written into each row (e.g. ``{"schedule": "shift(4)"}``).
        overwrite: discard results of a different config found in ``out_dir`` (else refused).
        env_factory: builds one worker's env from ``(queue, image_size=, wrist=, max_steps=)``
            (and ``release_render_context=True`` for the Ray backend); must be importable by
            spawned workers. Defaults to :func:`make_eval_env`, or
            :func:`make_libero_eval_env` for LIBERO jobs.
        progress: show a progress bar.
        backend: ``"collector"`` (a ``MultiSyncCollector``: each worker runs its env and its
            own policy copy), ``"batched"`` (lockstep ``ParallelEnv`` workers, the policy in
            this process batched across them) or ``"auto"``: the collector for several
            workers on a CPU policy (measured 1.6x faster here, benchmarks/README.md), else
            batched; or ``"ray"``: TorchRL's ``RayCollector``, one Ray actor per worker, on a
            local instance or the cluster at ``ray_address``
            (:mod:`~torchrl_flowvla.evaluation.ray_backend`). Results do not depend on it
            (same jobs, same noise).
        threads: torch threads of this process during the run (restored after). A query is
            a batch of at most ``workers`` rows: one thread is fastest, and two threads beside
            busy workers (or another job) on a 2-core CPU measured a hundred times slower.
        ray_address: the Ray cluster of the ``"ray"`` backend (``HOST:PORT``,
            ``ray://HOST:PORT`` or ``"auto"``); None starts a local instance. An address
            that does not answer is refused before any episode runs.
    """

    def __init__(
        self,
        policy: FlowVLAPolicy,
        config: EvalConfig,
        out_dir: str | Path,
        *,
        label: dict | None = None,
        overwrite: bool = False,
        env_factory: Callable[..., EnvBase] | None = None,
        progress: bool = True,
        backend: str = "auto",
        threads: int | None = 1,
        ray_address: str | None = None,
    ) -> None:
        config.check_policy(policy)
        self.policy, self.config = policy, config
        self.out_dir = Path(out_dir)
        self.label = dict(label or {})
        if env_factory is None:
            env_factory = make_libero_eval_env if config.libero else make_eval_env
        self.env_factory, self.progress, self.threads = env_factory, progress, threads
        if backend not in ("auto", "collector", "batched", "ray"):
            raise ValueError(f"backend must be auto, collector, batched or ray, got {backend!r}")
        if ray_address is not None and backend != "ray":
            raise ValueError(f"ray_address={ray_address!r} needs backend='ray', got {backend!r}")
        if ray_address is not None:
            from torchrl_flowvla.evaluation.ray_backend import check_ray_address

            check_ray_address(ray_address)
        self.ray_address = ray_address
        if backend == "auto":
            on_cpu = policy.action_low.device.type == "cpu"
            backend = "collector" if config.workers > 1 and on_cpu else "batched"
        self.backend = backend
        self.jobs = config.jobs()
        self._in_flight: list = []
        self._check_env()
        self._claim_out_dir(overwrite)

    # -- checks before any episode ------------------------------------------------------------
    def _env_kwargs(self) -> dict:
        cfg = self.policy.config
        out = {
            "image_size": cfg.image_size,
            "wrist": "wrist_image" in cfg.cameras,
            "max_steps": self.config.max_steps,
        }
        if self.config.perturbation is not None:
            out["perturbation"] = self.config.perturbation
        return out

    def _check_env(self) -> None:
        """Builds one env of the first job and checks the policy against its specs
        (action width, cameras, image size, state width): a ``SchemaError`` before any work."""
        with tempfile.TemporaryDirectory() as root:
            env = self.env_factory(EpisodeQueue(root, self.jobs[:1]), **self._env_kwargs())
            try:
                self.policy.check_env(env)
            finally:
                env.close()

    def _claim_out_dir(self, overwrite: bool) -> None:
        digest, *legacy = self._policy_digests()
        identity = {"policy": digest, "label": self.label, **self.config.identity()}
        path = self.out_dir / IDENTITY
        old = None
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                quarantine(self.out_dir, f"{IDENTITY} is corrupt")
        if old is not None and old.get("policy") in legacy:
            identity["policy"] = old["policy"]  # the same policy, under an older digest
        if old is not None:
            if old != identity:
                if not overwrite:
                    diff = sorted(
                        k for k in set(old) | set(identity) if old.get(k) != identity.get(k)
                    )
                    raise ValueError(
                        f"{self.out_dir} holds results of a different evaluation (differing: "
                        f"{diff}); choose another out_dir or pass overwrite=true"
                    )
                (self.out_dir / JSONL).unlink(missing_ok=True)
        write_json(path, identity)

    def _policy_digests(self) -> list[str]:
        """The policy's identity in a cell: its config and weights. The first (written to new
        cells) leaves out every config field added later while it is off, as run keys do, so
        a cell evaluated before those fields existed still finds its policy; the others are
        the forms that cells written while some of them were hashed have (each batch of
        :data:`LEVER_BATCHES` kept in turn)."""
        whole = self.policy.config.to_dict()
        digests = []
        for kept in range(len(LEVER_BATCHES) + 1):
            dropped = {name for batch in LEVER_BATCHES[kept:] for name in batch}
            config = {
                k: v for k, v in whole.items() if not (k in dropped and LEVER_DEFAULTS[k] == v)
            }
            h = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
            for name, tensor in sorted(self.policy.state_dict().items()):
                h.update(name.encode())
                h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
            digests.append(h.hexdigest()[:16])
        return digests

    # -- results ---------------------------------------------------------------------------------
    @property
    def jsonl(self) -> Path:
        return self.out_dir / JSONL

    def finished(self) -> list[dict]:
        """The rows already in ``episodes.jsonl``; a torn last line from a kill, or any row
        that is not a well-formed episode of this evaluation, is skipped."""
        if not self.jsonl.exists():
            return []
        rows = []
        for line in self.jsonl.read_bytes().decode("utf-8", "replace").splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if valid_row(row, self.config):
                rows.append(row)
        return rows

    def _repair(self) -> None:
        """Rewrites ``episodes.jsonl`` with its well-formed rows only: a torn last line (a
        kill mid-write) or a corrupt row is refused, with a warning, and its episode runs
        again."""
        if not self.jsonl.exists():
            return
        raw = self.jsonl.read_bytes()
        rows = self.finished()
        n_lines = len([line for line in raw.splitlines() if line.strip()])
        if len(rows) != n_lines or not raw.endswith(b"\n"):
            bad = n_lines - len(rows)
            if bad > 1 or raw.endswith(b"\n"):
                warnings.warn(
                    f"{self.jsonl}: {bad} corrupt episode rows refused; they are rerun",
                    stacklevel=2,
                )
            atomic_write_text(self.jsonl, "".join(json.dumps(r) + "\n" for r in rows))

    def _append(self, row: dict) -> None:
        with open(self.jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())

    # -- running -----------------------------------------------------------------------------------
    def run(self) -> list[dict]:
        """Runs every pending episode (every fs, every job) and returns all rows, resumed
        ones included, in job order."""
        self._repair()
        done = {(r["fs"], r["suite"], r["task"], r["init_index"]) for r in self.finished()}
        pending = {fs: [j for j in self.jobs if (fs, *j) not in done] for fs in self.config.fs}
        total = len(self.jobs) * len(self.config.fs)
        if any(pending.values()):
            with torch_threads(self.threads):
                self._run_pending(pending, total, total - sum(map(len, pending.values())))
        order = {
            (fs, *j): k
            for k, (fs, j) in enumerate((fs, j) for fs in self.config.fs for j in self.jobs)
        }
        rows = [
            r for r in self.finished() if (r["fs"], r["suite"], r["task"], r["init_index"]) in order
        ]
        return sorted(rows, key=lambda r: order[(r["fs"], r["suite"], r["task"], r["init_index"])])

    def _make_env(self, queue: EpisodeQueue) -> TransformedEnv:
        return make_eval_workers(
            self.policy,
            queue,
            self.config.workers,
            env_factory=self.env_factory,
            max_steps=self.config.max_steps,
            perturbation=self.config.perturbation,
        )

    def _run_pending(self, pending: dict, total: int, already: int) -> None:
        first = next(v for v in pending.values() if v)
        if self.backend == "ray":
            from torchrl_flowvla.evaluation.ray_backend import RayEpisodeQueue, connect_ray

            connect_ray(self.ray_address, self.config.workers)
            queue = RayEpisodeQueue(str(self.out_dir / "queue"), first)
        else:
            queue = EpisodeQueue(self.out_dir / "queue", first)
        batched = self.backend == "batched"
        env = self._make_env(queue) if batched else None
        bar = tqdm(total=total, initial=already, desc="episodes", disable=not self.progress)
        successes = [r["success"] for r in self.finished()]
        fs_before, masked_before = self.policy.fs, self.policy.encoder.masked
        self.policy.mask_components(self.config.mask)
        try:
            for fs, jobs in pending.items():
                if not jobs:
                    continue
                queue.load(jobs)
                self.policy.fs = fs
                state = _PassState(fs, jobs, _video_jobs(jobs, self.config.videos), bar, successes)
                if batched:
                    self._run_pass_batched(env, state)
                else:
                    self._run_pass_collector(queue, state)
        except EvaluationError:
            raise
        except Exception as err:
            raise EvaluationError(
                f"the evaluation failed ({type(err).__name__}: {err}) while running jobs "
                f"{self._in_flight}; {len(self.finished())} finished episodes "
                f"are kept in {self.jsonl}: run it again to resume"
            ) from err
        finally:
            self.policy.fs = fs_before
            self.policy.encoder.masked = masked_before
            bar.close()
            if hasattr(queue, "close"):
                queue.close()
            if env is not None:
                try:
                    env.close(raise_if_closed=False)
                except Exception:  # noqa: BLE001 - a crashed worker may refuse a clean close
                    pass

    def _run_pass_batched(self, env, state: _PassState) -> None:
        """Lockstep workers, the policy in this process batched across them."""
        actor = make_eval_actor(self.policy, self.config.replan, seed=self.config.seed)
        td = env.reset()
        started = [time.perf_counter()] * env.batch_size[0]
        while state.n_done < len(state.jobs):
            running = td.get(EVAL_JOB).reshape(-1).tolist()
            self._in_flight = [state.jobs[j] for j in running if j >= 0]
            for w, j in enumerate(running):
                if j in state.video_jobs:
                    state.frames.setdefault(j, []).append(_frame(td[w]))
            td = actor(td)
            step, td = env.step_and_maybe_reset(td)
            nxt = step.get("next")
            finished = nxt.get("done").reshape(-1).tolist()
            now = time.perf_counter()
            for w, (j, is_done) in enumerate(zip(running, finished, strict=True)):
                if is_done:
                    if j >= 0:
                        self._record(state, j, nxt[w], now - started[w])
                    started[w] = now
        self._in_flight = []

    def _run_pass_collector(self, queue: EpisodeQueue, state: _PassState) -> None:
        """``MultiSyncCollector`` (or ``RayCollector``): each worker runs its env and its own
        copy of the policy (no per-step inter-process traffic); batches of ``[workers, T]``
        steps come back."""
        from torchrl.collectors import Collector, MultiSyncCollector

        cfg, W, T_batch = self.config, self.config.workers, 100
        factory = partial(
            collector_env,
            self.env_factory,
            queue,
            self.policy.config.H,
            self.policy.config.action_dim,
            **self._env_kwargs(),
            **({"release_render_context": True} if self.backend == "ray" else {}),
        )
        actor = make_eval_actor(self.policy, cfg.replan, seed=cfg.seed)
        if self.backend == "ray":
            from torchrl.collectors.distributed import RayCollector

            collector = RayCollector(
                [factory] * W,
                actor,
                collector_class=Collector,
                num_collectors=W,
                sync=True,
                frames_per_batch=W * T_batch,
                total_frames=2**62,
                remote_configs={"num_cpus": 1},
            )
        else:
            collector = MultiSyncCollector(
                [factory] * W, actor, frames_per_batch=W * T_batch, total_frames=-1
            )
        frames: dict[int, list] = {}
        try:
            self._run_collector_batches(collector, state, frames)
        except Exception:
            claimed = state.jobs[: queue.claimed()]  # claimed by a worker, never recorded
            self._in_flight = [j for j in claimed if (state.fs, *j) not in state.recorded]
            raise
        finally:
            shutdown_collector(collector)
        self._in_flight = []

    def _run_collector_batches(self, collector, state: _PassState, frames: dict) -> None:
        """Records the episodes that end in each ``[workers, T]`` batch until the pass is done."""
        W = self.config.workers
        start = time.perf_counter()
        for batch in collector:
            batch = batch.reshape(W, -1)
            per_step = (time.perf_counter() - start) / batch.shape[1]
            start = time.perf_counter()
            for w in range(W):
                row = batch[w]
                jobs_now = row.get(EVAL_JOB).reshape(-1).tolist()
                done = row.get(("next", "done")).reshape(-1).tolist()
                for t, (j, is_done) in enumerate(zip(jobs_now, done, strict=True)):
                    if j in state.video_jobs:
                        frames.setdefault(j, []).append(_frame(row[t]))
                    if is_done and j >= 0:
                        if j in state.video_jobs:  # only recorded jobs get a video
                            state.frames[j] = frames.pop(j, [])
                        nxt = row[t].get("next")
                        self._record(state, j, nxt, per_step * int(nxt.get(STEP_COUNT).item()))
            last = batch.get(EVAL_JOB)[:, -1].reshape(-1).tolist()  # each worker's job now
            self._in_flight = [
                state.jobs[j]
                for j in last
                if j >= 0 and (state.fs, *state.jobs[j]) not in state.recorded
            ]
            if state.n_done >= len(state.jobs):
                break

    def _record(self, state: _PassState, j: int, nxt: TensorDictBase, wall: float) -> None:
        """Appends the row of the finished episode of job ``j`` (``nxt``: its last step)."""
        cfg = self.config
        suite, task, init = state.jobs[j]
        success = bool(nxt.get("success").item())
        row = {
            "suite": suite,
            "task": task,
            "task_id": (libero_task_id if suite in LIBERO_SUITES else task_id)(suite, task),
            "init_index": init,
            "fs": state.fs,
            "r": cfg.replan,
            "H": self.policy.config.H,
            "seed": cfg.seed,
            **self.label,
            "success": success,
            "steps": int(nxt.get(STEP_COUNT).item()),
            "wall_s": round(wall, 3),
            "final_state": [round(v, 5) for v in nxt.get(("observation", "state")).tolist()],
        }
        self._append(row)
        state.recorded.add((state.fs, suite, task, init))
        state.successes.append(success)
        state.n_done += 1
        state.bar.update(1)
        state.bar.set_postfix(fs=state.fs, success=f"{np.mean(state.successes):.0%}")
        if j in state.frames:
            state.frames[j].append(_frame(nxt))
            self._write_video(state.frames.pop(j), row, str(nxt["language_instruction"]))

    def _write_video(self, frames: list, row: dict, instruction: str) -> None:
        from torchrl_flowvla.evaluation.videos import write_episode_video

        name = f"{row['suite']}_t{row['task']}_i{row['init_index']}_fs{row['fs']}.mp4"
        write_episode_video(
            self.out_dir / "videos" / name,
            frames,
            instruction=instruction,
            success=row["success"],
        )


@dataclasses.dataclass
class _PassState:
    """One fs pass over its jobs: progress, running success, frames of recorded videos."""

    fs: int
    jobs: list
    video_jobs: set
    bar: object
    successes: list
    n_done: int = 0
    frames: dict = dataclasses.field(default_factory=dict)
    recorded: set = dataclasses.field(default_factory=set)


def _video_jobs(jobs: list, k: int) -> set[int]:
    """Indices of the first ``k`` jobs of each (suite, task)."""
    seen: dict[tuple, int] = {}
    out = set()
    for index, (suite, task, _) in enumerate(jobs):
        n = seen.get((suite, task), 0)
        if n < k:
            out.add(index)
        seen[(suite, task)] = n + 1
    return out


def _frame(td: TensorDictBase) -> np.ndarray:
    """``[S, 2S, 3]`` uint8: agentview and (when present) wrist, side by side."""
    obs = td.get("observation")
    views = [obs.get("image")]
    if "wrist_image" in obs.keys():
        views.append(obs.get("wrist_image"))
    return torch.cat([v.permute(1, 2, 0) for v in views], 1).cpu().numpy()
