"""The paper's remaining VLA studies on the tabletop suites, one module each (each has
``validate(cfg)`` and ``run(cfg, run) -> report``); :mod:`.main` is their Hydra main
(``recipes/tabletop_studies/run.py``). What they share: :mod:`~torchrl_flowvla.experiments.tabletop.studies.policies`
(cached policies through :mod:`torchrl_flowvla.experiments.tabletop`, and the compute
``Ledger``), :mod:`~torchrl_flowvla.experiments.tabletop.studies.cells` (cached closed-loop cells and
a study's report) and :mod:`~torchrl_flowvla.experiments.tabletop.studies.tables` (tables, figures).

The studies are named once, in the registry (:data:`~torchrl_flowvla.experiments.registry.
STUDIES`); each name is its module here."""

import importlib

from torchrl_flowvla.experiments.registry import STUDIES

#: study name -> its module, for every study the registry names
MODULES = {name: importlib.import_module(f"{__name__}.{name}") for name in STUDIES}

__all__ = ["MODULES", *STUDIES]
