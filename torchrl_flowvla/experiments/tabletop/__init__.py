"""The tabletop VLA pipeline as a library: a config, a cached training, cached cells.

    cfg = compose_config("cpu", ["schedule=uniform", "out_dir=runs/u"])
    run = train_policy(cfg)                  # trains, resumes, or reads the run's cache
    cell = evaluate_cell(run, eval_config(cfg, run.suite_version), label={"schedule": run.schedule})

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

The tabletop experiments live here too, each with its Hydra main: :mod:`.main` (the
``tabletop_vla`` recipe), :mod:`.schedules` (the paper's H10 schedule table) and
:mod:`.studies` (the Section 5 studies; :mod:`.studies.main`).

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data.
"""

from torchrl_flowvla.experiments.tabletop.cell import Cell, evaluate_cell
from torchrl_flowvla.experiments.tabletop.config import (
    CONF_MODULE,
    NAME,
    TRAINER_FIELDS,
    compose_config,
    conf_dir,
    config_from_container,
    eval_config,
    policy_config,
    trained_tasks,
    trainer_config,
    validate,
)
from torchrl_flowvla.experiments.tabletop.data import check_dataset, dataset_identity, open_demos
from torchrl_flowvla.experiments.tabletop.keys import HASHED_SINCE_THE_FIRST_RUNS, cell_key, run_key
from torchrl_flowvla.experiments.tabletop.pipeline import train_and_evaluate, train_many
from torchrl_flowvla.experiments.tabletop.run import TrainedRun, finished_run_dir, train_policy

__all__ = [
    "CONF_MODULE",
    "HASHED_SINCE_THE_FIRST_RUNS",
    "NAME",
    "TRAINER_FIELDS",
    "Cell",
    "TrainedRun",
    "cell_key",
    "config_from_container",
    "check_dataset",
    "compose_config",
    "conf_dir",
    "dataset_identity",
    "eval_config",
    "evaluate_cell",
    "finished_run_dir",
    "open_demos",
    "policy_config",
    "run_key",
    "train_and_evaluate",
    "train_many",
    "train_policy",
    "trained_tasks",
    "trainer_config",
    "validate",
]
