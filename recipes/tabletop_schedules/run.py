"""The H10 time-schedule table (paper Section 5): every schedule at fs=1 and fs=10, paired.

The experiment is :mod:`torchrl_flowvla.experiments.tabletop_schedules` (its config and presets:
``torchrl_flowvla/experiments/conf/tabletop_schedules/``); this script is its Hydra main.

    python recipes/tabletop_schedules/run.py preset=ci|cpu|paper ...
    python -m torchrl_flowvla.experiments.tabletop_schedules preset=ci|cpu|paper ...   # the same
"""

from __future__ import annotations

from torchrl_flowvla.experiments.tabletop_schedules import main

if __name__ == "__main__":
    main()
