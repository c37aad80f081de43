"""The experiment pipelines as a library (the recipes are thin Hydra mains over them).

- ``digest`` (:func:`torchrl_flowvla.io.digest`): the one hash behind every cache key;
- :mod:`~torchrl_flowvla.experiments.tabletop`: the tabletop VLA pipeline (config, cached
  training, cached closed-loop cells, parallel trainings in processes).
"""

from torchrl_flowvla.io import digest

__all__ = ["digest"]
