"""The tabletop recipe's config: composed from this package's ``conf/tabletop_vla`` over
the schema (:mod:`torchrl_flowvla.experiments.schema`), checked before any work, and turned
into the library's configs (``FlowVLAConfig``, ``TrainerConfig``, ``EvalConfig``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path

import omegaconf
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.components.backbones import check_vlm_paths
from torchrl_flowvla.data.chunk_loader import LOADER_OPTIONS, LoaderOptions
from torchrl_flowvla.data.lerobot_format import is_lerobot_dataset
from torchrl_flowvla.envs import get_task
from torchrl_flowvla.envs.libero import LIBERO_SUITES, check_libero_job
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.experiments.schema import ClosedLoopSection, TabletopRunConfig
from torchrl_flowvla.policies import FlowVLAConfig
from torchrl_flowvla.training.config import TrainerConfig

#: the package holding the recipes' Hydra configs (``<recipe>/config.yaml``, ``preset/*.yaml``)
CONF_MODULE = "torchrl_flowvla.experiments.conf"
#: the ``train`` keys that are the Trainer's (the others are the batch and the loader's)
TRAINER_FIELDS = tuple(f.name for f in dataclasses.fields(TrainerConfig))
NAME = "tabletop_vla"


def say(text: str) -> None:
    print(f"[{NAME}] {text}", flush=True)


# -- the config ------------------------------------------------------------------------------
def conf_dir(recipe: str = NAME) -> Path:
    """The folder of a tabletop recipe's Hydra config (``tabletop_vla``,
    ``tabletop_schedules``), in this package."""
    path = Path(str(resources.files(CONF_MODULE))) / recipe
    if not (path / "config.yaml").exists():
        raise ValueError(f"no recipe config {recipe!r} under {path.parent}")
    return path


def config_from_container(container: Mapping) -> DictConfig:
    """A composed config (a plain container, as it crosses a process boundary) checked
    against the schema again: typed, and a key outside it refused by name."""
    cfg = OmegaConf.merge(OmegaConf.structured(TabletopRunConfig), dict(container))
    OmegaConf.set_struct(cfg, False)
    return cfg


def compose_config(
    preset: str, overrides: Sequence[str] = (), values: Mapping[str, object] | None = None
) -> DictConfig:
    """The recipe's config at ``preset``, then ``values`` (dotted key -> Python value), then
    Hydra-grammar ``overrides`` (``key=value``, lists and dicts in Hydra's syntax), as
    ``python recipes/tabletop_vla/train.py preset=PRESET KEY=VALUE... OVERRIDES...``
    composes it. It works inside a running Hydra app (a study), where Hydra's own
    ``compose`` cannot start."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    root = conf_dir()
    path = root / "preset" / f"{preset}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ValueError(f"tabletop_vla has no preset {preset!r}; its presets: {known}")
    recipe = OmegaConf.load(root / "config.yaml")
    recipe.pop("defaults", None)
    recipe.pop("hydra", None)
    del recipe["out_dir"]  # ${hydra:runtime.choices.preset}, which this sets below
    cfg = OmegaConf.merge(OmegaConf.structured(TabletopRunConfig), recipe)
    cfg.out_dir = f"runs/{NAME}/{preset}"
    cfg = OmegaConf.merge(cfg, OmegaConf.load(path))
    OmegaConf.set_struct(cfg, True)  # a key outside the schema is refused, as Hydra does
    if isinstance(cfg.closed_loop, DictConfig):  # untyped in the schema: eval_config checks
        OmegaConf.set_struct(cfg.closed_loop, False)  # its keys against ClosedLoopSection
    for key, value in (values or {}).items():
        OmegaConf.update(cfg, key, value)
    for override in OverridesParser.create().parse_overrides([str(o) for o in overrides]):
        OmegaConf.update(cfg, override.key_or_group, override.value())
    cfg.preset_name = preset
    OmegaConf.set_struct(cfg, False)
    return cfg


def trainer_config(cfg: DictConfig) -> TrainerConfig:
    return TrainerConfig(**{k: cfg.train[k] for k in TRAINER_FIELDS if k in cfg.train})


def policy_config(
    cfg: DictConfig, *, image_size: int, action_dim: int, state_dim: int, vocab
) -> FlowVLAConfig:
    fields = OmegaConf.to_container(cfg.policy, resolve=True, throw_on_missing=True)
    return FlowVLAConfig(
        **fields,
        schedule=cfg.schedule,
        image_size=image_size,
        action_dim=action_dim,
        state_dim=state_dim,
        vocab=tuple(vocab),
    )


def eval_config(cfg: DictConfig, data_version: int | None = None) -> EvalConfig:
    """The closed-loop evaluation: the trained suites and tasks unless ``closed_loop`` names
    others, at the suite version ``closed_loop.suite_version`` names, else the trained
    demos' (``data_version``: the opened dataset's; else ``data.suite_version``, else
    :data:`~torchrl_flowvla.envs.suites.SUITE_VERSION`)."""
    try:  # the section's keys and types checked against its schema, its defaults filled in
        c = OmegaConf.merge(OmegaConf.structured(ClosedLoopSection), cfg.closed_loop)
    except omegaconf.errors.OmegaConfBaseException as err:
        raise ValueError(f"closed_loop: {str(err).splitlines()[0]}") from None
    suites = c.suites if c.suites is not None else cfg.data.suites
    tasks = c.tasks if c.tasks is not None else cfg.data.tasks
    if suites is None or tasks is None:
        raise ValueError(
            "closed_loop.suites and closed_loop.tasks must name the evaluated tasks when "
            "data.suites / data.tasks are null (every episode of the dataset)"
        )
    return EvalConfig(
        suites=list(suites),
        tasks=[int(t) for t in tasks],
        init_states=int(c.init_states),
        init_indices=None if c.get("init_indices") is None else [int(i) for i in c.init_indices],
        fs=[int(f) for f in c.fs],
        replan=int(c.replan),
        seed=int(c.seed),
        workers=int(c.workers),
        videos=int(c.videos),
        max_steps=None if c.get("max_steps") is None else int(c.max_steps),
        suite_version=resolve_suite_version(
            c.get("suite_version"), data_version, cfg.data.get("suite_version")
        ),
    )


def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it (the policy's config is
    checked with placeholder data widths; no model is built). The config boundary: the
    schedule is parsed here, once, and ``cfg.schedule`` holds its canonical spec after."""
    if cfg.data.path is None:
        raise ValueError("data.path is null: name the dataset's root (data.path=DIR)")
    try:
        cfg.schedule = schedule_spec(cfg.schedule)
    except (TypeError, ValueError) as err:
        raise ValueError(f"schedule={cfg.schedule!r}: {err}") from None
    trainer_config(cfg)
    policy_cfg = policy_config(cfg, image_size=64, action_dim=4, state_dim=8, vocab=("put",))
    if policy_cfg.backbone == "siglip_gemma":
        check_vlm_paths(policy_cfg.vlm)  # the local checkpoint and tokenizer, before any work
    if (cfg.data.suites is None) != (cfg.data.tasks is None):
        raise ValueError(
            f"data.suites={cfg.data.suites!r} and data.tasks={cfg.data.tasks!r}: set both "
            "(the trained tasks) or neither (null: every episode of the dataset)"
        )
    for suite, task in trained_tasks(cfg) or ():
        if suite in LIBERO_SUITES:  # a LeRobot LIBERO dataset's tasks (no env needed)
            check_libero_job(suite, task, 0)
        else:
            get_task(suite, task)
    if cfg.data.get("resize") and not is_lerobot_dataset(cfg.data.path):
        raise ValueError(
            f"data.resize=true resizes a LeRobot dataset's cameras; {cfg.data.path} is not one"
        )
    try:
        resolve_suite_version(cfg.data.get("suite_version"))
    except ValueError as err:
        raise ValueError(f"data.{err}") from None
    if int(cfg.train.batch_size) < 1:
        raise ValueError(f"train.batch_size must be >= 1, got {cfg.train.batch_size!r}")
    try:
        LoaderOptions(**{k: cfg.data[k] for k in LOADER_OPTIONS}).check()
    except ValueError as err:
        raise ValueError(f"data.{err}") from None
    if int(cfg.eval.t_points) < 2 or int(cfg.eval.heldout_samples) < 1:
        raise ValueError("eval.t_points must be >= 2 and eval.heldout_samples >= 1")
    if not 0.0 < float(cfg.data.holdout) < 1.0:
        raise ValueError(f"data.holdout must be in (0, 1), got {cfg.data.holdout!r}")
    if str(cfg.device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device={cfg.device!r} but CUDA is not available")
    if cfg.closed_loop is not None:
        eval_config(cfg).check_policy(policy_cfg)  # the config alone: no model is built


def trained_tasks(cfg: DictConfig) -> list[tuple[str, int]] | None:
    """The ``(suite, task)`` pairs the run trains on; None (``data.suites`` and
    ``data.tasks`` null) for every episode of the dataset."""
    if cfg.data.suites is None:
        return None
    return [(str(s), int(t)) for s in cfg.data.suites for t in cfg.data.tasks]
