"""The tabletop recipe's config schema: :class:`TabletopRunConfig`, registered in Hydra's
``ConfigStore`` as ``tabletop_vla_schema`` (as TorchRL's
``torchrl/trainers/algorithms/configs`` registers its dataclasses).

Each section is a dataclass, and the sections that configure a library object are derived
from that object's own dataclass, so their fields and defaults live once:

- ``policy``: :class:`~torchrl_flowvla.policies.FlowVLAConfig`'s fields, but the five that
  come from the data (``action_dim``, ``state_dim``, ``image_size``, ``vocab``) and the
  schedule (the run's top-level ``schedule``);
- ``train``: :class:`~torchrl_flowvla.training.TrainerConfig`'s fields, plus the batch and
  the loader's draw thread, with the recipe's own defaults (a smaller model trains at a
  higher learning rate than the paper's);
- ``closed_loop``: :class:`~torchrl_flowvla.evaluation.EvalConfig`'s fields that a run's
  evaluation takes (``suites``/``tasks`` null: the trained ones), or null for none.

The recipe's ``config.yaml`` only picks the schema and a preset; every preset only
overrides. A key that is not in the schema is refused at composition (Hydra's
"Key 'x' not in 'TabletopRunConfig'"), so a misspelt override fails before any work.

The dataclasses are mirrors: OmegaConf needs mutable nodes and ``Optional``/``List``
types, while the library's configs are frozen and checked in ``__post_init__``; the
section is turned into the library's config (and checked) when the run starts.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

from torchrl_flowvla.data.chunk_loader import LoaderOptions
from torchrl_flowvla.envs.perturbations import ROBUSTNESS_PROBES
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.policies.config import FlowVLAConfig, VLMConfig
from torchrl_flowvla.training.config import TrainerConfig

__all__ = [
    "SCHEMAS",
    "SCHEMA_NAME",
    "ClosedLoopSection",
    "DataSection",
    "HeldoutSection",
    "PolicySection",
    "ScheduleCellsSection",
    "SchedulesConfig",
    "StudiesConfig",
    "TabletopRunConfig",
    "TrainSection",
    "VLMSection",
    "mirror",
    "register_configs",
]

#: the ConfigStore name of :class:`TabletopRunConfig` (``defaults: [tabletop_vla_schema]``)
SCHEMA_NAME = "tabletop_vla_schema"
#: FlowVLAConfig fields the recipe fills from the dataset and the run's schedule
POLICY_FROM_RUN = ("action_dim", "state_dim", "image_size", "vocab", "schedule")


def _omegaconf_type(hint: Any, mirrors: Mapping[type, type]) -> Any:
    """A type hint as OmegaConf takes it: ``X | None`` -> ``Optional[X]``, a tuple or a
    sequence -> ``List``, a (frozen) config dataclass -> its mirror."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) != 1:
            raise TypeError(f"cannot mirror the union {hint!r}")
        return Optional[_omegaconf_type(rest[0], mirrors)]  # noqa: UP045 (OmegaConf's form)
    if origin in (tuple, list, Sequence) or hint in (tuple, list):
        item = args[0] if args else Any
        return list[_omegaconf_type(item, mirrors)]
    return mirrors.get(hint, hint)


def mirror(
    cls: type,
    name: str,
    *,
    exclude: Sequence[str] = (),
    defaults: Mapping[str, Any] | None = None,
    hints: Mapping[str, Any] | None = None,
    extra: Sequence[tuple[str, Any, Any]] = (),
    mirrors: Mapping[type, type] | None = None,
    doc: str | None = None,
) -> type:
    """A mutable dataclass with ``cls``'s fields (minus ``exclude``) and defaults (but
    ``defaults``; ``hints`` replaces a field's type), then the ``extra`` ``(name, type,
    default)`` fields: a Hydra schema node for a frozen library config."""
    defaults, hints, mirrors = dict(defaults or {}), dict(hints or {}), dict(mirrors or {})
    resolved = typing.get_type_hints(cls)
    unknown = sorted((set(defaults) | set(hints) | set(exclude)) - set(resolved))
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}")
    fields = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        hint = hints.get(f.name, _omegaconf_type(resolved[f.name], mirrors))
        if f.name in defaults:
            value = defaults[f.name]
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = "???"  # required: OmegaConf's MISSING
        fields.append((f.name, hint, _field(value)))
    fields += [(n, t, _field(v)) for n, t, v in extra]
    made = dataclasses.make_dataclass(name, fields)
    made.__module__ = __name__
    made.__doc__ = doc or f"The Hydra schema of :class:`{cls.__qualname__}` ({cls.__module__})."
    return made


def _field(value: Any) -> dataclasses.Field:
    """A field of ``value``; a container (a tuple becomes a list) is copied per instance."""
    if isinstance(value, tuple | list | dict):
        value = list(value) if isinstance(value, tuple) else value
        return dataclasses.field(default_factory=functools.partial(copy.deepcopy, value))
    return dataclasses.field(default=value)


VLMSection = mirror(VLMConfig, "VLMSection")
PolicySection = mirror(
    FlowVLAConfig,
    "PolicySection",
    exclude=POLICY_FROM_RUN,
    mirrors={VLMConfig: VLMSection},
    doc="The recipe's ``policy``: FlowVLAConfig's fields, but those the data and the "
    "run's ``schedule`` fill in.",
)
TrainSection = mirror(
    TrainerConfig,
    "TrainSection",
    defaults={  # the recipe's 0.28M-parameter policy (the paper's VLA values: TrainerConfig)
        "steps": 6000,
        "lr": 3.0e-4,
        "final_lr": 3.0e-5,
        "warmup_steps": 300,
        "backbone_lr_mult": 1.0,
        "checkpoint_every": 500,
    },
    extra=[
        ("batch_size", int, 64),
        # a background draw thread: measured slower on 2 cores (benchmarks/README.md)
        ("prefetch", bool, False),
        ("stop_after", Optional[int], None),  # noqa: UP045  stop after this many steps (tests)
    ],
    doc="The recipe's ``train``: TrainerConfig's fields (``keep_every``, which checkpoints "
    "stay on disk, is not part of the run's hash), plus the batch size, the loader's draw "
    "thread and ``stop_after`` (an interruption, for tests).",
)
ClosedLoopSection = mirror(
    EvalConfig,
    "ClosedLoopSection",
    exclude=("perturbation", "mask"),
    hints={"suites": Optional[list[str]], "suite_version": Optional[int]},  # noqa: UP045
    defaults={"suites": None, "init_states": 10, "fs": (1, 10), "suite_version": None},
    doc="The run's closed-loop evaluation: EvalConfig's fields; ``suites``/``tasks`` null "
    "evaluate the trained ones, ``suite_version`` null the version of the trained demos.",
)


@dataclasses.dataclass
class DataSection(LoaderOptions):
    """The recipe's ``data``: which demos, how they are split, and how they are drawn (the
    fields of :class:`~torchrl_flowvla.data.chunk_loader.LoaderOptions`, inherited)."""

    #: the demo dataset (``python -m torchrl_flowvla.data.tabletop_demos``), or a
    #: LeRobot-format root (``meta/info.json``; :mod:`torchrl_flowvla.data.lerobot_format`)
    path: Optional[str] = "data/tabletop"  # noqa: UP045
    #: LeRobot column -> canonical key, or a name (``ours`` | ``openpi_libero`` |
    #: ``lerobot``); null: physical-intelligence/libero's names
    key_map: Any = None
    write_if_missing: bool = True  # write the tabletop demos when the path holds none
    #: the trained tasks; both null: every episode of the dataset
    suites: Optional[list[str]] = dataclasses.field(  # noqa: UP045
        default_factory=lambda: ["spatial", "object", "goal", "long"]
    )
    tasks: Optional[list[int]] = dataclasses.field(default_factory=lambda: list(range(10)))  # noqa: UP045
    n_per_task: int = 50
    image_size: int = 64  # what the policy is built for: a dataset of another size is refused
    #: a LeRobot dataset's cameras resized to ``image_size`` at load (OpenPI's LIBERO
    #: transform: its 256x256 frames to the model's size)
    resize: bool = False
    action_dim: int = 4
    #: the tabletop benchmark's version (envs.suites.SUITE_VERSIONS) the demos must be of;
    #: null: the dataset's own (SUITE_VERSION when it is written). Not hashed: the dataset's
    #: config, which the run key holds, records it.
    suite_version: Optional[int] = None  # noqa: UP045
    #: DART demos (tabletop_demos dart_noise): the noise std the demos must have been
    #: written with, and that a missing set is written with (0: plain demos); null: the
    #: dataset's own (plain when written). Not hashed, like suite_version: the dataset's
    #: config records it.
    dart_noise: Optional[float] = None  # noqa: UP045
    holdout: float = 0.1  # fraction of each task's episodes held out (whole episodes)
    split_seed: int = 0


@dataclasses.dataclass
class HeldoutSection:
    """The recipe's ``eval``: the held-out fixed-time v-MSE profile."""

    t_points: int = 21  # on ``linspace(0, 1, t_points)``
    heldout_samples: int = 512


@dataclasses.dataclass
class TabletopRunConfig:
    """One tabletop run: data, schedule, policy, training, and an optional closed-loop
    evaluation (paper coordinate: ``t = 0`` noise, ``t = 1`` data)."""

    out_dir: str = "runs/tabletop_vla"
    device: str = "cpu"
    logger: str = "csv"  # csv | wandb (offline) | none
    #: torch threads; 1 when other jobs share the CPU (2 threads beside a busy process ran
    #: ~10x slower on 2 cores). Not part of the run's hash.
    threads: Optional[int] = None  # noqa: UP045
    resume: bool = True  # continue a cached run of the same config from its last checkpoint
    #: the preset it was composed at, recorded in its results (null: the Hydra app's
    #: ``preset`` choice, or "?"); names where it ran, never part of the run's hash
    preset_name: Optional[str] = None  # noqa: UP045
    data: DataSection = dataclasses.field(default_factory=DataSection)
    #: any time schedule: uniform, "shift(3)", pure_noise, ... (the policy's default)
    schedule: str = FlowVLAConfig.schedule
    policy: PolicySection = dataclasses.field(default_factory=PolicySection)  # type: ignore[valid-type]
    train: TrainSection = dataclasses.field(default_factory=TrainSection)  # type: ignore[valid-type]
    #: a ClosedLoopSection (checked against it when the run reads it: a None node cannot
    #: take a dict override in OmegaConf, so the field itself is untyped), or null: none
    closed_loop: Any = None
    eval: HeldoutSection = dataclasses.field(default_factory=HeldoutSection)


ScheduleCellsSection = mirror(
    EvalConfig,
    "ScheduleCellsSection",
    exclude=("perturbation", "mask", "fs", "init_indices"),
    hints={"suites": list[str], "tasks": list[int], "suite_version": Optional[int]},  # noqa: UP045
    defaults={"tasks": tuple(range(10)), "init_states": 10, "workers": 2, "suite_version": None},
    doc="The schedule study's cells: EvalConfig's fields but ``fs`` (the study's own, per "
    "schedule) and ``init_indices``; r = H = 10, the paper's setting. ``suite_version`` "
    "null: the version of the demos at ``data_path``.",
)


@dataclasses.dataclass
class SchedulesConfig:
    """The paper's H10 time-schedule table (``recipes/tabletop_schedules``): one
    ``tabletop_vla`` policy per schedule, each evaluated at every ``fs`` on the same
    episodes and noise."""

    out_dir: str = "runs/tabletop_schedules"
    device: str = "cpu"
    logger: str = "none"
    threads: Optional[int] = 1  # noqa: UP045  per process: the training and the evaluator
    #: schedules trained at once, each its own process (2 one-thread trainings ran 6.2
    #: steps/s each here, one two-thread 9.5)
    parallel_runs: int = 1
    schedules: list[str] = dataclasses.field(
        default_factory=lambda: ["uniform", "shift(3)", "shift(4)", "shift(8)", "pure_noise"]
    )
    fs: list[int] = dataclasses.field(default_factory=lambda: [1, 10])
    #: no ordinary 10-step trajectory (the paper's pure-noise row)
    one_step_only: list[str] = dataclasses.field(default_factory=lambda: ["pure_noise"])
    train_preset: str = "cpu"  # the tabletop_vla preset each policy is trained with
    data_path: str = "data/tabletop"
    #: more tabletop_vla overrides, e.g. ["train.steps=12000"]
    train_overrides: list[str] = dataclasses.field(default_factory=list)
    closed_loop: ScheduleCellsSection = dataclasses.field(default_factory=ScheduleCellsSection)  # type: ignore[valid-type]
    #: more training seeds (``train.seed``) of the schedules in ``seed_schedules``: each
    #: policy trained again and evaluated on the same cells, so the summary shows how much
    #: of a difference is training noise (the table and the claims stay on the preset's seed)
    extra_seeds: list[int] = dataclasses.field(default_factory=list)
    seed_schedules: list[str] = dataclasses.field(default_factory=lambda: ["uniform", "shift(4)"])
    #: the headline cells, ``schedule@fs`` (e.g. ``shift(4)@1``), evaluated again on
    #: ``headline_init_states`` init states per task, paired with one another
    headline: list[str] = dataclasses.field(default_factory=list)
    headline_init_states: int = 50  # LIBERO's protocol


@dataclasses.dataclass
class LongSection:
    """The long-suite policies of the horizon and padded studies."""

    suite: str = "long"
    tasks: list[int] = dataclasses.field(default_factory=lambda: [0, 1])
    train_preset: str = "cpu"
    train_overrides: list[str] = dataclasses.field(default_factory=list)  # more tabletop_vla ones


@dataclasses.dataclass
class ConditionsSection:
    """The H10 shift(4) policy with one component removed."""

    schedule: Any = "shift(4)"
    components: list[str] = dataclasses.field(
        default_factory=lambda: ["image", "language", "wrist", "state"]
    )
    #: drop: trained without it; mask: masked at evaluation
    ways: list[str] = dataclasses.field(default_factory=lambda: ["drop", "mask"])
    fs: list[int] = dataclasses.field(default_factory=lambda: [1])  # the paper's table: one step


@dataclasses.dataclass
class HorizonSection:
    H: list[int] = dataclasses.field(default_factory=lambda: [10, 20, 30, 40])
    schedules: list[Any] = dataclasses.field(default_factory=lambda: ["uniform", "shift(4)"])


@dataclasses.dataclass
class ReplanSection:
    r: list[int] = dataclasses.field(default_factory=lambda: [1, 2, 5, 10])
    schedules: list[Any] = dataclasses.field(
        default_factory=lambda: ["uniform", "shift(3)", "shift(4)", "shift(8)", "pure_noise"]
    )
    one_step_only: list[str] = dataclasses.field(default_factory=lambda: ["pure_noise"])


@dataclasses.dataclass
class PaddedSection:
    schedules: list[Any] = dataclasses.field(default_factory=lambda: ["uniform", "shift(3)"])
    H: int = 10


@dataclasses.dataclass
class RobustnessSection:
    schedule: Any = "shift(4)"
    probes: list[str] = dataclasses.field(default_factory=lambda: list(ROBUSTNESS_PROBES))
    #: the schedule study's policies of these schedules on ``layout_shuffle`` (the object
    #: suite, LIBERO-Pro's Position), at the study's fs, beside LIBERO-Pro's own numbers
    position_schedules: list[Any] = dataclasses.field(default_factory=list)
    position_init_states: int = 40  # per object task (10 tasks: 400 episodes per cell)


@dataclasses.dataclass
class ShiftSweepSection:
    #: H10, from the schedule study
    schedules: list[Any] = dataclasses.field(
        default_factory=lambda: ["uniform", "shift(3)", "shift(4)", "shift(8)"]
    )
    horizon_H: list[int] = dataclasses.field(default_factory=lambda: [20])  # long-suite ones


@dataclasses.dataclass
class ProfilesSection:
    #: read from <root>/<name>/<preset>
    recipes: list[str] = dataclasses.field(
        default_factory=lambda: ["toy_ring", "mnist_image_to_text", "class_to_image"]
    )


@dataclasses.dataclass
class StudiesConfig:
    """The paper's remaining VLA studies (``recipes/tabletop_studies``), one ``study`` per
    invocation; every policy a cached ``tabletop_vla`` run, every cell a cached evaluation."""

    study: str = "conditions"
    root: str = "runs"  # every study and recipe writes under <root>/<name>/<preset>
    preset_name: str = "${hydra:runtime.choices.preset}"
    out_dir: str = "${root}/tabletop_${study}/${preset_name}"
    #: the schedule study's policies (policy folders do not follow out_dir, where reports go)
    schedules_dir: str = "${root}/tabletop_schedules/${preset_name}"
    long_train_dir: str = "${root}/tabletop_horizon/${preset_name}/train"  # long-suite policies
    conditions_train_dir: str = "${root}/tabletop_conditions/${preset_name}/train"  # drop ones
    data_path: str = "data/tabletop"
    device: str = "cpu"
    logger: str = "none"
    threads: Optional[int] = 1  # noqa: UP045  per process: the trainings and the evaluator
    parallel_runs: int = 1  # trainings at once, each its own process
    #: false: train nothing, report what is cached (a study spanning sessions)
    train_missing: bool = True
    fs: list[int] = dataclasses.field(default_factory=lambda: [1, 10])
    #: the H10 cells (policies of the schedule study)
    closed_loop: ScheduleCellsSection = dataclasses.field(default_factory=ScheduleCellsSection)  # type: ignore[valid-type]
    long: LongSection = dataclasses.field(default_factory=LongSection)
    conditions: ConditionsSection = dataclasses.field(default_factory=ConditionsSection)
    horizon: HorizonSection = dataclasses.field(default_factory=HorizonSection)
    replan: ReplanSection = dataclasses.field(default_factory=ReplanSection)
    padded: PaddedSection = dataclasses.field(default_factory=PaddedSection)
    robustness: RobustnessSection = dataclasses.field(default_factory=RobustnessSection)
    shift_sweep: ShiftSweepSection = dataclasses.field(default_factory=ShiftSweepSection)
    profiles: ProfilesSection = dataclasses.field(default_factory=ProfilesSection)


#: ConfigStore name -> schema (each recipe's ``config.yaml`` names its own first)
SCHEMAS = {
    SCHEMA_NAME: TabletopRunConfig,
    "tabletop_schedules_schema": SchedulesConfig,
    "tabletop_studies_schema": StudiesConfig,
}


def register_configs() -> None:
    """Stores every schema of :data:`SCHEMAS` in Hydra's ConfigStore (idempotent; importing
    this module calls it)."""
    for name, node in SCHEMAS.items():
        ConfigStore.instance().store(name=name, node=node)


register_configs()  # on import, as TorchRL's config modules do: Hydra finds the schema
