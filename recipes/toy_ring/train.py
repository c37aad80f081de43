"""The 8-mode ring toy (paper Fig. 1): condition strength shapes the velocity-loss profile.

The experiment is :mod:`torchrl_flowvla.experiments.toy_ring` (its config and presets:
``torchrl_flowvla/experiments/conf/toy_ring/``); this script is its Hydra main.

    python recipes/toy_ring/train.py preset=ci|cpu|paper ...
    python -m torchrl_flowvla.experiments.toy_ring preset=ci|cpu|paper ...   # the same
"""

from __future__ import annotations

from torchrl_flowvla.experiments.toy_ring import main

if __name__ == "__main__":
    main()
