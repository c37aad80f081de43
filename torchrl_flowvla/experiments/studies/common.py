"""What every study mode shares: cached policies, cached closed-loop cells and the tables.

- A **policy** is a ``tabletop_vla`` run, trained once and cached by its config hash
  (``<train_dir>/runs/<key>/policy.pt``); a killed training resumes from its last
  checkpoint, and a corrupt cached ``policy.pt`` is refused and recomputed.
- A **cell** is one closed-loop evaluation of one policy, cached by the hash of its
  :class:`EvalConfig` identity and label (``<run>/closed_loop/<key>/episodes.jsonl``), resumed
  per episode; corrupt rows or a corrupt identity are refused and rerun.

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data.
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
from torchrl_flowvla.data.tabletop_dataset import dataset_suite_version
from torchrl_flowvla.envs import SUITES
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import EPISODE, paired_comparison, result_rows, success_rates
from torchrl_flowvla.experiments import tabletop
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.experiments.schema import SchedulesConfig
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.policies.modules import SchemaError
from torchrl_flowvla.training.recipe import training_seconds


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


def cell_key(config: EvalConfig, label: dict) -> str:
    return tabletop.cell_key(config, label)


def evaluate(
    cfg: DictConfig, ledger: Ledger, policy: FlowVLAPolicy, run_dir: Path, label: dict, **fields
) -> list[dict]:
    """One cached closed-loop cell: ``cfg.closed_loop`` with ``fields`` over it, rows
    labelled with ``label`` (and the cell's ``r``, ``H``, ``fs``)."""
    config = cell_config(cfg, **fields)
    ev_dir = run_dir / "closed_loop" / cell_key(config, label)
    print(f"[tabletop_studies] cell {label} -> {ev_dir}", flush=True)
    rows = Evaluator(policy, config, ev_dir, label=label, threads=1).run()
    ledger.episode_s += sum(float(r.get("wall_s", 0.0)) for r in rows) / config.workers
    return rows


def study_report(
    experiment: str,
    rows: Sequence[dict],
    claims: Sequence[Claim | str],
    summary: Sequence[str],
    *,
    recipe_key: str = "recipe",
    **extra,
) -> dict:
    """A study's report: its result rows (``recipe_key`` names each row's recipe), its
    claims, and its summary lines ending in the claims section."""
    return {
        "rows": result_rows(rows, experiment=experiment, recipe_key=recipe_key),
        "claims": [str(c) for c in claims],  # each Claim's sentence
        "summary": [
            *summary,
            "## The paper's claims at this scale",
            "",
            *[f"- {c}" for c in claims],
        ],
        **extra,
    }


def cell_config(cfg: DictConfig, **fields) -> EvalConfig:
    """``cfg.closed_loop`` with the study's fs and ``fields`` over it; a null
    ``suite_version`` is the version of the demos at ``cfg.data_path``."""
    base = OmegaConf.to_container(cfg.closed_loop, resolve=True)
    merged = {**base, "fs": list(cfg.fs), **fields}
    merged["suite_version"] = resolve_suite_version(
        merged.get("suite_version"), dataset_suite_version(cfg.data_path)
    )
    return EvalConfig(**merged)


def check_eval(cfg: DictConfig, H: int, **fields) -> EvalConfig:
    """The cell's EvalConfig, checked against a policy of horizon ``H`` (``r <= H``) before
    any work."""
    config = cell_config(cfg, **fields)
    if config.replan > H:
        raise ValueError(f"replan r={config.replan} exceeds the policy's horizon H={H}")
    return config


def suites_of(rows: Sequence[dict]) -> list[str]:
    present = {r["suite"] for r in rows}
    return [s for s in SUITES if s in present]


def pct(stats: dict | None) -> str:
    """``rate [low, high]`` in percent (Wilson 95%), or a dash."""
    if not stats:
        return "-"
    return f"{100 * stats['rate']:.1f} [{100 * stats['low']:.0f}, {100 * stats['high']:.0f}]"


def mean_over_suites(rows: Sequence[dict]) -> float | None:
    """The mean of the suite rates (the paper's "mean over suites"), or None."""
    rates = success_rates(rows, lambda r: r["suite"])
    return sum(v["rate"] for v in rates.values()) / len(rates) if rates else None


def paired_text(
    rows_a: Sequence[dict], rows_b: Sequence[dict], keys: Sequence[str] = EPISODE
) -> tuple[dict, str]:
    """b against a on their shared episodes (exact McNemar), and a one-line account."""
    c = paired_comparison(rows_a, rows_b, keys=keys)
    return c, (
        f"{100 * c['rate_b']:.1f}% vs {100 * c['rate_a']:.1f}% (diff {100 * c['diff']:+.1f} "
        f"[{100 * c['diff_low']:+.1f}, {100 * c['diff_high']:+.1f}], McNemar "
        f"p={c['p_value']:.3g}, n={c['n']})"
    )


def paper_rows(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table of the paper's numbers."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        lines.append(
            "| " + " | ".join(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row) + " |"
        )
    return "\n".join(lines)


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


def long_cell(cfg: DictConfig, H: int, **fields) -> dict:
    """The long-suite cell fields: ``cfg.long``'s suite and tasks, ``r = H`` unless given."""
    return {"suites": [cfg.long.suite], "tasks": list(cfg.long.tasks), "replan": H, **fields}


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


def plot_rate_lines(
    rows: Sequence[dict], x_key: str, path: Path, *, xlabel: str, title: str, log_x: bool = False
) -> Path:
    """Success against ``x_key``, one line per (schedule, fs) (solid fs=1, dashed else),
    Wilson 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_flowvla.io import save_figure

    cells = success_rates(rows, lambda r: (r["schedule"], r["fs"], r[x_key]))
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    for s, fs in dict.fromkeys((k[0], k[1]) for k in cells):
        pts = sorted((x, c) for (ss, f, x), c in cells.items() if ss == s and f == fs)
        ax.errorbar(
            [x for x, _ in pts],
            [100 * c["rate"] for _, c in pts],
            yerr=[
                [100 * (c["rate"] - c["low"]) for _, c in pts],
                [100 * (c["high"] - c["rate"]) for _, c in pts],
            ],
            marker="o",
            capsize=3,
            ls="-" if fs == 1 else "--",
            label=f"{s}, fs={fs}",
        )
    xs = sorted({r[x_key] for r in rows})
    if log_x:
        ax.set_xscale("log")
    ax.set_xticks(xs)
    ax.set_xticklabels([str(x) for x in xs])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    ax.set_title(title)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out
