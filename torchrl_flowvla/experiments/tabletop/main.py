"""The tabletop VLA recipe's Hydra main (``recipes/tabletop_vla/train.py`` and the
``flowvla-train`` command): the config of ``conf/tabletop_vla`` with its presets, then
:func:`~torchrl_flowvla.experiments.tabletop.train_and_evaluate`."""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from torchrl_flowvla.experiments import tabletop

__all__ = ["main"]


@hydra.main(
    config_path="pkg://torchrl_flowvla.experiments.conf.tabletop_vla",
    config_name="config",
    version_base="1.3",
)
def main(cfg: DictConfig) -> None:
    tabletop.train_and_evaluate(cfg)


if __name__ == "__main__":
    main()
