"""The tabletop VLA pipeline as a library: a config, a cached training, cached cells.

    cfg = compose_config("cpu", ["schedule=uniform", "out_dir=runs/u"])
    run = train_policy(cfg)                  # trains, resumes, or reads the run's cache
    cell = evaluate_cell(run, eval_config(cfg), label={"schedule": run.schedule})

- :func:`compose_config` builds the recipe's config from this package's
  ``conf/tabletop_vla`` (its ``config.yaml``, a preset, Hydra-grammar overrides); the recipe
  ``recipes/tabletop_vla/train.py`` is a Hydra main over the same files.
- A **run** is cached under ``out_dir/runs/<run_key>/`` (checkpoints, ``policy.pt`` = the EMA
  weights, ``results.json``, ``summary.md``, figures): a killed training resumes from its
  last checkpoint, a finished one is read back, a corrupt ``policy.pt`` is moved aside and
  recomputed.
- A **cell** is one closed-loop evaluation of a run, cached per episode under
  ``<run>/closed_loop/<cell_key>/``.
- :func:`train_many` trains several configs at once, each in its own process
  (:class:`~concurrent.futures.ProcessPoolExecutor`); results come back as values, never
  through printed lines.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from importlib import resources
from pathlib import Path

import omegaconf
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components import make_time_sampler, velocity_profile
from torchrl_flowvla.components.backbones import check_vlm_paths
from torchrl_flowvla.components.encoders import TaskTokenizer, WordTokenizer
from torchrl_flowvla.data.chunk_loader import check_loader_options, split_episodes
from torchrl_flowvla.data.lerobot_format import LeRobotDemos, is_lerobot_dataset
from torchrl_flowvla.data.source import DemoSource
from torchrl_flowvla.data.tabletop_dataset import TabletopDemos
from torchrl_flowvla.data.tabletop_demos import write_demos
from torchrl_flowvla.envs import get_task
from torchrl_flowvla.envs.libero import LIBERO_SUITES, check_libero_job
from torchrl_flowvla.evaluation.closed_loop import (
    EvalConfig,
    Evaluator,
    probe_observation,
    query_latency,
    torch_threads,
)
from torchrl_flowvla.evaluation.tables import (
    paired_table,
    result_rows,
    schedule_table,
    write_report,
)
from torchrl_flowvla.experiments.schema import ClosedLoopSection, TabletopRunConfig
from torchrl_flowvla.io import (
    DatasetError,
    atomic_write_bytes,
    atomic_write_text,
    digest,
    result_row,
    write_json,
)
from torchrl_flowvla.policies import FlowVLAConfig, FlowVLAPolicy
from torchrl_flowvla.policies.modules import SchemaError
from torchrl_flowvla.training.recipe import Run, environment_record, start_run
from torchrl_flowvla.training.trainer import Trainer, TrainerConfig

__all__ = [
    "CONF_MODULE",
    "Cell",
    "TrainedRun",
    "check_dataset",
    "compose_config",
    "eval_config",
    "evaluate_cell",
    "cell_key",
    "open_demos",
    "policy_config",
    "run_key",
    "train_and_evaluate",
    "train_many",
    "train_policy",
    "trainer_config",
    "validate",
]

#: the package holding the recipes' Hydra configs (``<recipe>/config.yaml``, ``preset/*.yaml``)
CONF_MODULE = "torchrl_flowvla.experiments.conf"
#: the keys of each hashed section when the first runs were cached: they always hash
HASHED_SINCE_THE_FIRST_RUNS = {
    "policy": (
        "H", "model_action_dim", "supervise_padded", "cameras", "encoder_width",
        "tokens_per_camera", "language_layers", "d_model", "depth", "heads", "mlp_dim",
        "dropout", "fs", "normalization", "drop",
    ),
    "train": (
        "steps", "batch_size", "lr", "final_lr", "warmup_steps", "backbone_lr_mult",
        "weight_decay", "clip_grad", "ema_decay", "grad_accum", "amp", "compile", "log_every",
        "checkpoint_every", "keep_last", "seed", "prefetch",
    ),
    "data": ("suites", "tasks", "n_per_task", "holdout", "split_seed"),
}  # fmt: skip
#: the ``data`` keys that are :class:`ChunkLoader` options (checked by ``validate``)
LOADER_OPTIONS = ("random_shift", "color_jitter", "early_steps", "early_weight")
#: the ``train`` keys that are the Trainer's (the others are the batch and the loader's)
TRAINER_FIELDS = tuple(f.name for f in dataclasses.fields(TrainerConfig))
NAME = "tabletop_vla"


def _say(text: str) -> None:
    print(f"[{NAME}] {text}", flush=True)


# -- the config ------------------------------------------------------------------------------
def conf_dir(recipe: str = NAME) -> Path:
    """The folder of a tabletop recipe's Hydra config (``tabletop_vla``,
    ``tabletop_schedules``), in this package."""
    path = Path(str(resources.files(CONF_MODULE))) / recipe
    if not (path / "config.yaml").exists():
        raise ValueError(f"no recipe config {recipe!r} under {path.parent}")
    return path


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
    for key, value in (values or {}).items():
        OmegaConf.update(cfg, key, value)
    for override in OverridesParser.create().parse_overrides([str(o) for o in overrides]):
        OmegaConf.update(cfg, override.key_or_group, override.value())
    OmegaConf.set_struct(cfg, False)
    cfg._preset = preset
    return cfg


def trainer_config(cfg: DictConfig) -> TrainerConfig:
    return TrainerConfig(**{k: cfg.train[k] for k in TRAINER_FIELDS if k in cfg.train})


def policy_config(
    cfg: DictConfig, *, image_size: int, action_dim: int, state_dim: int, vocab
) -> FlowVLAConfig:
    fields = OmegaConf.to_container(cfg.policy, resolve=True, throw_on_missing=True)
    return FlowVLAConfig(
        **fields,
        schedule=make_time_sampler(cfg.schedule).spec,
        image_size=image_size,
        action_dim=action_dim,
        state_dim=state_dim,
        vocab=tuple(vocab),
    )


def eval_config(cfg: DictConfig) -> EvalConfig:
    """The closed-loop evaluation: the trained suites and tasks unless ``closed_loop`` names
    others."""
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
    )


def validate(cfg: DictConfig) -> None:
    """Fails before any work on a bad config value, naming it (the policy's config is
    checked with placeholder data widths; no model is built)."""
    if cfg.data.path is None:
        raise ValueError("data.path is null: name the dataset's root (data.path=DIR)")
    make_time_sampler(cfg.schedule)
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
    if int(cfg.train.batch_size) < 1:
        raise ValueError(f"train.batch_size must be >= 1, got {cfg.train.batch_size!r}")
    try:
        check_loader_options(**{k: cfg.data[k] for k in LOADER_OPTIONS})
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


# -- the data --------------------------------------------------------------------------------
def trained_tasks(cfg: DictConfig) -> list[tuple[str, int]] | None:
    """The ``(suite, task)`` pairs the run trains on; None (``data.suites`` and
    ``data.tasks`` null) for every episode of the dataset."""
    if cfg.data.suites is None:
        return None
    return [(str(s), int(t)) for s in cfg.data.suites for t in cfg.data.tasks]


def open_demos(cfg: DictConfig, *, write: bool = True) -> DemoSource:
    """The dataset: a LeRobot-format root (``meta/info.json``, columns mapped by
    ``data.key_map``), or the tabletop demos, written first with the expert writer when they
    are missing (``data.write_if_missing`` and ``write``)."""
    path = Path(cfg.data.path)
    if is_lerobot_dataset(path):
        key_map = cfg.data.get("key_map")  # a name of KEY_MAPS, or column -> canonical key
        if key_map is not None and not isinstance(key_map, str):
            key_map = OmegaConf.to_container(key_map, resolve=True)
        return LeRobotDemos(
            path,
            key_map=key_map,
            action_dim=int(cfg.data.action_dim),
            image_size=int(cfg.data.image_size) if cfg.data.get("resize") else None,
        )
    if not (path / "manifest.json").exists():
        if cfg.data.suites is None:
            raise DatasetError(
                f"no dataset at {path}, and data.suites is null (every episode of a dataset "
                "that must exist): point data.path at a dataset, or name data.suites/tasks"
            )
        if not (cfg.data.write_if_missing and write):
            raise DatasetError(
                f"no dataset at {path}; write it with: python -m "
                f"torchrl_flowvla.data.tabletop_demos --out {path} --n {cfg.data.n_per_task}"
            )
        write_demos(
            path,
            suites=list(cfg.data.suites),
            tasks=[int(t) for t in cfg.data.tasks],
            n_per_task=int(cfg.data.n_per_task),
        )
    return TabletopDemos(path)


def check_dataset(demos: DemoSource, cfg: DictConfig) -> None:
    """The dataset must hold the asked suites/tasks; its widths come into the policy config."""
    data_cfg = demos.manifest["config"]
    for name in ("image_size", "action_dim"):
        if int(data_cfg[name]) != int(cfg.data[name]):
            raise DatasetError(
                f"{demos.path} has {name}={data_cfg[name]}, the config asks for "
                f"data.{name}={cfg.data[name]}"
            )
    if isinstance(demos, TabletopDemos) and int(data_cfg["n_per_task"]) != int(cfg.data.n_per_task):
        raise DatasetError(
            f"{demos.path} holds {data_cfg['n_per_task']} demos per task, the config asks for "
            f"data.n_per_task={cfg.data.n_per_task}: write that set (python -m "
            f"torchrl_flowvla.data.tabletop_demos --out DIR --n {cfg.data.n_per_task}) and "
            "point data.path at it"
        )
    have = {(e["suite"], e["task"]) for e in demos.manifest["episodes"]}
    want = set(trained_tasks(cfg) or have)
    missing = sorted(want - have)
    if missing:
        raise DatasetError(f"{demos.path} holds no episodes of {missing[:5]} (data.suites/tasks)")
    lengths = [
        e["length"]
        for e in demos.manifest["episodes"]
        if (e["suite"], e["task"]) in want and "length" in e
    ]
    if lengths and int(cfg.policy.H) > min(lengths):
        raise DatasetError(
            f"policy.H={cfg.policy.H} is longer than the shortest episode ({min(lengths)} "
            f"steps) of data.suites/tasks in {demos.path}: the dataset cannot supply a full "
            "chunk of every episode; lower policy.H or choose longer tasks"
        )


def dataset_identity(demos: DemoSource) -> dict:
    """What a run key records of its dataset: its step count and its writer's config."""
    return {"committed_steps": len(demos), **demos.manifest["config"]}


# -- the cache keys --------------------------------------------------------------------------
def run_key(cfg: DictConfig, dataset: Mapping) -> str:
    """Config hash of everything that changes the trained weights."""
    keep = {k: OmegaConf.to_container(cfg[k], resolve=True) for k in ("policy", "train", "data")}
    keep["schedule"] = make_time_sampler(cfg.schedule).spec
    for name in ("path", "write_if_missing", "image_size", "action_dim"):
        keep["data"].pop(name)
    keep["train"].pop("stop_after")
    keep["train"].pop("keep_every", None)  # which checkpoints stay on disk, not the weights
    if keep["data"].get("early_steps", 0) == 0 or keep["data"].get("early_weight", 1) == 1:
        keep["data"].pop("early_steps", None)  # either one at its off value: weighting off
        keep["data"].pop("early_weight", None)
    # a key added after the first runs hashes only off its schema default, so every earlier
    # run keeps its key (the levers, the loader's options, TrainerConfig's betas and eps)
    defaults = OmegaConf.to_container(OmegaConf.structured(TabletopRunConfig))
    for section, first in HASHED_SINCE_THE_FIRST_RUNS.items():
        for name in [n for n in keep[section] if n not in first]:
            if keep[section][name] == defaults[section][name]:
                keep[section].pop(name)
    keep["dataset"] = dict(dataset)
    return digest(keep)


def cell_key(config: EvalConfig, label: Mapping | None = None) -> str:
    """A cell's folder name: its EvalConfig identity, with the rows' label when given (the
    studies' cells; the recipe's own cell is keyed by its EvalConfig alone)."""
    if label is None:
        return digest(config.identity())
    return digest({"eval": config.identity(), "label": dict(label)})


# -- a trained run ---------------------------------------------------------------------------
@dataclasses.dataclass
class TrainedRun:
    """A finished training: its key and folder, the EMA policy, its ``results.json`` and the
    summary's lines (the run's part of ``summary.md``)."""

    key: str
    run_dir: Path
    out_dir: Path
    policy: FlowVLAPolicy
    results: dict
    lines: list[str]
    cached: bool
    run: Run

    @property
    def schedule(self) -> str:
        return self.policy.config.schedule

    def write_results(self) -> None:
        write_json(self.run_dir / "results.json", self.results)
        write_json(self.out_dir / "results.json", self.results)

    def write_summary(self, lines: Sequence[str] | None = None) -> str:
        text = "\n".join(self.lines if lines is None else lines)
        atomic_write_text(self.run_dir / "summary.md", text)
        atomic_write_text(self.out_dir / "summary.md", text)
        return text


def finished_run_dir(cfg: DictConfig) -> Path | None:
    """The folder of ``cfg``'s finished run when it is cached (policy.pt and a complete
    results.json), found without building or training anything; None otherwise (no dataset
    yet included)."""
    try:
        demos = open_demos(cfg, write=False)
        key = run_key(cfg, dataset_identity(demos))
    except (DatasetError, OSError, ValueError):
        return None
    run_dir = Path(cfg.out_dir) / "runs" / key
    try:
        results = json.loads((run_dir / "results.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    done = results.get("steps") == int(cfg.train.steps) and "train_summary" in results
    return run_dir if done and (run_dir / "policy.pt").exists() else None


def _load_finished(run_dir: Path, cfg: DictConfig, policy_cfg, device):
    """``(ema_policy, results)`` of a finished run, or None (not finished, or a corrupt
    cached policy, which is moved aside)."""
    path = run_dir / "results.json"
    if not (cfg.resume and path.exists() and (run_dir / "policy.pt").exists()):
        return None
    results = json.loads(path.read_text())
    if results.get("steps") != int(cfg.train.steps) or "train_summary" not in results:
        return None
    try:
        policy = FlowVLAPolicy.from_checkpoint(
            run_dir / "policy.pt", expect=policy_cfg, device=device
        )
    except SchemaError as err:  # a corrupt or foreign cached policy: refused and recomputed
        aside = run_dir / "policy.pt.corrupt"
        os.replace(run_dir / "policy.pt", aside)
        _say(f"cached policy refused ({err}); moved to {aside}, recomputing")
        return None
    return policy, results


def _param_groups(policy: FlowVLAPolicy, mult: float) -> list[dict]:
    """The condition encoders at the backbone multiplier, the action head at 1."""
    return [
        {"params": list(policy.encoder.parameters()), "lr_mult": mult, "name": "encoders"},
        {"params": list(policy.head.parameters()), "lr_mult": 1.0, "name": "head"},
    ]


def _write_figures(run_dir: Path, history: list[dict], profile: dict, schedule: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_flowvla.evaluation.figures import plot_velocity_profiles
    from torchrl_flowvla.io import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([h["step"] for h in history], [h["loss"] for h in history])
    ax.set_xlabel("step")
    ax.set_ylabel("training v-MSE (loss_flow)")
    ax.set_yscale("log")
    ax.set_title(f"training curve, {schedule}")
    fig.tight_layout()
    save_figure(fig, run_dir / "figure_training.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    plot_velocity_profiles(ax, [(schedule, profile["t"], profile["v_mse"], profile["sem"])])
    fig.tight_layout()
    save_figure(fig, run_dir / "figure_profile.png", dpi=120)
    plt.close(fig)


def _train_and_profile(cfg, run: Run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps):
    """Trains (resuming from the last checkpoint), saves the EMA weights, measures the
    held-out profile and writes the run's results and figures. None when stopped early."""
    device, start = run.device, run.start
    source = demos.chunk_loader(
        policy_cfg.H,
        int(cfg.train.batch_size),
        seed=int(cfg.train.seed),
        episodes=train_eps,
        **{k: cfg.data[k] for k in LOADER_OPTIONS},
    )
    trainer = Trainer(
        policy.loss_module(),
        _param_groups(policy, float(cfg.train.backbone_lr_mult)),
        source,
        trainer_config(cfg),
        model=policy,
        out_dir=run_dir,
        logger=run.logger,
        extra={"policy": policy_cfg.to_dict(), "run": key},
        device=device,
        prefetch=bool(cfg.train.prefetch),
    )
    if cfg.resume and (run_dir / "checkpoints" / "last").exists():
        _say(f"resuming from step {trainer.resume()}")
    trainer.fit(stop_after=cfg.train.stop_after)
    if trainer.step < trainer.config.steps:
        _say(f"stopped at step {trainer.step}; rerun to resume")
        return None
    ema_policy = trainer.inference_model()
    ema_policy.save(run_dir / "policy.pt")

    # the held-out fixed-time v-MSE profile of the inference (EMA) weights
    t_grid = torch.linspace(0, 1, int(cfg.eval.t_points))
    held = demos.chunk_loader(
        ema_policy.config.H,
        int(cfg.eval.heldout_samples),
        seed=int(cfg.train.seed) + 99,
        episodes=held_eps,
    ).sample()
    profile = velocity_profile(
        ema_policy.loss_module(),
        held.to(device),
        t_grid,
        batch_size=128,
        generator=torch.Generator().manual_seed(7),
    )
    schedule = policy_cfg.schedule
    rows = [
        result_row(
            NAME,
            "heldout_v_mse",
            float(v),
            t=float(t),
            sem=float(s),
            schedule=schedule,
            seed=int(cfg.train.seed),
            H=policy_cfg.H,
            fs=None,
            r=None,
        )
        for t, v, s in zip(profile["t"], profile["v_mse"], profile["sem"], strict=True)
    ]
    history = trainer.history
    results = {
        "recipe": NAME,
        "preset": run.preset,
        "run": key,
        "schedule": schedule,
        "params": policy.num_parameters(),
        "steps": trainer.step,
        "train_episodes": len(train_eps),
        "heldout_episodes": len(held_eps),
        "wall_seconds": round(time.time() - start, 1),
        "train_seconds": round(trainer.train_seconds, 1),  # over every resume of the run
        **environment_record(),  # threads and versions: the weights depend on them
        "history": history,
        "rows": rows,
    }
    write_json(run_dir / "results.json", results)
    write_json(run.out_dir / "results.json", results)
    _write_figures(run_dir, history, profile, schedule)
    results["train_summary"] = "\n".join(_profile_lines(cfg, results, policy, profile, history))
    write_json(run_dir / "results.json", results)
    write_json(run.out_dir / "results.json", results)
    return ema_policy, results


def _profile_lines(cfg, results: dict, policy, profile: dict, history: list[dict]) -> list[str]:
    v = profile["v_mse"]
    lines = [
        f"# {NAME}: {results['schedule']}, preset `{results['preset']}`",
        "",
        f"Run `{results['run']}`: {policy.num_parameters() / 1e6:.2f}M parameters, "
        f"{results['steps']} steps of batch {cfg.train.batch_size}, "
        f"{results['train_episodes']} training / {results['heldout_episodes']} held-out "
        f"episodes, wall time {results['wall_seconds']:.0f} s.",
        "",
        f"The run key names the config, not the weights: CPU training is not bit-identical "
        f"across thread counts and instruction sets, so these numbers hold for this machine "
        f"({results['threads']} torch thread(s), torch {results['versions']['torch']}, mujoco "
        f"{results['versions']['mujoco']}); compare runs by their paired tests, over seeds.",
        "",
        (
            "Our own encoders (per-camera CNNs, a word-level instruction encoder)."
            if policy.config.backbone == "cnn"
            else "The SigLIP + Gemma backbone (backbone=siglip_gemma)."
        ),
        "",
        "| t (paper) | tau = 1 - t (OpenPI) | held-out v-MSE | sem |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {t:.2f} | {1 - t:.2f} | {m:.4f} | {s:.4f} |"
        for t, m, s in zip(profile["t"].tolist(), v.tolist(), profile["sem"].tolist(), strict=True)
    ]
    lowest = int(torch.argmin(v))
    lines += [
        "",
        f"Profile minimum at t = {float(profile['t'][lowest]):.2f}; v-MSE(0) / min = "
        f"{float(v[0] / v[lowest]):.2f} (the one-step readiness number).",
        "",
        f"Final training loss {history[-1]['loss']:.4f} (step {history[-1]['step']}).",
        "",
    ]
    return lines


def train_policy(cfg: DictConfig) -> TrainedRun | None:
    """Validates ``cfg``, opens (or writes) the data, then trains its policy, resumes it from
    its last checkpoint, or reads the finished run from its cache, and measures the held-out
    v-MSE profile of the EMA weights. None when ``train.stop_after`` stopped it early."""
    run = start_run(cfg, NAME, validate)
    demos = open_demos(cfg)
    check_dataset(demos, cfg)
    data_cfg = demos.manifest["config"]
    train_eps, held_eps = split_episodes(  # only the configured suites and tasks
        demos,
        float(cfg.data.holdout),
        seed=int(cfg.data.split_seed),
        tasks=trained_tasks(cfg),
    )
    instructions = sorted(set(demos.manifest["instructions"].values()))
    tokenizer = TaskTokenizer if cfg.policy.language_mode == "task" else WordTokenizer
    policy_cfg = policy_config(
        cfg,
        image_size=data_cfg["image_size"],
        action_dim=data_cfg["action_dim"],
        state_dim=data_cfg["state_dim"],
        vocab=tokenizer.build_vocab(instructions),
    )
    key = run_key(cfg, dataset_identity(demos))
    run_dir = run.out_dir / "runs" / key
    torch.manual_seed(int(cfg.train.seed))
    policy = FlowVLAPolicy(policy_cfg, norm_stats=demos.norm_stats, device=run.device)
    _say(
        f"run {key}: {policy.num_parameters() / 1e6:.2f}M parameters, "
        f"{len(train_eps)} train / {len(held_eps)} held-out episodes -> {run_dir}"
    )
    finished = _load_finished(run_dir, cfg, policy_cfg, run.device)
    cached = finished is not None
    if cached:
        _say(f"cached: run {key} finished; read from {run_dir}")
    else:
        finished = _train_and_profile(
            cfg, run, demos, policy, policy_cfg, key, run_dir, train_eps, held_eps
        )
        if finished is None:
            return None
    ema_policy, results = finished
    return TrainedRun(
        key=key,
        run_dir=run_dir,
        out_dir=run.out_dir,
        policy=ema_policy,
        results=results,
        lines=results["train_summary"].split("\n"),
        cached=cached,
        run=run,
    )


def train_and_evaluate(cfg: DictConfig) -> tuple[TrainedRun, Cell | None] | None:
    """The recipe: :func:`train_policy`, then with ``closed_loop`` set its cell
    (:func:`evaluate_cell`, rows labelled with the schedule), the run's ``results.json``
    rows, one success video and ``summary.md``. None when stopped early."""
    run = train_policy(cfg)
    if run is None:  # train.stop_after: rerun to resume
        return None
    lines, cell = list(run.lines), None
    if cfg.closed_loop is not None:
        cell = evaluate_cell(run, eval_config(cfg), label={"schedule": run.schedule})
        profile_rows = [r for r in run.results["rows"] if r["metric"] == "heldout_v_mse"]
        run.results["rows"] = profile_rows + cell_rows(run, cell)
        run.write_results()
        lines += cell_lines(run, cell, copy_success_video(cell.ev_dir, run.out_dir))
    elif run.cached:  # a cache read: keep the summaries as written
        print("\n".join(lines))
        return run, None
    print(run.write_summary(lines))
    return run, cell


def _job(container: dict, evaluate: bool) -> tuple[str, str | None] | None:
    """A process pool's job: one config (a plain container) trained, and evaluated when
    asked; returns its run folder and its cell's folder."""
    cfg = OmegaConf.create(container)
    if evaluate:
        done = train_and_evaluate(cfg)
        if done is None:
            return None
        run, cell = done
        return str(run.run_dir), None if cell is None else str(cell.ev_dir)
    run = train_policy(cfg)
    return None if run is None else (str(run.run_dir), None)


def train_many(
    cfgs: Sequence[DictConfig], workers: int = 1, *, evaluate: bool = False
) -> list[tuple[Path, Path | None]]:
    """Trains every config (or reads it from cache), ``workers`` at once, each in a fresh
    process (spawned: one training's torch threads and memory never reach another's), and
    with ``evaluate`` runs each one's ``closed_loop`` cell as the recipe does
    (:func:`train_and_evaluate`). Returns each ``(run folder, cell folder or None)``, in
    order; the results come back as values, never through printed lines."""
    if not is_int(workers) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    containers = []
    for cfg in cfgs:
        container = OmegaConf.to_container(cfg, resolve=True)
        container["_preset"] = cfg.get("_preset", "?")
        containers.append(container)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context, max_tasks_per_child=1) as pool:
        done = list(pool.map(_job, containers, [evaluate] * len(containers)))
    stopped = [i for i, d in enumerate(done) if d is None]
    if stopped:
        raise RuntimeError(f"trainings {stopped} stopped before their last step; rerun to resume")
    return [(Path(run_dir), None if ev is None else Path(ev)) for run_dir, ev in done]


# -- a closed-loop cell ----------------------------------------------------------------------
@dataclasses.dataclass
class Cell:
    """One evaluated cell of a run: its folder, episodes and the latency of each fs."""

    config: EvalConfig
    ev_dir: Path
    episodes: list[dict]
    latency: dict[int, float]


def evaluate_cell(
    run: TrainedRun, config: EvalConfig, label: Mapping, *, key_label: bool = False
) -> Cell:
    """Closed-loop success of ``run``'s EMA policy at each fs of ``config``, paired on the
    same init states and decoding noise, resumed per episode under
    ``<run>/closed_loop/<cell_key>/``; then its report and the per-query latency of each fs
    (batch 1, one thread). ``key_label`` puts ``label`` in the cell's key (a study's cells)."""
    ev_dir = run.run_dir / "closed_loop" / cell_key(config, label if key_label else None)
    _say(f"closed-loop evaluation -> {ev_dir}")
    episodes = Evaluator(run.policy, config, ev_dir, label=dict(label)).run()
    write_report(
        episodes,
        ev_dir,
        title=f"{NAME} closed loop: {run.schedule}",
        experiment=NAME,
    )
    probe = probe_observation(run.policy, *config.jobs()[0][:2]).to(run.run.device)
    with torch_threads(1):  # as the evaluator queries
        latency = {fs: query_latency(run.policy, probe, fs) for fs in config.fs}
    return Cell(config, ev_dir, episodes, latency)


def cell_rows(run: TrainedRun, cell: Cell) -> list[dict]:
    """The cell's result rows: success per (suite, fs) and the latency of each fs."""
    rows = result_rows(cell.episodes, experiment=NAME)
    rows += [
        result_row(
            NAME,
            "query_latency_ms",
            ms,
            schedule=run.schedule,
            fs=fs,
            r=cell.config.replan,
            H=run.policy.config.H,
            seed=cell.config.seed,
        )
        for fs, ms in cell.latency.items()
    ]
    return rows


def copy_success_video(ev_dir: Path, out_dir: Path) -> Path | None:
    """Copies one recorded successful episode (fs=1 first) to ``out_dir/success.mp4``."""
    videos = sorted(
        (ev_dir / "videos").glob("*.mp4"), key=lambda p: ("_fs1." not in p.name, p.name)
    )
    done = {}
    if (ev_dir / "episodes.jsonl").exists():
        for line in (ev_dir / "episodes.jsonl").read_text().splitlines():
            r = json.loads(line)
            done[f"{r['suite']}_t{r['task']}_i{r['init_index']}_fs{r['fs']}.mp4"] = r["success"]
    for video in videos:
        if done.get(video.name):
            target = out_dir / "success.mp4"
            atomic_write_bytes(target, video.read_bytes())
            return target
    return None


def cell_lines(run: TrainedRun, cell: Cell, video: Path | None) -> list[str]:
    """The cell's part of the run's ``summary.md``."""
    config, latency = cell.config, cell.latency
    inits = (
        f"0..{config.init_states - 1}"
        if config.init_indices is None
        else ", ".join(str(i) for i in config.init_indices)
    )
    where = (
        "LIBERO's own init states of each task"
        if config.libero
        else "the evaluation set, never a demo's"
    )
    lines = [
        f"## Closed loop: {len(config.jobs())} episodes per fs (init states "
        f"{inits} of {where}), r="
        f"{config.replan}, H={run.policy.config.H}",
        "",
        "Success (%), Wilson 95% half-width:",
        "",
        schedule_table(cell.episodes),
        "",
    ]
    if len(config.fs) > 1:
        fss = sorted(config.fs)
        lines += [
            f"Paired fs={fss[0]} against fs={fss[-1]} (same init states and noise):",
            "",
            paired_table(cell.episodes, fss[0], fss[-1]),
            "",
        ]
    lines += [
        "Per-query latency (batch 1, one thread, median): "
        + ", ".join(f"fs={fs}: {ms:.1f} ms" for fs, ms in latency.items())
        + (
            f" (ratio fs={max(latency)}/fs={min(latency)}: "
            f"{latency[max(latency)] / latency[min(latency)]:.2f}x)"
            if len(latency) > 1
            else ""
        ),
        "",
        f"Video of one success: {video}"
        if video
        else "No recorded episode succeeded "
        "(closed_loop.videos sets how many are recorded per task).",
        "",
        f"Per-episode rows and per-task rates: {cell.ev_dir}/episodes.jsonl, "
        f"{cell.ev_dir}/summary.md. Total wall time {run.run.elapsed:.0f} s.",
        "",
    ]
    return lines
