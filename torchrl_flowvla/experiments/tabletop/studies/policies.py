"""The studies' policies: a :class:`PolicySpec` (schedule, train folder, overrides, preset)
is a ``tabletop_vla`` run, trained once and cached by its config hash
(``<train_dir>/runs/<key>/policy.pt``); a killed training resumes from its last checkpoint,
and a corrupt cached ``policy.pt`` is refused and recomputed. The compute :class:`Ledger`
counts what the trainings and cells cost.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components import schedule_spec
from torchrl_flowvla.experiments import tabletop
from torchrl_flowvla.experiments.schema import SchedulesConfig
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.policies.modules import SchemaError
from torchrl_flowvla.training.records import training_seconds


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """One policy to train (or read from cache): its schedule, where its runs live and the
    ``tabletop_vla`` overrides that make it (they, not this object, key the cache)."""

    schedule: str
    train_dir: str
    overrides: tuple[str, ...] = ()
    train_preset: str = "cpu"


def schedule_study_policy(cfg: DictConfig, schedule: str) -> PolicySpec:
    """The schedule study's policy of ``schedule`` at this preset: the exact config that
    study trains it with (its preset's ``train_preset`` and ``train_overrides``), so it is a
    cache hit when that study has run."""
    conf = tabletop.conf_dir("tabletop_schedules")
    path = conf / "preset" / f"{cfg.preset_name}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ValueError(
            f"the schedule study has no preset {cfg.preset_name!r} (its presets: {known}); "
            "the studies reuse its policies at the same preset"
        )
    base, preset = OmegaConf.structured(SchedulesConfig), OmegaConf.load(path)
    train_preset = preset.get("train_preset", base.train_preset)
    overrides = list(preset.get("train_overrides", base.train_overrides))
    return PolicySpec(
        schedule_spec(schedule),
        str(Path(cfg.schedules_dir) / "train"),
        tuple(str(o) for o in overrides),
        str(train_preset),
    )


def spec_config(cfg: DictConfig, spec: PolicySpec) -> DictConfig:
    """``spec``'s ``tabletop_vla`` config: its preset, this study's data, device and threads,
    no logger and no closed loop (the study evaluates; neither is part of the run's key),
    then the spec's overrides."""
    return tabletop.compose_config(
        spec.train_preset,
        spec.overrides,
        {
            "schedule": spec.schedule,
            "out_dir": spec.train_dir,
            "data.path": str(cfg.data_path),
            "device": str(cfg.device),
            "threads": cfg.threads,
            "logger": "none",
            "closed_loop": None,
        },
    )


def trained_H(spec: PolicySpec) -> int:
    """The chunk length ``H`` that ``spec`` trains (its tabletop_vla preset, then its
    ``policy.H=`` override), known before any training."""
    return int(tabletop.compose_config(spec.train_preset, spec.overrides).policy.H)


def hydra_value(value) -> str:
    """A Python value as a Hydra override value."""
    if value is None:
        return "null"
    if isinstance(value, list | tuple):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    return str(value)


def cached_run(cfg: DictConfig, spec: PolicySpec) -> Path | None:
    """The finished run folder of ``spec`` if it is cached (found by its run key, without
    training anything); None when it is not."""
    return tabletop.finished_run_dir(spec_config(cfg, spec))


def train(cfg: DictConfig, spec: PolicySpec) -> Path:
    """Trains ``spec`` (or reads it from cache) in a process of its own; returns its run
    folder."""
    return train_specs(cfg, [spec], workers=1)[0]


def train_specs(cfg: DictConfig, specs: Sequence[PolicySpec], workers: int) -> list[Path]:
    """Every spec's run folder: the cached ones read, the others trained ``workers`` at once,
    each in its own process."""
    dirs = [cached_run(cfg, s) for s in specs]
    for d in dirs:
        if d is not None:
            print(f"[tabletop_studies] cached policy {d}", flush=True)
    todo = [i for i, d in enumerate(dirs) if d is None]
    for i in todo:
        print(f"[tabletop_studies] train: {specs[i].schedule} {list(specs[i].overrides)}")
    trained = tabletop.train_many([spec_config(cfg, specs[i]) for i in todo], workers)
    for i, (run_dir, _) in zip(todo, trained, strict=True):
        dirs[i] = run_dir
    return dirs


@dataclasses.dataclass
class Ledger:
    """What one study used, cached work included: its policies' run folders and its
    episodes' wall time over the worker count (each study's ``run`` is handed one)."""

    policies: list[str] = dataclasses.field(default_factory=list)
    episode_s: float = 0.0

    def add_policies(self, dirs: Sequence[Path | None]) -> None:
        for d in dirs:
            if d is not None and str(d) not in self.policies:
                self.policies.append(str(d))

    def summary(self) -> dict:
        """The study's compute: the training wall time of every policy it used (each run's
        results.json) and its episodes' wall time over the worker count."""
        train_s = 0.0
        for d in self.policies:
            path = Path(d) / "results.json"
            if path.exists():
                train_s += training_seconds(json.loads(path.read_text()))
        return {
            "policies": list(self.policies),
            "training_s": round(train_s, 1),
            "episodes_s": round(self.episode_s, 1),
            "compute_s": round(train_s + self.episode_s, 1),
        }


def train_all(
    cfg: DictConfig, ledger: Ledger, specs: Sequence[PolicySpec], *, optional: bool = False
) -> list[Path | None]:
    """Every spec's run folder, ``cfg.parallel_runs`` trainings at once (each a process).
    With ``cfg.train_missing=false`` nothing is trained: a policy not cached yet is None
    where the study can go without it (``optional``), else refused by name."""
    if cfg.get("train_missing", True):
        dirs = []
        if specs and not (Path(cfg.data_path) / "manifest.json").exists():
            dirs = [train(cfg, specs[0])]  # it writes the demos, alone (no two writers)
        dirs += train_specs(cfg, specs[len(dirs) :], int(cfg.parallel_runs))
    else:
        dirs = [cached_run(cfg, s) for s in specs]
        missing = [
            f"{s.schedule} {list(s.overrides)}"
            for s, d in zip(specs, dirs, strict=True)
            if d is None
        ]
        if missing and not optional:
            raise ValueError(
                f"train_missing=false, and these policies are not trained yet: {missing}"
            )
    ledger.add_policies(dirs)
    return dirs


def load(cfg: DictConfig, spec: PolicySpec, run_dir: Path) -> FlowVLAPolicy:
    """The run's EMA policy; a corrupt ``policy.pt`` is moved aside and recomputed (the
    training resumes from its last checkpoint, or starts again)."""
    try:
        return load_policy(run_dir / "policy.pt", cfg.device)
    except SchemaError as err:
        aside = run_dir / "policy.pt.corrupt"
        os.replace(run_dir / "policy.pt", aside)
        print(
            f"[tabletop_studies] cached policy refused ({err}); moved to {aside}, recomputing",
            flush=True,
        )
        return load_policy(train(cfg, spec) / "policy.pt", cfg.device)


def long_policy(cfg: DictConfig, schedule: str, H: int, *, padded: bool = False) -> PolicySpec:
    """A long-suite policy (the horizon and padded studies): ``cfg.long``'s suite and tasks,
    chunk length ``H``, loss on all padded dims when ``padded`` ("Full32")."""
    overrides = [
        f"data.suites=[{cfg.long.suite}]",
        f"data.tasks={hydra_value(list(cfg.long.tasks))}",
        *[str(o) for o in cfg.long.train_overrides],
        f"policy.H={int(H)}",
    ]
    if padded:
        overrides.append("policy.supervise_padded=true")
    return PolicySpec(
        schedule_spec(schedule),
        str(cfg.long_train_dir),
        tuple(overrides),
        str(cfg.long.train_preset),
    )


def check_horizons(cfg: DictConfig, horizons: Sequence[int]) -> None:
    """Refuses an ``H`` the dataset cannot supply (longer than the shortest demo of the
    long suite's tasks), when the dataset is already there (else the training refuses it)."""
    for H in horizons:
        if not is_int(H) or H < 1:
            raise ValueError(f"horizons must be integers >= 1, got H={H!r}")
    manifest = Path(cfg.data_path) / "manifest.json"
    if not manifest.exists():
        return
    episodes = json.loads(manifest.read_text()).get("episodes", [])
    want = {(str(cfg.long.suite), int(t)) for t in cfg.long.tasks}
    lengths = [e["length"] for e in episodes if (e["suite"], e["task"]) in want and "length" in e]
    if lengths and max(horizons) > min(lengths):
        raise ValueError(
            f"H={max(horizons)} is longer than the shortest demo ({min(lengths)} steps) of "
            f"{cfg.long.suite} tasks {list(cfg.long.tasks)} in {cfg.data_path}: the dataset "
            "cannot supply it"
        )
