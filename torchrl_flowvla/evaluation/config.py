"""What a closed-loop evaluation is: :class:`EvalConfig` (the jobs, the decoders, the
execution), its episode keys and :class:`EvaluationError`."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components.samplers import check_noise_scale
from torchrl_flowvla.envs import SUITES, TASKS_PER_SUITE, get_task
from torchrl_flowvla.envs import suites as T
from torchrl_flowvla.envs.jobs import check_jobs
from torchrl_flowvla.envs.libero import (
    LIBERO_N_TASKS,
    LIBERO_SUITES,
)
from torchrl_flowvla.envs.perturbations import check_perturbation
from torchrl_flowvla.envs.suites import SUITE_VERSION, check_suite_version
from torchrl_flowvla.io import digest
from torchrl_flowvla.policies.config import COMPONENTS

__all__ = [
    "EVAL_INIT_INDEX",
    "EVAL_JOB",
    "EVAL_TASK_ID",
    "STEP_COUNT",
    "EvalConfig",
    "EvaluationError",
]

EVAL_TASK_ID = ("episode", "task_id")  # [B, 1] int64, suite-major in [0, 40)
EVAL_INIT_INDEX = ("episode", "init_index")  # [B, 1] int64
EVAL_JOB = ("episode", "job")  # [B, 1] int64, -1 for an idle worker
STEP_COUNT = "step_count"  # [B, 1] int64, from StepCounter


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
        suite_version: the tabletop benchmark's version (:data:`~torchrl_flowvla.envs.
            suites.SUITE_VERSIONS`: 1 permutes the object suite's layouts, as every result
            before version 2 was measured; 2 is LIBERO-Object's fixed layout per task).
            Evaluate a policy at the version its demos were written at; another is a probe.
        noise_scale: the decoding temperature ``s``: every query decodes from ``s * x0``
            (the same paired ``x0`` as at 1). 1 is the paper's ``x0 ~ N(0, I)``; 0 decodes
            deterministically.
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
    suite_version: int = SUITE_VERSION
    noise_scale: float = 1.0

    def __post_init__(self) -> None:
        self.suite_version = check_suite_version(self.suite_version)
        self.noise_scale = check_noise_scale(self.noise_scale)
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
                get_task(self.suites[0], task, self.suite_version)  # a task outside [0, 10)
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
                check_perturbation(get_task(suite, task, self.suite_version), self.perturbation)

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
        and ``mask`` only when set, ``suite_version`` only for a tabletop cell past version
        1, ``noise_scale`` only off 1, so older cells keep their keys)."""
        out = dataclasses.asdict(self)
        for field in ("workers", "videos"):
            out.pop(field)
        if out["perturbation"] is None:
            out.pop("perturbation")
        if not out["mask"]:
            out.pop("mask")
        if self.libero or self.suite_version == 1:
            out.pop("suite_version")
        if self.noise_scale == 1.0:
            out.pop("noise_scale")
        out["jobs"] = digest(self.jobs(), 16)
        return out


def _int_at_least(name: str, value, low: int) -> None:
    if not is_int(value) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
