"""The studies' closed-loop cells: one evaluation of one policy, cached by the hash of its
:class:`~torchrl_flowvla.evaluation.config.EvalConfig` identity and label
(``<run>/closed_loop/<key>/episodes.jsonl``), resumed per episode; corrupt rows or a corrupt
identity are refused and rerun. And a study's report (rows, claims, summary).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla.data.tabletop_dataset import dataset_suite_version
from torchrl_flowvla.envs.suites import resolve_suite_version
from torchrl_flowvla.evaluation.closed_loop import Evaluator
from torchrl_flowvla.evaluation.config import EvalConfig
from torchrl_flowvla.evaluation.tables import result_rows
from torchrl_flowvla.experiments import tabletop
from torchrl_flowvla.experiments.claims import Claim
from torchrl_flowvla.policies import FlowVLAPolicy

from .policies import Ledger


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


def long_cell(cfg: DictConfig, H: int, **fields) -> dict:
    """The long-suite cell fields: ``cfg.long``'s suite and tasks, ``r = H`` unless given."""
    return {"suites": [cfg.long.suite], "tasks": list(cfg.long.tasks), "replan": H, **fields}
