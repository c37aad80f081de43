"""The tabletop recipe end to end (:func:`train_and_evaluate`), and many trainings at once,
each in its own process (:func:`train_many`)."""

from __future__ import annotations

import multiprocessing
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.experiments.tabletop.cell import (
    Cell,
    cell_lines,
    cell_rows,
    copy_success_video,
    evaluate_cell,
)
from torchrl_flowvla.experiments.tabletop.config import config_from_container, eval_config
from torchrl_flowvla.experiments.tabletop.run import TrainedRun, train_policy


def train_and_evaluate(cfg: DictConfig) -> tuple[TrainedRun, Cell | None] | None:
    """The recipe: :func:`train_policy`, then with ``closed_loop`` set its cell
    (:func:`evaluate_cell`, rows labelled with the schedule), the run's ``results.json``
    rows, one success video and ``summary.md``. None when stopped early. A cached run whose
    rows come out as already recorded keeps its ``results.json`` and ``summary.md`` as written."""
    run = train_policy(cfg)
    if run is None:  # train.stop_after: rerun to resume
        return None
    lines, cell = list(run.lines), None
    if cfg.closed_loop is not None:
        config = eval_config(cfg, run.suite_version)
        cell = evaluate_cell(run, config, label={"schedule": run.schedule})
        profile_rows = [r for r in run.results["rows"] if r["metric"] == "heldout_v_mse"]
        rows = profile_rows + cell_rows(run, cell)
        summary = run.run_dir / "summary.md"
        if run.cached and rows == run.results["rows"] and summary.exists():
            run.write_results()  # as read: only the out_dir copy can change
            print(run.write_summary([summary.read_text()]))
            return run, cell
        run.results["rows"] = rows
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
    cfg = config_from_container(container)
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
    containers = [OmegaConf.to_container(cfg, resolve=True) for cfg in cfgs]
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context, max_tasks_per_child=1) as pool:
        done = list(pool.map(_job, containers, [evaluate] * len(containers)))
    stopped = [i for i, d in enumerate(done) if d is None]
    if stopped:
        raise RuntimeError(f"trainings {stopped} stopped before their last step; rerun to resume")
    return [(Path(run_dir), None if ev is None else Path(ev)) for run_dir, ev in done]
