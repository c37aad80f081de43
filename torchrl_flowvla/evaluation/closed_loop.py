"""Closed-loop evaluation of a :class:`~torchrl_flowvla.policies.FlowVLAPolicy` on the
tabletop suites.

An evaluation is a list of jobs ``(suite, task, init_index)`` run once per flow-step
count ``fs``. Env workers (a ``ParallelEnv``; one in-process env for ``workers=1``) claim
jobs from one :class:`~torchrl_flowvla.envs.jobs.EpisodeQueue`, so every episode starts
from exactly its init state whatever the worker count. The policy queries every ``r``
actions (each query's ``r`` actions executed in one TorchRL step by ``MultiAction``, or
handed out one a step by ``MultiStepActorWrapper``: :mod:`.actors`) and decodes from noise
seeded by ``(task, init_index, seed, step)``: fs=1 and fs=10 see the same init states and
the same noise draws (paired). Each finished episode is appended to ``episodes.jsonl`` at
once, so a killed evaluation resumes where it stopped.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data (the policy integrates 0 -> 1).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from functools import partial
from pathlib import Path

from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from torchrl_flowvla.envs.jobs import EpisodeQueue
from torchrl_flowvla.envs.libero import (
    make_libero_eval_env,
)
from torchrl_flowvla.evaluation.actors import (
    chunked_env,
    collector_env,
    make_eval_actor,
    make_eval_env,
    make_eval_workers,
)
from torchrl_flowvla.evaluation.backends import (
    EpisodeRecorder,
    PassState,
    run_batched,
    run_collector,
    video_jobs,
)
from torchrl_flowvla.evaluation.config import (
    EvalConfig,
    EvaluationError,
)
from torchrl_flowvla.evaluation.latency import torch_threads
from torchrl_flowvla.evaluation.store import CellStore, policy_digests
from torchrl_flowvla.policies import FlowVLAPolicy

# the evaluator's parts live in evaluation/{config,store,actors,backends,latency}.py, each
# imported from there (the public names: torchrl_flowvla.evaluation)
__all__ = ["Evaluator"]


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
        backend: ``"collector"`` (a ``MultiAsyncCollector``: each worker runs its env and
            its own policy copy), ``"batched"`` (lockstep ``ParallelEnv`` workers, the policy in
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
        skip_renders: with the default env (:func:`make_eval_env`) and a local backend,
            render the cameras only on the steps where the policy queries (every
            ``replan``-th, ``TabletopEnv(render_every=)``), every step of a video episode;
            the episodes are the same with it off (tested episode for episode). Off: every
            step renders.
        chunk_steps: with the default env and a local backend, execute each query's ``r``
            actions inside one TorchRL step (TorchRL's ``MultiAction``,
            :func:`~torchrl_flowvla.evaluation.actors.chunked_env`), so the transforms, the
            worker round trip and the collector's bookkeeping are paid once a query, not
            once an action; the episodes are the same with it off (tested episode for
            episode). Video episodes, which need every step's frame, run one action a step.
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
        skip_renders: bool = True,
        chunk_steps: bool = True,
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
        # only our env knows render_every, and the Ray queue keeps no video marks
        ours = env_factory is make_eval_env and backend != "ray"
        self.render_every = config.replan if skip_renders and ours else None
        # the actions one TorchRL step executes (None: one, through MultiStepActorWrapper)
        self.chunked = config.replan if chunk_steps and ours else None
        self.jobs = config.jobs()
        self.store = CellStore(self.out_dir, config)
        self.recorder = EpisodeRecorder(self.store, policy.config.H, self.label)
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
        if not self.config.libero:
            out["suite_version"] = self.config.suite_version
        if self.render_every is not None:
            out["render_every"] = self.render_every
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
        digest, *legacy = policy_digests(self.policy)
        identity = {"policy": digest, "label": self.label, **self.config.identity()}
        self.store.claim(identity, legacy=tuple(legacy), overwrite=overwrite)

    # -- results ---------------------------------------------------------------------------------
    @property
    def jsonl(self) -> Path:
        return self.store.jsonl

    def finished(self) -> list[dict]:
        """The well-formed rows of this evaluation already in ``episodes.jsonl``."""
        return self.store.finished()

    # -- running -----------------------------------------------------------------------------------
    def run(self) -> list[dict]:
        """Runs every pending episode (every fs, every job) and returns all rows, resumed
        ones included, in job order."""
        self.store.repair()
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

    def _make_env(self, queue: EpisodeQueue, chunked: int | None) -> TransformedEnv:
        return make_eval_workers(
            self.policy,
            queue,
            self.config.workers,
            env_factory=self.env_factory,
            max_steps=self.config.max_steps,
            perturbation=self.config.perturbation,
            suite_version=None if self.config.libero else self.config.suite_version,
            render_every=self.render_every,
            chunked=chunked,
        )

    def _sub_passes(self, jobs: list) -> list[tuple[list, set, int | None]]:
        """``(jobs, video job indices, chunked)`` of each sub-pass of one fs pass: all jobs
        in one, or, chunked, the video jobs one action a step and then the rest chunked."""
        videos = video_jobs(jobs, self.config.videos)
        if self.chunked is None:
            return [(jobs, videos, None)]
        framed = [j for k, j in enumerate(jobs) if k in videos]
        rest = [j for k, j in enumerate(jobs) if k not in videos]
        out = [(framed, set(range(len(framed))), None)] if framed else []
        return out + ([(rest, set(), self.chunked)] if rest else [])

    def _run_pending(self, pending: dict, total: int, already: int) -> None:
        first = next(v for v in pending.values() if v)
        if self.backend == "ray":
            from torchrl_flowvla.evaluation.ray_backend import RayEpisodeQueue, connect_ray

            connect_ray(self.ray_address, self.config.workers)
            queue = RayEpisodeQueue(str(self.out_dir / "queue"), first)
        else:
            queue = EpisodeQueue(self.out_dir / "queue", first)
        envs: dict = {}  # the batched backend's workers, one pool per chunking
        bar = tqdm(total=total, initial=already, desc="episodes", disable=not self.progress)
        successes = [r["success"] for r in self.finished()]
        masked_before = self.policy.encoder.masked
        self.policy.mask_components(self.config.mask)
        state = None
        try:
            for fs, pass_jobs in pending.items():
                for jobs, videos, chunked in self._sub_passes(pass_jobs):
                    if self.render_every is not None:
                        queue.load(jobs, every_frame=videos)
                    else:
                        queue.load(jobs)
                    if self.backend == "batched" and chunked not in envs:
                        envs[chunked] = self._make_env(queue, chunked)
                    state = PassState(fs, jobs, videos, bar, successes)
                    self._run_pass(queue, envs.get(chunked), state, chunked)
        except EvaluationError:
            raise
        except Exception as err:
            raise EvaluationError(
                f"the evaluation failed ({type(err).__name__}: {err}) while running jobs "
                f"{state.in_flight if state else []}; {len(self.finished())} finished episodes "
                f"are kept in {self.jsonl}: run it again to resume"
            ) from err
        finally:
            self.policy.encoder.masked = masked_before
            bar.close()
            if hasattr(queue, "close"):
                queue.close()
            for env in envs.values():
                try:
                    env.close(raise_if_closed=False)
                except Exception:  # noqa: BLE001 - a crashed worker may refuse a clean close
                    pass

    def _run_pass(self, queue: EpisodeQueue, env, state: PassState, chunked: int | None) -> None:
        actor = make_eval_actor(
            self.policy,
            self.config.replan,
            fs=state.fs,
            seed=self.config.seed,
            noise_scale=self.config.noise_scale,
            chunked=chunked is not None,
        )
        if self.backend == "batched":
            run_batched(env, actor, state, self.recorder)
            return
        ray = self.backend == "ray"
        kwargs = {**self._env_kwargs(), **({"release_render_context": True} if ray else {})}
        if chunked is not None:
            factory = partial(chunked_env, self.env_factory, queue, replan=chunked, **kwargs)
        else:
            cfg = self.policy.config
            factory = partial(
                collector_env, self.env_factory, queue, cfg.H, cfg.action_dim, **kwargs
            )
        run_collector(
            factory,
            actor,
            queue,
            self.config.workers,
            state,
            self.recorder,
            ray=ray,
            actions_per_step=chunked or 1,
        )
