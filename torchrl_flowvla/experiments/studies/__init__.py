"""The paper's remaining VLA studies on the tabletop suites, one module each (each has
``validate(cfg)`` and ``run(cfg, run) -> report``); ``recipes/tabletop_studies/run.py`` is
their Hydra main. :mod:`~torchrl_flowvla.experiments.studies.common` holds what they share:
cached policies (through :mod:`torchrl_flowvla.experiments.tabletop`), cached cells and the
tables."""

__all__ = [
    "conditions",
    "horizon",
    "padded",
    "profiles",
    "replan",
    "robustness",
    "shift_sweep",
]
