"""The experiment pipelines as a library (the recipes are thin Hydra mains over them).

- :mod:`~torchrl_flowvla.experiments.digest`: the one hash behind every cache key;
- :mod:`~torchrl_flowvla.experiments.tabletop`: the tabletop VLA pipeline (config, cached
  training, cached closed-loop cells, parallel trainings in processes).
"""

from torchrl_flowvla.experiments.digest import digest

__all__ = ["digest"]
