"""The paper's remaining VLA studies on the tabletop suites, one mode (study=...) each.

The experiment is :mod:`torchrl_flowvla.experiments.tabletop_studies` (its config and presets:
``torchrl_flowvla/experiments/conf/tabletop_studies/``); this script is its Hydra main.

    python recipes/tabletop_studies/run.py preset=ci|cpu|paper ...
    python -m torchrl_flowvla.experiments.tabletop_studies preset=ci|cpu|paper ...   # the same
"""

from __future__ import annotations

from torchrl_flowvla.experiments.tabletop_studies import main

if __name__ == "__main__":
    main()
