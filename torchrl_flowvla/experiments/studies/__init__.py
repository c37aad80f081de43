"""The paper's remaining VLA studies on the tabletop suites, one module each (each has
``validate(cfg)`` and ``run(cfg, run) -> report``); ``recipes/tabletop_studies/run.py`` is
their Hydra main. :mod:`~torchrl_flowvla.experiments.studies.common` holds what they share:
cached policies (through :mod:`torchrl_flowvla.experiments.tabletop`), cached cells and the
tables."""

from torchrl_flowvla.experiments.studies import (
    conditions,
    horizon,
    padded,
    profiles,
    replan,
    robustness,
    shift_sweep,
)

#: study name -> its module (the names are the registry's ``STUDIES``)
MODULES = {
    "conditions": conditions,
    "horizon": horizon,
    "replan": replan,
    "padded": padded,
    "robustness": robustness,
    "shift_sweep": shift_sweep,
    "profiles": profiles,
}

__all__ = [
    "MODULES",
    "conditions",
    "horizon",
    "padded",
    "profiles",
    "replan",
    "robustness",
    "shift_sweep",
]
