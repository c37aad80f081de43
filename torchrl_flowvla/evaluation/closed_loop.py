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

import contextlib
import dataclasses
import hashlib
import json
import os
import tempfile
import time
import warnings
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, StepCounter, TransformedEnv
from torchrl.modules import MultiStepActorWrapper
from tqdm.auto import tqdm

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.compat import shutdown_collector
from torchrl_flowvla.components.keys import NOISE
from torchrl_flowvla.envs import SUITES, TASKS_PER_SUITE, TabletopEnv, get_task, task_id
from torchrl_flowvla.envs import tasks as T
from torchrl_flowvla.envs.jobs import EpisodeQueue, check_jobs
from torchrl_flowvla.envs.libero import (
    LIBERO_N_TASKS,
    LIBERO_SUITES,
    libero_task_id,
    make_libero_eval_env,
)
from torchrl_flowvla.envs.perturbations import check_perturbation
from torchrl_flowvla.io import atomic_write_text, digest, write_json
from torchrl_flowvla.policies import FlowVLAPolicy, actor_transforms
from torchrl_flowvla.policies.config import COMPONENTS, LEVER_DEFAULTS
from torchrl_flowvla.policies.flow_vla import CHUNK_KEY

__all__ = [
    "EVAL_TASK_ID",
    "EVAL_INIT_INDEX",
    "EVAL_JOB",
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
EVAL_TASK_ID = ("episode", "task_id")  # [B, 1] int64, suite-major in [0, 40)
EVAL_INIT_INDEX = ("episode", "init_index")  # [B, 1] int64
EVAL_JOB = ("episode", "job")  # [B, 1] int64, -1 for an idle worker
STEP_COUNT = "step_count"  # [B, 1] int64, from StepCounter
JSONL = "episodes.jsonl"
IDENTITY = "eval_config.json"


class EvaluationError(RuntimeError):
    """A failure during an evaluation (a worker crash); the message names the jobs that were
    running and says that the finished episodes are kept for a resume."""


@dataclasses.dataclass
class EvalConfig:
    """What to evaluate: the jobs, the decoders and the execution.

    Args:
        suites: suites to run: the tabletop's (spatial | object | goal | long), or real
            LIBERO's (libero_spatial | libero_object | libero_goal | libero_10 | libero_90,
            in the LIBERO environment: envs/libero.py), not both.
        tasks: task indices per suite (tabletop: [0, 10)); None for all.
        init_states: init indices ``0..init_states-1`` per task (LIBERO's protocol: 50).
        init_indices: an explicit list of init indices instead (overrides ``init_states``).
        fs: Euler-step counts to evaluate, each on every job (the paired comparison).
        replan: ``r``, actions executed per query (``1 <= r <= H``).
        seed: seeds the decoding noise of every episode (with task, init index and step).
        workers: env worker processes (1: one env in this process).
        videos: mp4 videos of the first ``videos`` jobs per task (per fs).
        max_steps: episode step limit; None for the suite's limit.
        perturbation: a robustness probe of :data:`~torchrl_flowvla.envs.PERTURBATIONS`, or
            ``"varied"`` (a seeded mild combination per episode, the distribution-shift
            set); None for the standard scenes. Tabletop only; a probe that cannot apply to
            a job's task is refused here.
        mask: condition components (``image``, ``wrist``, ``language``, ``state``) masked
            out of attention at every query (the evaluation-time ablation); the policy must
            have them.
    """

    suites: Sequence[str] = SUITES
    tasks: Sequence[int] | None = None
    init_states: int = T.N_INIT_STATES
    init_indices: Sequence[int] | None = None
    fs: Sequence[int] = (1, 10)
    replan: int = 10
    seed: int = 0
    workers: int = 1
    videos: int = 0
    max_steps: int | None = None
    perturbation: str | None = None
    mask: Sequence[str] = ()

    def __post_init__(self) -> None:
        self.suites = [self.suites] if isinstance(self.suites, str) else list(self.suites)
        self.fs = [self.fs] if isinstance(self.fs, int) else list(self.fs)
        if self.tasks is not None:
            self.tasks = [self.tasks] if isinstance(self.tasks, int) else list(self.tasks)
        if self.init_indices is not None:
            self.init_indices = list(self.init_indices)
        if not self.suites:
            raise ValueError("suites is empty")
        for suite in self.suites:
            if suite not in SUITES and suite not in LIBERO_SUITES:
                raise ValueError(
                    f"unknown suite {suite!r}; the suites are {SUITES} (tabletop) and "
                    f"{LIBERO_SUITES} (real LIBERO)"
                )
        if len({s in LIBERO_SUITES for s in self.suites}) > 1:
            raise ValueError(f"suites mixes tabletop and LIBERO suites: {self.suites}")
        for task in self.tasks or ():
            if not is_int(task):
                raise ValueError(f"tasks must be integers, got {task!r}")
            if not self.libero:
                get_task(self.suites[0], task)  # names a task outside [0, 10)
        _int_at_least("init_states", self.init_states, 1)
        if self.init_indices is None and self.init_states > T.N_INIT_STATES:
            raise ValueError(
                f"init_states={self.init_states} exceeds the {T.N_INIT_STATES} seeded init "
                f"states per task"
            )
        for i in self.init_indices or ():
            if not is_int(i) or not 0 <= i < T.N_INIT_STATES:
                raise ValueError(
                    f"init indices must be integers in [0, {T.N_INIT_STATES}), got {i!r}"
                )
        if not self.fs:
            raise ValueError("fs is empty")
        for fs in self.fs:
            _int_at_least("fs", fs, 1)
        if len(set(self.fs)) != len(self.fs):
            raise ValueError(f"fs lists a value twice: {self.fs}")
        _int_at_least("replan", self.replan, 1)
        _int_at_least("workers", self.workers, 1)
        _int_at_least("videos", self.videos, 0)
        if self.max_steps is not None:
            _int_at_least("max_steps", self.max_steps, 1)
        _int_at_least("seed", self.seed, 0)
        self.mask = [self.mask] if isinstance(self.mask, str) else list(self.mask)
        bad = [c for c in self.mask if c not in COMPONENTS]
        if bad or len(set(self.mask)) != len(self.mask):
            raise ValueError(
                f"mask must list distinct components from {list(COMPONENTS)}, got {self.mask}"
            )
        jobs = self.jobs()  # names a bad task or init index before any work
        if self.perturbation is not None:
            if self.libero:
                raise ValueError(
                    f"perturbation={self.perturbation!r}: the probes are the tabletop's; "
                    "LIBERO-Plus/Pro are their own suites"
                )
            for suite, task in dict.fromkeys(j[:2] for j in jobs):
                check_perturbation(get_task(suite, task), self.perturbation)

    @property
    def libero(self) -> bool:
        """Whether the jobs are real LIBERO's (else the tabletop's)."""
        return self.suites[0] in LIBERO_SUITES

    def jobs(self) -> list[tuple[str, int, int]]:
        """Every ``(suite, task, init_index)``: suite-major, then task, then init index."""
        inits = self.init_indices if self.init_indices is not None else range(self.init_states)
        out = []
        for s in self.suites:
            n = LIBERO_N_TASKS[s] if self.libero else TASKS_PER_SUITE
            out += [
                (s, t, i)
                for t in (self.tasks if self.tasks is not None else range(n))
                for i in inits
            ]
        return check_jobs(out)

    def check_policy(self, policy) -> None:
        """Raises ``ValueError`` if ``r > H`` or ``mask`` names a component the policy lacks
        (a :class:`FlowVLAPolicy` or only its :class:`FlowVLAConfig`: no model is needed)."""
        config = getattr(policy, "config", policy)
        H = config.H
        if self.replan > H:
            raise ValueError(f"replan={self.replan} exceeds the policy's horizon H={H}")
        absent = [c for c in self.mask if c not in config.components]
        if absent:
            raise ValueError(
                f"mask={self.mask}: the policy has no {absent} component (trained with "
                f"drop={list(config.drop)}; it has {list(config.components)})"
            )

    def identity(self) -> dict:
        """The fields that change results (not ``workers`` or ``videos``; ``perturbation``
        and ``mask`` only when set, so older cells keep their keys)."""
        out = dataclasses.asdict(self)
        for field in ("workers", "videos"):
            out.pop(field)
        if out["perturbation"] is None:
            out.pop("perturbation")
        if not out["mask"]:
            out.pop("mask")
        out["jobs"] = digest(self.jobs(), 16)
        return out


#: the fields and types every episode row has
ROW_FIELDS = {"suite": str, "task": int, "init_index": int, "fs": int, "success": bool}


def valid_row(row, config: EvalConfig) -> bool:
    """Whether ``row`` is a well-formed episode row of ``config`` (its fields typed, its fs
    and job among the config's)."""
    if not isinstance(row, dict):
        return False
    for name, kind in ROW_FIELDS.items():
        value = row.get(name)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            return False
    return row["fs"] in config.fs and row.get("r", config.replan) == config.replan


def quarantine(directory: Path, why: str) -> Path:
    """Moves a corrupt cached cell's files aside (``<dir>/corrupt-<time>/``), with a
    warning, so it is recomputed; returns where they went."""
    aside = directory / f"corrupt-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    aside.mkdir(parents=True, exist_ok=True)
    for name in (IDENTITY, JSONL):
        if (directory / name).exists():
            os.replace(directory / name, aside / name)
    warnings.warn(f"{directory}: {why}; refused, moved to {aside} and recomputed", stacklevel=3)
    return aside


def _int_at_least(name: str, value, low: int) -> None:
    if not is_int(value) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


# -- the env and the actor ------------------------------------------------------------------------
def make_eval_env(
    queue: EpisodeQueue,
    *,
    image_size: int = 64,
    wrist: bool = True,
    max_steps: int | None = None,
    release_render_context: bool = False,
    perturbation: str | None = None,
) -> TabletopEnv:
    """One worker's env: a :class:`TabletopEnv` that claims its episodes from ``queue``
    (module-level, so spawned ``ParallelEnv`` workers can import it).
    ``release_render_context``: see :class:`TabletopEnv` (the Ray backend sets it);
    ``perturbation``: a probe, or ``"varied"`` (see :class:`EvalConfig`)."""
    return TabletopEnv(
        jobs=queue,
        image_size=image_size,
        wrist_camera="wrist" if wrist else None,
        max_steps=max_steps,
        release_render_context=release_render_context,
        perturbation=perturbation,
    )


def make_eval_workers(
    policy: FlowVLAPolicy,
    queue: EpisodeQueue,
    workers: int,
    *,
    env_factory: Callable[..., EnvBase] = make_eval_env,
    max_steps: int | None = None,
    perturbation: str | None = None,
) -> TransformedEnv:
    """``workers`` envs claiming from ``queue`` (a spawned ``ParallelEnv``; one in-process
    env for 1), rendered for ``policy``, with ``InitTracker``, the chunk primer and a
    ``StepCounter``: batch ``[workers]``. ``perturbation`` is passed to ``env_factory``
    only when set."""
    cfg = policy.config
    factory = partial(
        env_factory,
        queue,
        image_size=cfg.image_size,
        wrist="wrist_image" in cfg.cameras,
        max_steps=max_steps,
        **({"perturbation": perturbation} if perturbation is not None else {}),
    )
    if workers == 1:
        base = SerialEnv(1, factory)
    else:
        base = ParallelEnv(workers, factory, mp_start_method="spawn")
    env = TransformedEnv(base, actor_transforms(policy))
    env.append_transform(StepCounter())
    return env


class EpisodeNoise(TensorDictModuleBase):
    """Writes the decoding noise ``("flow", "x0")`` ``[B, H, D]`` of each row from a generator
    seeded by ``(seed, task_id, init_index, step_count)``: the same episode and step always get
    the same draw, whatever the batch, the worker or ``fs``. Drawn on CPU, then moved to
    ``device``, so CPU and CUDA runs decode from the same noise."""

    in_keys = [EVAL_TASK_ID, EVAL_INIT_INDEX, STEP_COUNT]
    out_keys = [NOISE]

    def __init__(self, H: int, width: int, *, seed: int = 0, device=None) -> None:
        super().__init__()
        self.H, self.width, self.seed, self.device = H, width, int(seed), device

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
        device = self.device or tensordict.device or "cpu"
        tensordict.set(NOISE, noise.reshape(*tensordict.batch_size, self.H, self.width).to(device))
        return tensordict


def episode_seed(seed: int, task_id: int, init_index: int, step: int) -> int:
    """A 63-bit seed for one query of one episode (numpy's SeedSequence mixing)."""
    state = np.random.SeedSequence([int(seed), int(task_id), int(init_index), int(step)])
    return int(state.generate_state(1, np.uint64)[0] >> np.uint64(1))


def make_eval_actor(policy: FlowVLAPolicy, replan_steps: int, *, seed: int = 0):
    """``MultiStepActorWrapper`` over (episode noise -> policy): a query every ``r`` actions,
    decoded from :class:`EpisodeNoise`."""
    cfg = policy.config
    noise = EpisodeNoise(cfg.H, cfg.model_action_dim, seed=seed, device=policy.action_low.device)
    return MultiStepActorWrapper(
        TensorDictSequential(noise, policy),
        n_steps=cfg.H,
        replan_interval=replan_steps,
        chunk_keys=[CHUNK_KEY],
    )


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


def collector_env(env_factory, queue, H: int, action_dim: int, **kwargs) -> TransformedEnv:
    """One collector worker's env: the evaluation env with InitTracker, the chunk primer and
    a StepCounter (the transforms the batched path adds in the main process)."""
    from torchrl_flowvla.policies.flow_vla import chunk_transforms

    env = TransformedEnv(env_factory(queue, **kwargs), chunk_transforms(H, action_dim))
    env.append_transform(StepCounter())
    return env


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
    """One reset observation of ``suite``/``task`` rendered for ``policy`` (batch ``[1]``)."""
    cfg = policy.config
    env = TabletopEnv(
        suite,
        task,
        image_size=cfg.image_size,
        wrist_camera="wrist" if "wrist_image" in cfg.cameras else None,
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
